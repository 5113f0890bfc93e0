"""Global adjustment: all frame corrections solved together by robust least squares over every
accepted pair's inlier correspondences, so errors do not accumulate along chains.

Each frame k gets a correction ``H_k`` (3x3, grid pixels): a ground point that the frame's input
georeferencing places at grid position p truly lies at ``H_k(p)``. A pair's correspondences
(p_i, p_j) (the same ground point as placed by frames i and j) give residuals
``H_i(p_i) - H_j(p_j)`` in grid pixels. Fixed frames (the anchor, or a reference map) keep their
given correction. Strips may add a smooth displacement along track (``along_track``). The solve
itself, planes alone or with splines, is :func:`nacmosaic.adjust_alongtrack.solve`.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from nacmosaic.transforms import check_model, fit

log = logging.getLogger(__name__)

_N_PARAMS = {"translation": 2, "similarity": 4, "affine": 6, "homography": 8}
#: a pair counts as at most this many correspondences (its residuals are down-weighted beyond),
#: so one densely matched pair cannot outvote the rest of the graph
PAIR_WEIGHT_POINTS = 200.0
#: cap on the solver's function evaluations, bounding its work on a large graph
MAX_SOLVER_EVALUATIONS = 200
#: pairs with fewer correspondences than this do not seed the starting point (a homography needs 4)
MIN_CHAIN_POINTS = 4
#: ...and seed it with the pair's full model only when its points spread across at least this
#: share of their spread along (else with their shift): see :func:`_spread_both_ways`
CHAIN_MIN_SPREAD_RATIO = 0.2
#: weight of the gain-1 condition on a fixed frame against one overlap's log-brightness ratio
FIXED_GAIN_WEIGHT = 10.0
#: the translation parameters of each model: the regularisation leaves them free
_TRANSLATION_PARAMS = {"translation": [0, 1], "similarity": [2, 3], "affine": [4, 5], "homography": [4, 5]}


@dataclass(frozen=True)
class Constraint:
    """Correspondences between frames i and j: (N, 2) grid pixels in each frame's input placement;
    ``lines_i``/``lines_j`` (N,): each point's frame line (pixel-centre row), needed for a frame
    with the along-track model."""

    i: int
    j: int
    points_i: np.ndarray
    points_j: np.ndarray
    lines_i: np.ndarray | None = None
    lines_j: np.ndarray | None = None


@dataclass(frozen=True)
class Adjustment:
    """Solved corrections (None for frames in no constraint and not fixed), per-constraint RMS
    residual after adjustment (grid pixels), the solver's message, and per frame its along-track
    :class:`nacmosaic.alongtrack.Displacement` (None without one; empty list = none at all)."""

    transforms: list
    pair_rms: list
    message: str
    displacements: list = field(default_factory=list)


def frame_normalisation(bbox: tuple[float, float, float, float]) -> tuple[np.ndarray, float]:
    """How the adjustment normalises a frame's parameters: about the centre of its bbox (x, y
    pixel-centre coordinates) by half its longer side (pixels); ``bbox`` is (x0, y0, x1, y1) in
    pixel-edge coordinates, e.g. (0, 0, W, H) for a W x H image."""
    x0, y0, x1, y1 = bbox
    return np.array([(x0 + x1) / 2 - 0.5, (y0 + y1) / 2 - 0.5]), max(x1 - x0, y1 - y0) / 2


def _norm(centre: np.ndarray, scale: float) -> np.ndarray:
    return np.array([[1 / scale, 0, -centre[0] / scale], [0, 1 / scale, -centre[1] / scale], [0, 0, 1.0]])


def _matrix(theta: np.ndarray, model: str) -> np.ndarray:
    a = np.eye(3)
    if model == "translation":
        a[0, 2], a[1, 2] = theta
    elif model == "similarity":
        s, r, tx, ty = theta
        a[:2] = [[1 + s, -r, tx], [r, 1 + s, ty]]
    else:
        a[:2] = [[1 + theta[0], theta[1], theta[4]], [theta[2], 1 + theta[3], theta[5]]]
        if model == "homography":
            a[2, :2] = theta[6:8]
    return a


def _params(a: np.ndarray, model: str) -> np.ndarray:
    a = a / a[2, 2]
    if model == "translation":
        return np.array([a[0, 2], a[1, 2]])
    if model == "similarity":
        return np.array([(a[0, 0] + a[1, 1]) / 2 - 1, (a[1, 0] - a[0, 1]) / 2, a[0, 2], a[1, 2]])
    out = [a[0, 0] - 1, a[0, 1], a[1, 0], a[1, 1] - 1, a[0, 2], a[1, 2]]
    if model == "homography":
        out += [a[2, 0], a[2, 1]]
    return np.array(out)


def adjust(n_frames: int, constraints: Sequence[Constraint], model: str, fixed: Mapping[int, np.ndarray],
           centres: np.ndarray, scales: np.ndarray, regularization: float = 10.0,
           loss_scale_px: float = 1.0, along_track: Mapping | None = None,
           smoothness: float | None = None) -> Adjustment:
    """Solve every frame's correction of type ``model``.

    ``fixed``: frame index -> its correction (kept as given; at least one per connected group).
    ``centres`` (n, 2) and ``scales`` (n,) in grid pixels normalise each frame's parameters;
    ``regularization`` pulls each non-translation parameter towards identity: a term that moves
    the frame's edge by d pixels costs like ``regularization * d`` pixels of residual, so rotation,
    scale and perspective need the evidence of many correspondences (map-projected frames are
    off mainly by shifts; weak cross-strip pairs would otherwise let noise tilt whole rows).
    Robust ``soft_l1`` loss with scale ``loss_scale_px`` pixels. ``along_track``: frame index ->
    :class:`nacmosaic.adjust_alongtrack.AlongTrack` for the free frames that also get a spline
    displacement (their constraints must give ``lines_*``), with prior weight ``smoothness``
    (None = :data:`nacmosaic.alongtrack.DEFAULT_SMOOTHNESS`).
    """
    check_model(model)
    involved = sorted({c.i for c in constraints} | {c.j for c in constraints} | set(fixed))
    free = [f for f in involved if f not in fixed]
    index = {f: n for n, f in enumerate(free)}
    norms = {f: _norm(np.asarray(centres[f], float), float(scales[f])) for f in involved}
    theta0 = _start(constraints, model, fixed, involved, free, index, norms)
    strips = {f: s for f, s in (along_track or {}).items() if f in index}
    return _solve(n_frames, constraints, model, fixed, free, strips, norms, scales, theta0, regularization,
                  smoothness, loss_scale_px)


def _solve(n_frames, constraints, model, fixed, free, strips, norms, scales, theta0, regularization, smoothness,
           loss_scale_px) -> Adjustment:
    """:func:`adjust`'s solve (:func:`nacmosaic.adjust_alongtrack.solve`), with spline
    displacements for the frames in ``strips`` (none: the plane corrections alone)."""
    from nacmosaic.adjust_alongtrack import solve
    from nacmosaic.alongtrack import DEFAULT_SMOOTHNESS

    smooth = DEFAULT_SMOOTHNESS if smoothness is None else float(smoothness)
    hs, disp, rms, message = solve(constraints, model, fixed, free, strips, norms, scales, theta0, regularization,
                                   smooth, loss_scale_px, MAX_SOLVER_EVALUATIONS)
    return Adjustment([hs.get(f) for f in range(n_frames)], rms, message,
                      [disp.get(f) for f in range(n_frames)] if strips else [])


def _start(constraints, model, fixed, involved, free, index, norms) -> np.ndarray:
    """The solver's starting parameters (free frames in order) from :func:`_initial`."""
    k = _N_PARAMS[model]
    initial = _initial(constraints, model, fixed, involved)
    theta0 = np.zeros(len(free) * k)
    for f in free:
        h0 = initial.get(f, np.eye(3))
        theta0[index[f] * k:(index[f] + 1) * k] = _params(norms[f] @ h0 @ np.linalg.inv(norms[f]), model)
    return theta0


