"""The robust sparse solver: it minimises the same soft-L1 objective as scipy's least_squares."""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix

from nacmosaic.robust_lsq import minimize_soft_l1, soft_l1_cost


def _curve_problem(seed=0, n=400, outliers=0.2):
    """Fit y = a exp(-b x) + c x + d to samples with gross outliers (a nonlinear problem)."""
    rng = np.random.default_rng(seed)
    x = np.linspace(0.0, 4.0, n)
    truth = np.array([3.0, 1.3, 0.5, -1.0])
    y = truth[0] * np.exp(-truth[1] * x) + truth[2] * x + truth[3] + rng.normal(0, 0.05, n)
    bad = rng.random(n) < outliers
    y[bad] += rng.uniform(-5, 5, bad.sum())

    def fun(p):
        return p[0] * np.exp(-p[1] * x) + p[2] * x + p[3] - y

    def jac(p):
        e = np.exp(-p[1] * x)
        return csr_matrix(np.column_stack([e, -p[0] * x * e, x, np.ones_like(x)]))

    return fun, jac, truth


def test_reaches_the_soft_l1_minimum_that_scipy_finds():
    fun, jac, truth = _curve_problem()
    x0 = np.array([1.0, 0.5, 0.0, 0.0])
    ours = minimize_soft_l1(fun, jac, x0, f_scale=0.1, max_evaluations=200)
    ref = least_squares(fun, x0, jac=lambda p: jac(p).toarray(), loss="soft_l1", f_scale=0.1, xtol=1e-12,
                        ftol=1e-12, gtol=1e-12, max_nfev=2000)
    assert ours.message.startswith("converged"), ours.message
    assert ours.cost <= 2 * ref.cost * (1 + 1e-6)  # scipy's cost is half the sum; ours is the sum
    np.testing.assert_allclose(ours.x, ref.x, atol=1e-4)
    x = np.linspace(0.0, 4.0, 50)
    curve = lambda p: p[0] * np.exp(-p[1] * x) + p[2] * x + p[3]  # noqa: E731
    assert np.abs(curve(ours.x) - curve(truth)).max() < 0.05  # the outliers did not pull it away
    assert abs(ours.cost - soft_l1_cost(fun(ours.x), 0.1)) < 1e-12


def test_a_linear_least_squares_problem_converges_in_a_few_steps():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(300, 20))
    b = rng.normal(size=300)
    sol = minimize_soft_l1(lambda p: a @ p - b, lambda p: csr_matrix(a), np.zeros(20), f_scale=100.0,
                           max_evaluations=50)
    # a large loss scale makes soft-L1 nearly quadratic: the answer is near the ordinary fit
    ordinary, *_ = np.linalg.lstsq(a, b, rcond=None)
    np.testing.assert_allclose(sol.x, ordinary, atol=1e-3)
    assert sol.evaluations <= 10


def test_the_evaluation_cap_stops_it_and_says_so():
    fun, jac, _ = _curve_problem()
    x0 = np.array([1.0, 0.5, 0.0, 0.0])
    sol = minimize_soft_l1(fun, jac, x0, f_scale=0.1, max_evaluations=3)
    assert sol.evaluations == 3
    assert "cap of 3 evaluations" in sol.message
    assert sol.cost <= soft_l1_cost(fun(x0), 0.1)  # only a step that lowers the cost is kept
