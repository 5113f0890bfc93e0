"""Plane transforms between frames in mosaic-grid pixels: robust estimation (OpenCV MAGSAC++),
model choice, residuals, warping a frame into the grid, and the pairwise registration stage.

All points are (x, y) grid pixel-centre coordinates (docs/conventions.md). A transform is a 3x3
float64 matrix acting on homogeneous (x, y, 1). For a pair (i, j), ``H_ij`` maps where a ground
point appears in frame i's input-georeferenced placement to where it appears in frame j's.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from nacbase.errors import InputError
from nacmosaic.frames import Frame, read_window, source_coords
from nacmosaic.match.coherence import CoherentMatcher

log = logging.getLogger(__name__)

MODELS = ("translation", "similarity", "affine", "homography")
NO_OVERLAP = "no common valid pixels"


def check_model(model: str) -> str:
    """Validate a ``--model`` name."""
    if model not in MODELS:
        raise InputError(f"--model {model!r}: choose one of {', '.join(MODELS)}")
    return model


def apply(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 3x3 transform to (N, 2) points."""
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    hom = pts @ h[:, :2].T + h[:, 2]
    return hom[:, :2] / hom[:, 2:3]


def residuals(h: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Euclidean distances |h(p0) - p1| in pixels, (N,)."""
    return np.linalg.norm(apply(h, p0) - np.asarray(p1, np.float64).reshape(-1, 2), axis=1)


def fit(p0: np.ndarray, p1: np.ndarray, model: str) -> np.ndarray:
    """Least-squares transform of ``model`` type taking p0 to p1 (no outlier handling)."""
    p0 = np.asarray(p0, np.float64).reshape(-1, 2)
    p1 = np.asarray(p1, np.float64).reshape(-1, 2)
    h = np.eye(3)
    if model == "translation":
        h[:2, 2] = (p1 - p0).mean(axis=0)
    elif model == "similarity":
        c0, c1 = p0.mean(0), p1.mean(0)
        a, b = p0 - c0, p1 - c1
        # Complex-number least squares: b ~ s e^{i theta} a.
        za, zb = a[:, 0] + 1j * a[:, 1], b[:, 0] + 1j * b[:, 1]
        k = (np.vdot(za, zb) / max(np.vdot(za, za).real, 1e-12))
        r = np.array([[k.real, -k.imag], [k.imag, k.real]])
        h[:2, :2] = r
        h[:2, 2] = c1 - r @ c0
    elif model == "affine":
        a = np.hstack([p0, np.ones((len(p0), 1))])
        sol, *_ = np.linalg.lstsq(a, p1, rcond=None)
        h[:2, :] = sol.T
    elif model == "homography":
        hh, _ = cv2.findHomography(p0, p1, 0)
        if hh is None:
            raise ValueError("degenerate point set for a homography")
        h = hh / hh[2, 2]
    else:
        check_model(model)
    return h


_MIN_POINTS = {"translation": 1, "similarity": 2, "affine": 3, "homography": 4}


def estimate(p0: np.ndarray, p1: np.ndarray, model: str, threshold: float = 1.0,
             seed: int = 0) -> tuple[np.ndarray | None, np.ndarray]:
    """Robust transform of ``model`` type taking p0 to p1 with OpenCV's MAGSAC++, then a
    least-squares refit on the inliers. ``threshold``: inlier distance in pixels.

    Returns ``(h, inliers)``; ``h`` is None when too few points or no consensus.
    """
    check_model(model)
    p0 = np.asarray(p0, np.float64).reshape(-1, 2)
    p1 = np.asarray(p1, np.float64).reshape(-1, 2)
    n = len(p0)
    none = np.zeros(n, bool)
    if n < max(_MIN_POINTS[model] + 2, 5):
        return None, none
    cv2.setRNGSeed(seed)
    if model == "homography":
        h, mask = cv2.findHomography(p0, p1, cv2.USAC_MAGSAC, threshold, maxIters=5000, confidence=0.9999)
        if h is not None:
            h = h / h[2, 2]
    else:
        # MAGSAC++ on a full affine gives the consensus set; narrower models are fitted to it.
        a, mask = cv2.estimateAffine2D(p0, p1, method=cv2.USAC_MAGSAC, ransacReprojThreshold=threshold,
                                       maxIters=5000, confidence=0.9999)
        h = None if a is None else np.vstack([a, [0, 0, 1]])
    if h is None or mask is None:
        return None, none
    inl = mask.ravel().astype(bool)
    # Refit on the inliers of the requested model, re-selecting them twice.
    for _ in range(3):
        if inl.sum() < _MIN_POINTS[model] + 1:
            return None, none
        try:
            h = fit(p0[inl], p1[inl], model)
        except ValueError:
            return None, none
        inl = residuals(h, p0, p1) < threshold
    if inl.sum() < _MIN_POINTS[model] + 1:
        return None, none
    return h, inl


# ---------------------------------------------------------------------------------------------
# Frames in the grid


@dataclass
class Warped:
    """A frame sampled on a grid window. ``values`` float32 (H, W), ``valid`` bool (H, W),
    ``src_x``/``src_y`` the frame pixel-centre coordinates each output pixel was sampled at."""

    values: np.ndarray
    valid: np.ndarray
    src_x: np.ndarray
    src_y: np.ndarray


def warp_to_grid(frame: Frame, grid, col0: int, row0: int, width: int, height: int,
                 decimation: float = 1.0, pull: np.ndarray | None = None) -> Warped:
    """Sample ``frame`` on a window of ``grid`` (a :class:`nacmosaic.overlap.MosaicGrid`).

    The window starts at whole grid pixel (``col0``, ``row0``) and has ``width`` x ``height``
    output pixels of ``decimation`` grid pixels each. ``pull`` (3x3) maps a grid pixel to the grid
    position, under the frame's input georeferencing, whose content should appear there
    (the inverse of the frame's correction); None = identity.
    """
    d = float(decimation)
    xs = (np.arange(width, dtype=np.float64) + 0.5) * d - 0.5 + col0
    ys = (np.arange(height, dtype=np.float64) + 0.5) * d - 0.5 + row0
    gx, gy = np.meshgrid(xs, ys)
    if pull is not None and not np.allclose(pull, np.eye(3)):
        p = pull
        w = p[2, 0] * gx + p[2, 1] * gy + p[2, 2]
        gx, gy = (p[0, 0] * gx + p[0, 1] * gy + p[0, 2]) / w, (p[1, 0] * gx + p[1, 1] * gy + p[1, 2]) / w
    mx, my = grid.pixel_to_map(gx, gy)
    sx, sy = source_coords(frame, mx, my, grid.crs)
    values, valid = read_window(frame, sx, sy)
    return Warped(values, valid, sx, sy)


# ---------------------------------------------------------------------------------------------
# Pairwise registration


@dataclass(frozen=True)
class RegistrationConfig:
    """Pairwise registration settings (pixels are grid pixels).

    ``working_size``: the overlap is matched at a resolution where its longer side is at most
    this many pixels, unless that would leave its shorter side under ``min_short_side``: then it
    is matched in pieces of about ``working_size`` along its length; a failed coarse match is
    retried at double resolution until it succeeds or the working images would exceed
    ``max_work_pixels``. ``refine_windows``/``refine_size``: local full-resolution windows used to
    refine the coarse transform; ``refine_passes``: rounds of full-resolution matching (the first
    is the refinement by the coarse fit, or the coarse match itself when the overlap was matched at
    full resolution), each later round with frame j warped by the latest fit. ``min_inliers`` and
    ``max_rms`` reject weak pairs. ``dense_retry``: a pair rejected for too few inliers is
    registered again with the learned matcher's dense variant (its coarse grid at 4 half-cell
    shifts, two-way, flat matches dropped, then the coherence filter; matchers without a coarse
    grid are not retried): on a dark overlap a coarse cell gives at most one match, so the 8 px
    grid's count is capped by the ground both frames see lit.
    """

    model: str = "homography"
    working_size: int = 1024
    threshold: float = 1.0
    refine_windows: int = 8
    refine_size: int = 384
    refine_passes: int = 2
    min_inliers: int = 25
    max_rms: float = 1.0
    max_points: int = 400
    min_valid_fraction: float = 0.05
    min_short_side: int = 256
    max_work_pixels: int = 4_000_000
    dense_retry: bool = True


@dataclass
class PairResult:
    """Outcome of registering frames i and j. ``points_i``/``points_j``: inlier correspondences
    (grid pixels, input placements); ``h``: transform i -> j; ``means``: mean brightness of i and
    j over pixels valid and lit in both (for tone matching); ``window``: the overlap as whole grid
    pixels (col0, row0, col1, row1), matched at ``decimation`` grid pixels per working pixel;
    ``grid_shifts``: the matcher's coarse-grid shifts that gave this result; ``short_of_inliers``:
    rejected for too few inliers (the case a denser grid can help)."""

    i: int
    j: int
    accepted: bool
    reason: str
    matches: int = 0
    inliers: int = 0
    rms: float = float("nan")
    h: np.ndarray | None = None
    points_i: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    points_j: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    means: tuple[float, float] | None = None
    decimation: float = 1.0
    window: tuple[int, int, int, int] = (0, 0, 0, 0)
    grid_shifts: int = 1
    short_of_inliers: bool = False


def register_pair(frame_i: Frame, frame_j: Frame, grid, window, matcher, config: RegistrationConfig,
                  shadow_levels: tuple[float, float] = (0.0, 0.0), i: int = 0, j: int = 1,
                  max_shift_px: float | None = None) -> PairResult:
    """Register two frames over their overlap ``window`` (a :class:`nacmosaic.overlap.Footprint`).

    Matches the overlap at a working resolution, fits ``config.model`` with MAGSAC++, refines in
    full-resolution local windows (frame j pre-warped by the coarse fit), fits again, repeats the
    refinement with the latest fit until ``config.refine_passes`` rounds are done, and
    rejects the pair if it has too few inliers, a large residual or an implausible shift. With
    ``config.dense_retry``, a pair short of inliers is registered once more with the matcher's
    dense variant (when it has one), filtered by motion coherence: the dense grid's extra matches
    sample the same ground 4 px apart, and a wrong patch repeated on four grids agrees with itself,
    so unfiltered they placed 2 of the eval's 250 ortho pairs hundreds of pixels off.
    """
    args = (frame_i, frame_j, grid, window, config, shadow_levels, i, j, max_shift_px)
    result = _register_once(matcher, *args)
    if (result.accepted or not result.short_of_inliers or not config.dense_retry
            or not hasattr(matcher, "dense_variant") or getattr(matcher, "grid_shifts", 1) > 1):
        return result
    log.info("pair %s - %s: %s; matching again on the dense grid", frame_i.name, frame_j.name, result.reason)
    dense = matcher.dense_variant()
    again = _register_once(CoherentMatcher(dense), *args)
    if again.accepted:
        again.grid_shifts = dense.grid_shifts
        return again
    result.reason += f"; on the dense grid: {again.reason}"
    return result


def _register_once(matcher, frame_i: Frame, frame_j: Frame, grid, window, config: RegistrationConfig,
                   shadow_levels: tuple[float, float], i: int, j: int, max_shift_px: float | None) -> PairResult:
    """One registration of the pair with ``matcher`` (see :func:`register_pair`)."""
    col0, row0 = max(int(math.floor(window.x0)), 0), max(int(math.floor(window.y0)), 0)
    col1, row1 = min(int(math.ceil(window.x1)), grid.width), min(int(math.ceil(window.y1)), grid.height)
    w, h = col1 - col0, row1 - row0
    box = (col0, row0, col1, row1)
    if w < 16 or h < 16:
        return PairResult(i, j, False, "overlap window too small")
    # Long thin overlaps (strips side by side) keep at least ``min_short_side`` working pixels
    # across and are matched in pieces along their length. If the coarse match fails, try again
    # at twice the resolution while the working images stay within ``max_work_pixels``.
    dec = max(1.0, min(max(w, h) / config.working_size, min(w, h) / config.min_short_side))
    while True:
        coarse = _coarse(frame_i, frame_j, grid, box, dec, matcher, config, shadow_levels)
        if coarse.get("empty"):
            return PairResult(i, j, False, NO_OVERLAP, decimation=dec, window=box)
        finer = max(dec / 2, 1.0)
        if coarse["h"] is not None or dec <= 1.0 or (w / finer) * (h / finer) > config.max_work_pixels:
            break
        log.debug("coarse match failed at 1/%.1f resolution; retrying at 1/%.1f", dec, finer)
        dec = finer
    hc, inl, p0, p1, means, n_coarse = (coarse[k] for k in ("h", "inliers", "p0", "p1", "means", "matches"))
    if hc is None:
        return PairResult(i, j, False, f"too few coarse inliers ({int(inl.sum())} of {n_coarse} matches)",
                          matches=n_coarse, inliers=int(inl.sum()), means=means, decimation=dec, window=box,
                          short_of_inliers=True)
    if dec > 1.01:
        fi, fj = _refine(frame_i, frame_j, grid, hc, p0[inl], matcher, config, box)
    else:  # the overlap was already matched at full resolution
        fi, fj = p0, p1
    if len(fi) < config.min_inliers:
        fi, fj = p0[inl], p1[inl]
    hf, inl_f = estimate(fi, fj, config.model, threshold=config.threshold)
    if hf is None:
        return PairResult(i, j, False, "no consistent transform at full resolution", matches=n_coarse,
                          means=means, decimation=dec, window=box, short_of_inliers=True)
    # The fine stage pulls each match toward its coarse cell by a share of the residual offset, so
    # one refinement leaves a bias that grows with the residual the coarse fit left; matching again
    # with frame j warped by the refined fit starts nearer zero offset (measured on the samples).
    for _ in range(config.refine_passes - 1):
        gi, gj = _refine(frame_i, frame_j, grid, hf, fi[inl_f], matcher, config, box)
        if len(gi) < config.min_inliers:
            break
        h2, inl2 = estimate(gi, gj, config.model, threshold=config.threshold)
        if h2 is None:
            break
        hf, inl_f, fi, fj = h2, inl2, gi, gj
    pi, pj = fi[inl_f], fj[inl_f]
    res = residuals(hf, pi, pj)
    rms = float(np.sqrt(np.mean(res ** 2))) if len(res) else float("nan")
    result = PairResult(i, j, True, "ok", matches=max(n_coarse, len(fi)), inliers=int(inl_f.sum()), rms=rms,
                        h=hf, points_i=pi, points_j=pj, means=means, decimation=dec, window=box)
    if result.inliers < config.min_inliers:
        result.accepted, result.reason = False, f"too few inliers ({result.inliers} < {config.min_inliers})"
        result.short_of_inliers = True
    elif not rms <= config.max_rms:
        result.accepted, result.reason = False, f"RMS residual {rms:.2f} px > {config.max_rms} px"
    elif max_shift_px is not None:
        centre = np.array([[(col0 + col1) / 2, (row0 + row1) / 2]])
        shift = float(np.linalg.norm(apply(hf, centre) - centre))
        if shift > max_shift_px:
            result.accepted, result.reason = False, f"shift {shift:.0f} px exceeds the search margin"
    if len(pi) > config.max_points:
        keep = spread_points(pi, config.max_points)
        result.points_i, result.points_j = pi[keep], pj[keep]
    return result


def _coarse(frame_i, frame_j, grid, box, dec, matcher, config, shadow_levels) -> dict:
    """Match the whole overlap ``box`` at ``dec`` grid pixels per working pixel and fit the model;
    ``h`` is None when there are too few inliers. Points are returned in grid pixels."""
    col0, row0, col1, row1 = box
    ww, wh = max(int(round((col1 - col0) / dec)), 8), max(int(round((row1 - row0) / dec)), 8)
    a = warp_to_grid(frame_i, grid, col0, row0, ww, wh, dec)
    b = warp_to_grid(frame_j, grid, col0, row0, ww, wh, dec)
    both = a.valid & b.valid
    if both.mean() < config.min_valid_fraction:
        return {"empty": True}
    lit = both & (a.values > shadow_levels[0]) & (b.values > shadow_levels[1])
    means = (float(a.values[lit].mean()), float(b.values[lit].mean())) if lit.sum() > 100 else None
    m = _match_in_pieces(matcher, a, b, config.working_size)
    origin = np.array([col0, row0])
    p0, p1 = (m.points0 + 0.5) * dec - 0.5 + origin, (m.points1 + 0.5) * dec - 0.5 + origin
    h, inl = estimate(p0, p1, config.model, threshold=max(config.threshold * dec, config.threshold) * 1.5)
    if h is not None and inl.sum() < max(config.min_inliers // 2, 6):
        h = None
    return dict(h=h, inliers=inl, p0=p0, p1=p1, means=means, matches=len(m))


def _match_in_pieces(matcher, a: Warped, b: Warped, size: int):
    """Match two equally sized working images in pieces of at most ``size`` pixels along their
    longer axis; points are returned in whole-image coordinates."""
    from nacmosaic.match.base import Matches

    h, w = a.values.shape
    n = max(1, int(math.ceil(max(h, w) / (1.25 * size))))
    edges = np.linspace(0, max(h, w), n + 1).round().astype(int)
    parts = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sl = (slice(lo, hi), slice(None)) if h >= w else (slice(None), slice(lo, hi))
        off = np.array([0, lo]) if h >= w else np.array([lo, 0])
        if not (a.valid[sl].any() and b.valid[sl].any()):
            continue
        m = matcher.match(a.values[sl], b.values[sl], a.valid[sl], b.valid[sl])
        parts.append((m.points0 + off, m.points1 + off, m.confidence))
    if not parts:
        return Matches.empty()
    return Matches(*(np.concatenate([p[k] for p in parts]) for k in range(3)))


def _refine(frame_i, frame_j, grid, hc, anchors, matcher, config, box):
    """Match full-resolution windows around coarse inliers, frame j warped by the coarse fit so
    the matcher sees nearly aligned images; returns correspondences in grid pixels."""
    col0, row0, col1, row1 = box
    size = config.refine_size
    # No more windows than it takes to tile the overlap once.
    n_windows = min(config.refine_windows, max(1, int(math.ceil((col1 - col0) * (row1 - row0) / size ** 2))))
    centres = anchors[spread_points(anchors, n_windows)] if len(anchors) else np.zeros((0, 2))
    out_i, out_j = [], []
    for cx, cy in centres:
        x0 = int(np.clip(round(cx - size / 2), col0, max(col1 - size, col0)))
        y0 = int(np.clip(round(cy - size / 2), row0, max(row1 - size, row0)))
        w, h = min(size, col1 - x0), min(size, row1 - y0)
        if w < 32 or h < 32:
            continue
        a = warp_to_grid(frame_i, grid, x0, y0, w, h)
        b = warp_to_grid(frame_j, grid, x0, y0, w, h, pull=hc)
        if (a.valid & b.valid).mean() < 0.2:
            continue
        m = matcher.match(a.values, b.values, a.valid, b.valid)
        if len(m) < 4:
            continue
        qi = m.points0 + [x0, y0]
        qj = apply(hc, m.points1 + [x0, y0])
        # Points are already nearly aligned: keep the locally consistent ones.
        d = m.points0 - m.points1
        ok = np.linalg.norm(d - np.median(d, axis=0), axis=1) < 3 * config.threshold
        out_i.append(qi[ok])
        out_j.append(qj[ok])
    if not out_i:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(out_i), np.concatenate(out_j)


def spread_points(points: np.ndarray, n: int) -> np.ndarray:
    """Indices of up to ``n`` points spread over their extent (greedy farthest-point sampling)."""
    pts = np.asarray(points, np.float64)
    if len(pts) <= n:
        return np.arange(len(pts))
    chosen = [int(np.argmin(np.linalg.norm(pts - pts.mean(0), axis=1)))]
    dist = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    for _ in range(n - 1):
        k = int(np.argmax(dist))
        chosen.append(k)
        dist = np.minimum(dist, np.linalg.norm(pts - pts[k], axis=1))
    return np.array(sorted(chosen))