def _initial(constraints, model, fixed, involved) -> dict:
    """Chain pairwise fits outward from the fixed frames (breadth first) for a starting point."""
    adj: dict[int, list] = {f: [] for f in involved}
    for c in constraints:
        if len(c.points_i) >= MIN_CHAIN_POINTS:
            m = fit(c.points_i, c.points_j, model if _spread_both_ways(c.points_i) else "translation")  # i -> j
            adj[c.i].append((c.j, np.linalg.inv(m)))
            adj[c.j].append((c.i, m))
    known = {f: np.asarray(h, float) for f, h in fixed.items()}
    queue = deque(known)
    while queue:
        a = queue.popleft()
        for b, m in adj.get(a, []):
            if b not in known:
                # H_b(p_b) = H_a(p_a) with p_b = M_ab(p_a): H_b = H_a M_ab^-1; ``m`` already is that inverse.
                known[b] = known[a] @ m
                queue.append(b)
    return known


def _spread_both_ways(points: np.ndarray) -> bool:
    """Whether points (N, 2) spread across as well as along (the smaller principal spread at
    least :data:`CHAIN_MIN_SPREAD_RATIO` of the larger): an unregularised fit to points along a
    band (an LE/RE overlap, a strip pair's long overlap) leaves its terms across the band free,
    and a start from it can lead the solver to a far, folded minimum; such pairs are chained by
    their shift alone and the regularised solve finds the rest."""
    if len(points) < 3:
        return False
    spread = np.sqrt(np.maximum(np.linalg.eigvalsh(np.cov(np.asarray(points, float).T)), 0.0))
    return bool(spread[0] >= CHAIN_MIN_SPREAD_RATIO * spread[1])


def best_connected(group: Sequence[int], constraints: Sequence[Constraint]) -> int:
    """The frame of ``group`` with the most accepted pairs (ties: most correspondences)."""
    score = {f: (0, 0) for f in group}
    for c in constraints:
        for f in (c.i, c.j):
            if f in score:
                score[f] = (score[f][0] + 1, score[f][1] + len(c.points_i))
    return max(group, key=lambda f: (score[f], -f))


def solve_gains(n_frames: int, pair_means: Sequence[tuple[int, int, float, float]], fixed: Sequence[int]) -> np.ndarray:
    """Multiplicative tone gains g (n,) with g_i m_i ~ g_j m_j over each overlap, solved in the
    log domain by least squares; each frame in ``fixed`` keeps gain 1, unconstrained frames too."""
    g = np.ones(n_frames)
    rows = [(i, j, np.log(mj / mi)) for i, j, mi, mj in pair_means if mi > 0 and mj > 0]
    if not rows:
        return g
    a = np.zeros((len(rows) + len(fixed), n_frames))
    b = np.zeros(len(rows) + len(fixed))
    for r, (i, j, v) in enumerate(rows):
        a[r, i], a[r, j], b[r] = 1.0, -1.0, v
    for r, f in enumerate(fixed, start=len(rows)):
        a[r, f] = FIXED_GAIN_WEIGHT
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    return np.exp(sol)
