"""Per-pair metrics against ground truth: reprojection errors (px), registration error as ``build``
would place the pair, shared lit ground, and angle binning (degrees)."""

from __future__ import annotations

import math

import numpy as np

from nacmosaic.match.base import Matches
from training.evaluation.config import LIT_CELL_PX


def reprojection_errors(sample, matches: Matches) -> np.ndarray:
    """Pixel error of each match against ground truth; ``inf`` where the image0 point has none."""
    if len(matches) == 0:
        return np.zeros(0)
    xy1, valid = sample.map_points(matches.points0)
    err = np.linalg.norm(np.asarray(xy1, np.float64) - matches.points1, axis=1)
    err[~np.asarray(valid, bool)] = np.inf
    return err


#: image0 points per side of the grid on which :func:`registration_error` compares the placement with the truth
REGISTRATION_GRID = 9


def registration_method() -> str:
    """How :func:`registration_error` places a frame, for the results journal: build's pair
    settings and its adjustment's regularisation, so results of another placement are not reused."""
    import inspect

    from nacmosaic.adjust import adjust
    from nacmosaic.geometry import RegistrationConfig

    c = RegistrationConfig()
    reg = inspect.signature(adjust).parameters["regularization"].default
    return (f"build placement: {c.model} at {c.threshold} px, at least {c.min_inliers} inliers, "
            f"{c.max_points} spread, adjustment regularization {reg}")


def registration_error(sample, matches: Matches) -> float:
    """RMS distance (px) over a grid of image0 points (:data:`REGISTRATION_GRID` per side, pixel
    centres from 0 to W - 1 and H - 1, those with ground truth) between their ground-truth image
    in image1 and where ``nacmosaic build`` would place image1 from these matches alone, with its
    default :class:`RegistrationConfig`: a MAGSAC++ homography (1 px inlier threshold), the pair
    rejected as build rejects one (fewer than ``min_inliers`` inliers), at most ``max_points``
    inliers spread over their extent, then the global adjustment with image0 fixed
    (:func:`nacmosaic.adjust.adjust`, which pulls rotation, scale and perspective towards identity
    because map-projected frames are off mainly by shifts; so matches bunched in a small lit patch
    do not tilt the whole frame, as a free homography fitted to them does). Measured in image0
    pixels. ``inf`` when the pair would be rejected or fewer than 4 grid points have ground truth;
    NaN for a perspective pair, whose relief no plane transform describes (which plane the fit
    picks there says nothing about the matcher)."""
    from nacmosaic.adjust import Constraint, adjust
    from nacmosaic.geometry import RegistrationConfig, apply, estimate, spread_points

    if sample.kind != "ortho":
        return float("nan")
    config = RegistrationConfig()
    if len(matches) < 4:
        return float("inf")
    p0 = np.asarray(matches.points0, np.float64)
    p1 = np.asarray(matches.points1, np.float64)
    h_pair, inliers = estimate(p0, p1, config.model, threshold=config.threshold)
    if h_pair is None or inliers.sum() < config.min_inliers:
        return float("inf")
    p0, p1 = p0[inliers], p1[inliers]
    keep = spread_points(p0, config.max_points)
    rows, cols = np.asarray(sample.image0).shape[:2]
    # as build normalises a frame: about its centre, by half its longer side
    centre = np.array([[(cols - 1) / 2, (rows - 1) / 2]] * 2)
    scale = np.full(2, max(cols, rows) / 2)
    placed = adjust(2, [Constraint(0, 1, p0[keep], p1[keep])], config.model, {0: np.eye(3)}, centre, scale)
    h1 = placed.transforms[1]  # image1 pixel -> where image0 sees that ground
    xs, ys = np.meshgrid(np.linspace(0, cols - 1, REGISTRATION_GRID), np.linspace(0, rows - 1, REGISTRATION_GRID))
    grid = np.stack([xs.ravel(), ys.ravel()], axis=1)
    xy1, valid = sample.map_points(grid)
    xy1 = np.asarray(xy1, np.float64)
    valid = np.asarray(valid, bool) & np.all(np.isfinite(xy1), axis=1)
    if valid.sum() < 4:
        return float("inf")
    d = apply(h1, xy1[valid]) - grid[valid]
    rms = float(np.sqrt(np.mean(np.sum(d ** 2, axis=1))))
    return rms if np.isfinite(rms) else float("inf")


def lit_shared_cells(sample, cell: int = LIT_CELL_PX) -> int:
    """Number of ``cell`` x ``cell`` px cells of image0 whose centre pixel is sunlit and maps (ground
    truth) inside image1 onto a sunlit pixel (nearest pixel of the raw shadow masks)."""
    h, w = sample.shadow0.shape
    ys, xs = np.mgrid[cell // 2:h:cell, cell // 2:w:cell]
    xy0 = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    lit = ~sample.shadow0[ys.ravel(), xs.ravel()]
    xy1, valid = sample.map_points(xy0)
    xy1 = np.asarray(xy1, np.float64)
    valid = np.asarray(valid, bool) & np.all(np.isfinite(xy1), axis=1)
    h1, w1 = sample.shadow1.shape
    c = np.rint(xy1[valid]).astype(np.int64)
    inside = (c[:, 0] >= 0) & (c[:, 0] < w1) & (c[:, 1] >= 0) & (c[:, 1] < h1)
    lit1 = np.zeros(len(xy0), bool)
    idx = np.flatnonzero(valid)[inside]
    lit1[idx] = ~sample.shadow1[c[inside, 1], c[inside, 0]]
    return int(np.sum(lit & lit1))


def bin_angle(value: float, width: float) -> float:
    """Cell centre (a multiple of ``width``) of an angle difference in degrees."""
    return float(math.floor(value / width + 0.5) * width)
