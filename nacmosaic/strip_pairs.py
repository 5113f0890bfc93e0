"""Pair registration between strips (frames the along-track model applies to, see
:mod:`nacmosaic.alongtrack`): along such a pair the relative pointing drift bends the mapping
from one frame to the other, so no single plane transform holds over the whole overlap. Inliers
are chosen by local fits in pieces along the overlap's long axis instead, the pair is judged by
the residual of those local fits, and refinement windows are spread along the whole overlap, so
the global adjustment sees matches everywhere the spline needs them.

Points are (x, y) grid pixel-centre coordinates (docs/conventions.md).
"""

from __future__ import annotations

import math

import numpy as np

from nacmosaic.alongtrack import is_strip
from nacmosaic.transforms import MIN_POINTS, ROBUST_EXTRA_POINTS, ROBUST_MIN_POINTS, estimate, fit, residuals

#: length (grid pixels along the overlap) of a piece fitted by one local transform: the relative
#: drift of two strips (tens of pixels over tens of thousands of lines) bends by well under a
#: pixel over it; shorter pieces would leave too few matches for a robust fit
PIECE_PX = 512
#: one refinement window per this many grid pixels along a strip pair's overlap: windows of the
#: default 384 px then cover half its length, and every span of the default 512-line spline
#: holds matches
WINDOW_EVERY_PX = 768
#: correspondences kept per refinement window of a strip pair (the pair's point budget grows
#: with its length, instead of the fixed ``max_points``)
POINTS_PER_WINDOW = 48
#: a piece holds at least this many times the points that determine its transform, so its fit
#: (and the residual it leaves) is not driven by a handful of matches
PIECE_POINTS_PER_PARAMETER = 4
#: the local transform: at most an affine (a piece is too short to tell perspective terms)
_LOCAL = {"translation": "translation", "similarity": "similarity", "affine": "affine", "homography": "affine"}


def is_strip_pair(frame_i, frame_j, mode: str) -> bool:
    """Whether either frame of a pair gets the along-track model under ``mode``."""
    return is_strip(frame_i.width, frame_i.height, mode) or is_strip(frame_j.width, frame_j.height, mode)


def refine_window_count(box: tuple[int, int, int, int], base: int, size: int) -> int:
    """Refinement windows of side ``size`` for a strip pair's overlap box (col0, row0, col1,
    row1): one per :data:`WINDOW_EVERY_PX` along its longer side, at least ``base``, and no more
    than it takes to tile that side once."""
    col0, row0, col1, row1 = box
    length = max(col1 - col0, row1 - row0)
    return max(1, min(max(base, int(math.ceil(length / WINDOW_EVERY_PX))), int(math.ceil(length / size))))


def point_budget(box: tuple[int, int, int, int], max_points: int, size: int) -> int:
    """Correspondences a strip pair keeps for the adjustment: ``max_points``, or
    :data:`POINTS_PER_WINDOW` per refinement window along its overlap when that is more."""
    return max(max_points, POINTS_PER_WINDOW * refine_window_count(box, 0, size))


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
