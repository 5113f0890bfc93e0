"""Pair registration between strips (frames the along-track model applies to, see
:mod:`nacmosaic.alongtrack`): along such a pair the relative pointing drift bends the mapping
from one frame to the other, so no single plane transform holds over the whole overlap. Inliers
are chosen by local fits in pieces along the overlap's long axis instead, the pair is judged by
the residual of those local fits, and refinement windows tile the whole overlap along its long
axis, ends included (:func:`window_centres`), so every span of the spline, whatever its knot
spacing, gets matches wherever the overlap holds lit ground.

Points are (x, y) grid pixel-centre coordinates (docs/conventions.md).
"""

from __future__ import annotations

import math

import numpy as np

from nacmosaic.alongtrack import is_strip
from nacmosaic.transforms import MIN_POINTS, ROBUST_EXTRA_POINTS, ROBUST_MIN_POINTS, estimate, fit, residuals

#: length (grid pixels along the overlap) of a piece fitted by one local transform: the relative
#: drift of two strips (tens of pixels over tens of thousands of lines) bends by well under a
#: pixel over it. Jitter bends more (1 px at 300-3000-line periods: the true offset of a pair
#: strays up to 1.7 px from a line over 512 px, so some true matches fall outside a 1 px
#: threshold), yet shorter pieces did not pay: 256 gained 0.02-0.04 px RMS on the reduced
#: bench, and at 128 a sparse coarse match on a 64 px LE/RE band gave local affines that fitted
#: outliers (the pair rejected at 7 px)
PIECE_PX = 512
#: correspondences kept per refinement window of a strip pair (the pair's point budget grows
#: with its length, instead of the fixed ``max_points``): about one per 8 lines at the default
#: 384 px windows
POINTS_PER_WINDOW = 48
#: coarse matches a strip pair's refinement window takes through the fine and refinement stages
#: (the most confident in each block of cells, spread over the window): those stages cost about
#: half of a window's matching at the 1000-2000 matches a lit 384 px window gives, yet the pair
#: keeps only :data:`POINTS_PER_WINDOW` a window; twelve times that leaves the inlier tests and the
#: local fits hundreds of points a window
STRIP_WINDOW_MATCHES = 12 * POINTS_PER_WINDOW
#: a piece holds at least this many times the points that determine its transform, so its fit
#: (and the residual it leaves) is not driven by a handful of matches
PIECE_POINTS_PER_PARAMETER = 4
#: the local transform: at most an affine (a piece is too short to tell perspective terms)
_LOCAL = {"translation": "translation", "similarity": "similarity", "affine": "affine", "homography": "affine"}
#: a strip pair's refinement window is warped by the local fit of the correspondences within
#: this many grid pixels of its centre along the overlap (:func:`local_transform`)
LOCAL_REACH_PX = PIECE_PX


def is_strip_pair(frame_i, frame_j, mode: str) -> bool:
    """Whether either frame of a pair gets the along-track model under ``mode``."""
    return is_strip(frame_i.width, frame_i.height, mode) or is_strip(frame_j.width, frame_j.height, mode)


def long_axis(box: tuple[int, int, int, int]) -> int:
    """0 when the box (col0, row0, col1, row1) is wider than tall (its long axis is x), else 1."""
    col0, row0, col1, row1 = box
    return int(row1 - row0 >= col1 - col0)


def refine_window_count(box: tuple[int, int, int, int], size: int) -> int:
    """Refinement windows of side ``size`` tiling a strip pair's overlap box (col0, row0, col1,
    row1) along its longer side: the fewest abutting windows that cover it."""
    col0, row0, col1, row1 = box
    return max(1, int(math.ceil(max(col1 - col0, row1 - row0) / size)))


def window_centres(box: tuple[int, int, int, int], anchors: np.ndarray, size: int) -> np.ndarray:
    """Centres (N, 2; x, y grid pixels) of refinement windows of side ``size`` tiling a strip
    pair's overlap ``box`` along its long axis: :func:`refine_window_count` windows, evenly
    spaced from one end of the box to the other, so their union covers every line of it (the
    first starts at the box's start, the last ends at its end; neighbours abut or overlap).

    Across the axis each window follows the overlap as the ``anchors`` (the fit's inliers, (M, 2)
    grid pixels) trace it: at the median of the anchors in its slab of the long axis, or where
    the slab's anchors spread wider than a window, alternately at their lower and upper quartile
    (the pair's fit then sees both sides); a slab without anchors (a stretch the coarse match
    missed, often a strip's end) takes the across position of a straight line fitted to all
    anchors; with none at all, the box's middle. Windows outside the frames' common ground are
    dropped later, by their coverage."""
    axis = long_axis(box)
    lo, hi = box[axis], box[axis + 2]
    other_lo, other_hi = box[1 - axis], box[3 - axis]
    n = refine_window_count(box, size)
    if n == 1 or hi - lo <= size:
        along = np.array([(lo + hi) / 2.0])
    else:
        along = np.linspace(lo + size / 2.0, hi - size / 2.0, n)
    anchors = np.asarray(anchors, np.float64).reshape(-1, 2)
    a_along, a_across = anchors[:, axis], anchors[:, 1 - axis]
    if len(anchors) >= 2 and np.ptp(a_along) > 0:
        line = np.polyfit(a_along, a_across, 1)
    else:
        line = np.array([0.0, a_across.mean() if len(anchors) else (other_lo + other_hi) / 2.0])
    across = np.polyval(line, along)
    for k, c in enumerate(along):
        inside = a_across[np.abs(a_along - c) <= size / 2.0]
        if len(inside) == 0:
            continue
        wide = np.ptp(inside) > size
        across[k] = np.quantile(inside, (0.25, 0.75)[k % 2]) if wide else np.median(inside)
    across = np.clip(across, other_lo, other_hi)
    out = np.empty((len(along), 2))
    out[:, axis], out[:, 1 - axis] = along, across
    return out


