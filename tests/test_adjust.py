"""Global adjustment: known corrections are recovered from noisy pairwise correspondences."""

from __future__ import annotations

import numpy as np
import pytest

from nacmosaic.adjust import Constraint, adjust, best_connected, solve_gains
from nacmosaic.transforms import apply


def _shift(dx, dy):
    return np.array([[1.0, 0, dx], [0, 1.0, dy], [0, 0, 1.0]])


def _rot(deg, cx, cy):
    a = np.deg2rad(deg)
    r = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    return _shift(cx, cy) @ r @ _shift(-cx, -cy)


def _scene(truth, n_points=150, noise=0.2, outliers=0.2, seed=0, size=400.0, step=300.0):
    """A chain of frames ``size`` px wide, ``step`` px apart. ``truth[k]`` is frame k's correction;
    a ground point g appears in frame k's input placement at truth[k]^-1(g)."""
    rng = np.random.default_rng(seed)
    n = len(truth)
    cons = []
    for k in range(n - 1):
        g = np.column_stack([rng.uniform((k + 1) * step, k * step + size, n_points), rng.uniform(0, size, n_points)])
        pi = apply(np.linalg.inv(truth[k]), g) + rng.normal(0, noise, g.shape)
        pj = apply(np.linalg.inv(truth[k + 1]), g) + rng.normal(0, noise, g.shape)
        bad = rng.random(n_points) < outliers
        pj[bad] += rng.uniform(-30, 30, (bad.sum(), 2))
        cons.append(Constraint(k, k + 1, pi, pj))
    centres = np.array([[k * step + size / 2, size / 2] for k in range(n)])
    return cons, centres, np.full(n, size / 2)


def _max_error(h_est, h_true, k, size=400.0, step=300.0):
    xs, ys = np.meshgrid(np.linspace(k * step, k * step + size, 5), np.linspace(0, size, 5))
    p = np.column_stack([xs.ravel(), ys.ravel()])
    return np.abs(apply(h_est, p) - apply(h_true, p)).max()


@pytest.mark.parametrize("model", ["translation", "similarity", "affine", "homography"])
def test_chain_of_shifted_frames_is_recovered(model):
    truth = [np.eye(3), _shift(12.0, -5.0), _shift(-20.0, 8.5), _shift(3.3, 30.0), _shift(-40.0, -10.0)]
    cons, centres, scales = _scene(truth)
    sol = adjust(5, cons, model, {0: np.eye(3)}, centres, scales)
    for k in range(5):
        assert _max_error(sol.transforms[k], truth[k], k) < 0.5, (model, k)  # corners, 4 links out
    assert np.array_equal(sol.transforms[0], np.eye(3))  # the anchor stays put


def test_rotation_is_recovered_with_a_similarity_model():
    truth = [np.eye(3), _rot(1.0, 500, 200) @ _shift(10, 4), _rot(-0.5, 800, 200) @ _shift(-6, 12)]
    cons, centres, scales = _scene(truth, n_points=400)
    sol = adjust(3, cons, "similarity", {0: np.eye(3)}, centres, scales)
    for k in range(3):
        assert _max_error(sol.transforms[k], truth[k], k) < 0.3


def test_anchor_choice_only_changes_the_gauge():
    truth = [_shift(5, 5), _shift(0, 0), _shift(-7, 2)]
    cons, centres, scales = _scene(truth, noise=0.05, outliers=0.0)
    sol = adjust(3, cons, "translation", {1: np.eye(3)}, centres, scales)
    assert np.allclose(sol.transforms[1], np.eye(3))
    for k in range(3):
        assert _max_error(sol.transforms[k], truth[k], k) < 0.1
    assert max(sol.pair_rms) < 0.15  # no outliers here: residuals are the 0.05 px noise


def test_best_connected_and_unconstrained_frames():
    cons = [Constraint(0, 1, np.zeros((5, 2)), np.zeros((5, 2))), Constraint(1, 2, np.zeros((9, 2)), np.zeros((9, 2)))]
    assert best_connected([0, 1, 2], cons) == 1
    sol = adjust(4, cons[:1], "translation", {0: np.eye(3)}, np.zeros((4, 2)), np.ones(4))
    assert sol.transforms[3] is None and sol.transforms[2] is None


def test_gains_equalise_overlap_means():
    # True exposures 1.0, 2.0, 0.5: the same ground reads m * exposure in each frame.
    means = [(0, 1, 100.0, 200.0), (1, 2, 200.0, 50.0), (0, 2, 100.0, 50.0)]
    g = solve_gains(3, means, fixed=[0])
    assert g == pytest.approx([1.0, 0.5, 2.0], rel=1e-3)


def test_frame_normalisation_is_about_the_centre_by_half_the_longer_side():
    from nacmosaic.adjust import frame_normalisation

    centre, scale = frame_normalisation((0, 0, 320, 480))
    assert list(centre) == [159.5, 239.5] and scale == 240.0


def test_a_pair_along_a_thin_band_seeds_the_start_with_its_shift():
    """Matches along a 20 px band (an LE/RE overlap) 4000 px long, 0.5 px noise: a homography
    fitted to them alone leaves the terms across the band free and flings the far corners of
    the frame away; the start chains such a pair by its shift, the adjusted frame stays put."""
    from nacmosaic.adjust import _initial
    from nacmosaic.transforms import fit

    rng = np.random.default_rng(3)
    n = 400
    pj = np.column_stack([rng.uniform(0, 20, n), rng.uniform(0, 4000, n)])
    truth = _shift(3.0, -2.0)
    pi = apply(truth, pj) + rng.normal(0, 0.5, (n, 2))
    c = Constraint(0, 1, pi, pj)
    corners = np.array([[0, 0], [5000, 0], [0, 4000], [5000, 4000]], float)
    loose = fit(pj, pi, "homography")
    assert np.abs(apply(loose, corners) - apply(truth, corners)).max() > 10.0  # what a full-model seed does
    start = _initial([c], "homography", {0: np.eye(3)}, [0, 1])[1]
    assert np.abs(apply(start, corners) - apply(truth, corners)).max() < 0.2
    sol = adjust(2, [c], "homography", {0: np.eye(3)}, np.array([[2500, 2000], [2500, 2000.0]]), np.array([2500.0, 2500.0]))
    assert np.abs(apply(sol.transforms[1], corners) - apply(truth, corners)).max() < 1.0
