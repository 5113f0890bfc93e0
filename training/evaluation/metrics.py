"""Per-pair metrics against a pair's ground truth (``PairSample.map_points``): reprojection errors
(px), the registration error of build's placement (px), the lit ground a pair shares (cells), and
the binning of sun-angle differences (deg). Points are (x, y) pixels, (0, 0) the centre of the
top-left pixel."""

from __future__ import annotations

import inspect
import math

import numpy as np

from nacmosaic.adjust import adjust
from nacmosaic.match.base import Matches
from nacmosaic.register import RegistrationConfig, place_pair
from nacmosaic.transforms import apply
from training.evaluation.config import LIT_CELL_PX

#: image0 points per side of the grid on which :func:`registration_error` compares the placement
#: with the truth: corners, edges and interior alike, so a tilt shows as well as a shift
REGISTRATION_GRID = 9

#: fewest grid points with ground truth that :func:`registration_error` scores: a plane transform
#: has eight degrees of freedom, which fewer than four points do not pin down
MIN_GRID_POINTS = 4


def reprojection_errors(sample, matches: Matches) -> np.ndarray:
    """(N,) pixel error of each match against ground truth; ``inf`` where the image0 point has none."""
    if len(matches) == 0:
        return np.zeros(0)
    xy1, valid = sample.map_points(matches.points0)
    err = np.linalg.norm(np.asarray(xy1, np.float64) - matches.points1, axis=1)
    err[~np.asarray(valid, bool)] = np.inf
    return err


def registration_method() -> str:
    """How :func:`registration_error` places a frame, for the results journal: build's pair
    settings and its adjustment's regularisation, so results of another placement are not reused."""
    c = RegistrationConfig()
    reg = inspect.signature(adjust).parameters["regularization"].default
    return (f"build placement: {c.model} at {c.threshold} px, at least {c.min_inliers} inliers, "
            f"{c.max_points} spread, adjustment regularization {reg}")


def registration_error(sample, matches: Matches) -> float:
    """RMS distance (image0 px) over a grid of image0 points (:data:`REGISTRATION_GRID` per side,
    pixel centres from 0 to W - 1 and H - 1, those with ground truth) between their ground-truth
    image in image1 and where ``nacmosaic build`` would place image1 from these matches alone
    (:func:`nacmosaic.register.place_pair` with build's default settings, image0 fixed: its robust
    fit, its acceptance rule and its global adjustment, which pulls rotation, scale and perspective
    towards identity, so matches bunched in a small lit patch do not tilt the whole frame as a free
    homography fitted to them does). ``inf`` when build would reject the pair or fewer than
    :data:`MIN_GRID_POINTS` grid points have ground truth; NaN for a perspective pair, whose relief
    no plane transform describes (which plane the fit picks there says nothing about the matcher)."""
    if sample.kind != "ortho":
        return float("nan")
    rows, cols = np.asarray(sample.image0).shape[:2]
    frame = (0, 0, cols, rows)  # pixel-edge box of either image
    h1 = place_pair(matches.points0, matches.points1, frame, frame)  # image1 pixel -> where image0 sees it
    if h1 is None:
        return float("inf")
    xs, ys = np.meshgrid(np.linspace(0, cols - 1, REGISTRATION_GRID), np.linspace(0, rows - 1, REGISTRATION_GRID))
    grid = np.stack([xs.ravel(), ys.ravel()], axis=1)
    xy1, valid = sample.map_points(grid)
    xy1 = np.asarray(xy1, np.float64)
    valid = np.asarray(valid, bool) & np.all(np.isfinite(xy1), axis=1)
    if valid.sum() < MIN_GRID_POINTS:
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
    """Cell centre (a multiple of ``width``, deg) of an angle difference in degrees."""
    return float(math.floor(value / width + 0.5) * width)