def local_transform(points_i: np.ndarray, points_j: np.ndarray, centre, axis: int, model: str,
                    fallback: np.ndarray, reach: float = LOCAL_REACH_PX) -> np.ndarray:
    """The local ``model`` transform (i to j, 3x3, grid pixels; at most an affine) of the
    correspondences within ``reach`` grid pixels of ``centre`` (x, y) along ``axis`` (0: x,
    1: y), or of the nearest ones when fewer are that close; ``fallback`` when there are too few
    points for a piece (:data:`PIECE_POINTS_PER_PARAMETER`).

    Why: along a full-size strip pair the relative drift bends the mapping from one frame to
    the other by tens of pixels, so the pair's single least-squares transform sends a window far
    from its match; the local fit puts the window within the coarse match's error of it."""
    points_i = np.asarray(points_i, np.float64).reshape(-1, 2)
    points_j = np.asarray(points_j, np.float64).reshape(-1, 2)
    local = _LOCAL[model]
    need = PIECE_POINTS_PER_PARAMETER * MIN_POINTS[local]
    if len(points_i) < need:
        return fallback
    gap = np.abs(points_i[:, axis] - float(centre[axis]))
    near = np.flatnonzero(gap <= reach)
    if len(near) < need:
        near = np.argsort(gap, kind="stable")[:need]
    try:
        return fit(points_i[near], points_j[near], local)
    except ValueError:  # degenerate (e.g. collinear) points
        return fallback


def point_budget(box: tuple[int, int, int, int], max_points: int, size: int) -> int:
    """Correspondences a strip pair keeps for the adjustment: ``max_points``, or
    :data:`POINTS_PER_WINDOW` per refinement window along its overlap when that is more."""
    return max(max_points, POINTS_PER_WINDOW * refine_window_count(box, size))


def _pieces(p0: np.ndarray, model: str, piece: float) -> list[np.ndarray]:
    """Index arrays of the points in consecutive pieces along their longer extent; a piece with
    too few points for a robust fit joins the next (the last joins the one before)."""
    axis = int(np.ptp(p0[:, 1]) >= np.ptp(p0[:, 0]))
    pos = p0[:, axis]
    need = max(PIECE_POINTS_PER_PARAMETER * MIN_POINTS[model], ROBUST_MIN_POINTS)
    order = np.argsort(pos, kind="stable")
    bins = np.floor((pos[order] - pos.min()) / piece).astype(int)
    out, current = [], []
    for b in np.unique(bins):
        current.extend(order[bins == b].tolist())
        if len(current) >= need:
            out.append(np.array(current))
            current = []
    if current:
        if out:
            out[-1] = np.concatenate([out[-1], current])
        else:
            out.append(np.array(current))
    return out


def estimate_pieces(p0: np.ndarray, p1: np.ndarray, model: str, threshold: float,
                    piece: float = PIECE_PX) -> tuple[np.ndarray | None, np.ndarray]:
    """Inliers by robust local fits (``threshold`` pixels) in pieces of ``piece`` grid pixels
    along the points' longer extent, and the least-squares ``model`` transform over all of them
    (the pair's overall transform, e.g. for warping one frame onto the other). Returns
    ``(h, inliers)``; ``h`` is None when too few inliers remain."""
    p0 = np.asarray(p0, np.float64).reshape(-1, 2)
    p1 = np.asarray(p1, np.float64).reshape(-1, 2)
    inl = np.zeros(len(p0), bool)
    if len(p0) == 0:
        return None, inl
    local = _LOCAL[model]
    for idx in _pieces(p0, local, piece):
        _, ok = estimate(p0[idx], p1[idx], local, threshold=threshold)
        inl[idx[ok]] = True
    if inl.sum() < max(MIN_POINTS[model] + ROBUST_EXTRA_POINTS, ROBUST_MIN_POINTS):
        return None, np.zeros(len(p0), bool)
    try:
        return fit(p0[inl], p1[inl], model), inl
    except ValueError:
        return None, np.zeros(len(p0), bool)


def local_rms(p0: np.ndarray, p1: np.ndarray, model: str, piece: float = PIECE_PX) -> float:
    """RMS residual (pixels) of inlier correspondences against least-squares local fits in the
    pieces of :func:`estimate_pieces`: what a smooth along-track model can bring them to."""
    p0 = np.asarray(p0, np.float64).reshape(-1, 2)
    p1 = np.asarray(p1, np.float64).reshape(-1, 2)
    if len(p0) == 0:
        return float("nan")
    local = _LOCAL[model]
    sq = []
    for idx in _pieces(p0, local, piece):
        if len(idx) <= MIN_POINTS[local]:
            continue
        sq.append(residuals(fit(p0[idx], p1[idx], local), p0[idx], p1[idx]) ** 2)
    return float(np.sqrt(np.mean(np.concatenate(sq)))) if sq else float("nan")
