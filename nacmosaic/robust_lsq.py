"""Robust sparse least squares: minimise ``0.5 * f**2 * sum(rho((r_i / f)**2))`` with the
``soft_l1`` loss ``rho(z) = 2 * (sqrt(1 + z) - 1)`` (the objective of
``scipy.optimize.least_squares(loss="soft_l1", f_scale=f)``) by Levenberg-Marquardt steps on
iteratively reweighted normal equations, each solved directly (sparse LU).

Why not scipy's trust-region solver: on a large adjustment (thousands of parameters, hundreds of
thousands of residuals) its inexact LSMR steps need many more evaluations and can stop at its
evaluation cap far from the minimum; here every step is the exact damped Gauss-Newton step of
the reweighted problem, and a step is kept only when the robust cost falls.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.sparse import csc_matrix, diags
from scipy.sparse.linalg import splu

#: relative fall of the cost below which the solve has converged (scipy's default ``ftol``)
COST_TOLERANCE = 1e-8
#: step length, relative to the parameter vector's, below which the solve has converged
STEP_TOLERANCE = 1e-8
#: starting Marquardt damping (times the normal matrix's diagonal), and its growth on a rejected
#: step and shrink on an accepted one
DAMPING_START = 1e-4
DAMPING_GROWTH = 10.0
DAMPING_SHRINK = 3.0
#: damping past which no step can lower the cost: the solve stops where it is
DAMPING_MAX = 1e10
#: the damping never shrinks below this (a Gauss-Newton step in all but name)
DAMPING_MIN = 1e-12


@dataclass(frozen=True)
class RobustSolution:
    """The parameters, the final robust cost, the residual evaluations spent and why it stopped."""

    x: np.ndarray
    cost: float
    evaluations: int
    message: str


def soft_l1_cost(r: np.ndarray, f_scale: float) -> float:
    """``0.5 * f**2 * sum(2 * (sqrt(1 + (r / f)**2) - 1))`` (the residuals' units squared)."""
    z = (r / f_scale) ** 2
    return float(f_scale ** 2 * np.sum(np.sqrt(1.0 + z) - 1.0))


def minimize_soft_l1(fun: Callable[[np.ndarray], np.ndarray], jac: Callable[[np.ndarray], object],
                     x0: np.ndarray, f_scale: float, max_evaluations: int) -> RobustSolution:
    """Minimise the soft-L1 cost of ``fun(x)`` (residual vector) from ``x0``; ``jac(x)`` gives
    its sparse Jacobian (residuals x parameters). At most ``max_evaluations`` calls of ``fun``."""
    x = np.asarray(x0, float).copy()
    r = fun(x)
    cost = soft_l1_cost(r, f_scale)
    evaluations, damping = 1, DAMPING_START
    while True:
        j = csc_matrix(jac(x))
        w = 1.0 / np.sqrt(1.0 + (r / f_scale) ** 2)  # IRLS weights: rho'(z)
        normal = (j.T @ diags(w) @ j).tocsc()
        gradient = j.T @ (w * r)
        diagonal = normal.diagonal()
        floor = max(float(diagonal.max(initial=0.0)) * 1e-12, 1e-300)
        while True:
            if evaluations >= max_evaluations:
                return RobustSolution(x, cost, evaluations, f"stopped at the cap of {max_evaluations} evaluations")
            step = _damped_step(normal, gradient, np.maximum(diagonal, floor), damping)
            if step is not None:
                x_new = x + step
                r_new = fun(x_new)
                evaluations += 1
                cost_new = soft_l1_cost(r_new, f_scale)
                if cost_new <= cost:
                    break
            damping *= DAMPING_GROWTH
            if damping > DAMPING_MAX:
                return RobustSolution(x, cost, evaluations, "converged: no step lowers the cost")
        fall = cost - cost_new
        small_step = np.linalg.norm(step) <= STEP_TOLERANCE * (STEP_TOLERANCE + np.linalg.norm(x))
        x, r, cost = x_new, r_new, cost_new
        damping = max(damping / DAMPING_SHRINK, DAMPING_MIN)
        if fall <= COST_TOLERANCE * max(cost + fall, 1e-300):
            return RobustSolution(x, cost, evaluations, f"converged: cost fell by under {COST_TOLERANCE:g} "
                                                        f"of itself after {evaluations} evaluations")
        if small_step:
            return RobustSolution(x, cost, evaluations, f"converged: step under {STEP_TOLERANCE:g} "
                                                        f"of the parameters after {evaluations} evaluations")


def _damped_step(normal: csc_matrix, gradient: np.ndarray, diagonal: np.ndarray, damping: float):
    """Solve ``(N + damping * diag(N)) dx = -g``; None when the factorisation fails."""
    try:
        lu = splu(csc_matrix(normal + diags(damping * diagonal)), permc_spec="MMD_AT_PLUS_A")
    except RuntimeError:  # exactly singular
        return None
    step = -lu.solve(gradient)
    return step if np.all(np.isfinite(step)) else None
