"""The matching steps of pair registration (:mod:`nacmosaic.register`): the coarse match of a
whole overlap at a working resolution, and the full-resolution refinement in local windows.

Points are (x, y) grid pixel-centre coordinates (docs/conventions.md) unless said otherwise.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from nacmosaic.frames import Frame
from nacmosaic.grid import MosaicGrid
from nacmosaic.match.base import Matches
from nacmosaic.strip_pairs import estimate_pieces, is_strip_pair, local_transform, long_axis, window_centres
from nacmosaic.transforms import apply, estimate, spread_points
from nacmosaic.warp import Warped, warp_box, warp_to_grid, work_to_grid

if TYPE_CHECKING:
    from nacmosaic.register import RegistrationConfig

log = logging.getLogger(__name__)

#: a failed coarse match is retried at this many times the resolution
COARSE_RETRY_FACTOR = 2.0
#: the coarse fit's inlier threshold is this many times the working pixel (matches there are coarser)
COARSE_THRESHOLD_FACTOR = 1.5
#: the coarse fit needs 1/this of ``min_inliers``: the refinement adds the rest...
COARSE_INLIER_DIVISOR = 2
#: ...and never fewer than this many inliers
COARSE_MIN_INLIERS = 6
#: brightness means for tone matching need this many pixels lit in both frames
MIN_LIT_PIXELS = 100
#: a long working image is matched in pieces up to this many working sizes long
PIECE_LENGTH = 1.25
#: refinement windows clipped narrower than this (pixels) are skipped
MIN_REFINE_SIDE = 32
#: ...as are windows where both frames cover less than this share (of a strip pair's window: of
#: its lines, see :func:`_covered`)
MIN_REFINE_COVERAGE = 0.2
#: ...or where the matcher finds fewer matches than a homography needs
MIN_REFINE_MATCHES = 4
#: a refined match is kept when its offset is within this many inlier thresholds of the window's median
LOCAL_CONSISTENCY = 3.0


@dataclass(frozen=True)
class PairJob:
    """What every matching step of one pair needs: the frames, the grid, the overlap box (whole
    grid pixels col0, row0, col1, row1), the matcher and the settings
    (:class:`nacmosaic.register.RegistrationConfig`)."""

    frame_i: Frame
    frame_j: Frame
    grid: MosaicGrid
    box: tuple[int, int, int, int]
    matcher: object
    config: "RegistrationConfig"

    @property
    def strip(self) -> bool:
        """Whether this is a strip pair (:mod:`nacmosaic.strip_pairs`): inliers by local fits."""
        return is_strip_pair(self.frame_i, self.frame_j, self.config.along_track)

    def estimate(self, p0: np.ndarray, p1: np.ndarray, threshold: float):
        """Robust ``config.model`` fit (h, inliers): one transform, or local ones along a strip pair."""
        if self.strip:
            return estimate_pieces(p0, p1, self.config.model, threshold)
        return estimate(p0, p1, self.config.model, threshold=threshold)


@dataclass(frozen=True)
class CoarseFit:
    """The coarse match of a whole overlap at ``decimation`` grid pixels per working pixel:
    ``h`` (None when too few inliers), the inlier mask, the matches ``p0``/``p1`` in grid pixels,
    their count, and the lit brightness means (None when too little is lit). ``empty``: the
    frames share too few valid pixels to match."""

    decimation: float
    empty: bool = False
    h: np.ndarray | None = None
    inliers: np.ndarray | None = None
    p0: np.ndarray | None = None
    p1: np.ndarray | None = None
    means: tuple[float, float] | None = None
    matches: int = 0


def coarse_fit(job: PairJob, shadow_levels: tuple[float, float]) -> CoarseFit:
    """Match the overlap at the working resolution of ``config.working_size``, keeping at least
    ``config.min_short_side`` working pixels across a long thin overlap (matched in pieces along
    its length); if that fails, try again at finer resolutions while the working images stay
    within ``config.max_work_pixels``."""
    config = job.config
    col0, row0, col1, row1 = job.box
    w, h = col1 - col0, row1 - row0
    dec = max(1.0, min(max(w, h) / config.working_size, min(w, h) / config.min_short_side))
    while True:
        coarse = _coarse_at(job, dec, shadow_levels)
        if coarse.empty:
            return coarse
        finer = max(dec / COARSE_RETRY_FACTOR, 1.0)
        if coarse.h is not None or dec <= 1.0 or (w / finer) * (h / finer) > config.max_work_pixels:
            return coarse
        log.debug("coarse match failed at 1/%.1f resolution; retrying at 1/%.1f", dec, finer)
        dec = finer


def _coarse_at(job: PairJob, dec: float, shadow_levels: tuple[float, float]) -> CoarseFit:
    """Match the whole overlap at ``dec`` grid pixels per working pixel and fit the model."""
    config = job.config
    a = warp_box(job.frame_i, job.grid, job.box, dec)
    b = warp_box(job.frame_j, job.grid, job.box, dec)
    both = a.valid & b.valid
    if not _enough_cover(job, a, b, both, config.min_valid_fraction):
        return CoarseFit(dec, empty=True)
    lit = both & (a.values > shadow_levels[0]) & (b.values > shadow_levels[1])
    means = (float(a.values[lit].mean()), float(b.values[lit].mean())) if lit.sum() > MIN_LIT_PIXELS else None
    m = match_in_pieces(job.matcher, a, b, config.working_size)
    origin = np.array(job.box[:2])
    p0, p1 = work_to_grid(m.points0, origin, dec), work_to_grid(m.points1, origin, dec)
    threshold = max(config.threshold * dec, config.threshold) * COARSE_THRESHOLD_FACTOR
    h, inl = job.estimate(p0, p1, threshold)
    if h is not None and inl.sum() < max(config.min_inliers // COARSE_INLIER_DIVISOR, COARSE_MIN_INLIERS):
        h = None
    return CoarseFit(dec, h=h, inliers=inl, p0=p0, p1=p1, means=means, matches=len(m))


def _enough_cover(job: PairJob, a: Warped, b: Warped, both: np.ndarray, fraction: float) -> bool:
    """Whether the working images share enough to match. Under map georeferencing the frames must
    overlap there (``fraction`` of the window valid in both); a frame placed by an index prior
    (:mod:`nacmosaic.index_placement`) may sit hundreds of metres off, so its prior footprint
    need not overlap the other's at all: each must then cover ``fraction`` of the window."""
    if job.frame_i.placement is None and job.frame_j.placement is None:
        return both.mean() >= fraction
    return a.valid.mean() >= fraction and b.valid.mean() >= fraction


def match_in_pieces(matcher, a: Warped, b: Warped, size: int) -> Matches:
    """Match two equally sized working images in pieces of at most about ``size`` pixels along
    their longer axis; points are returned in whole-image coordinates."""
    h, w = a.values.shape
    n = max(1, int(math.ceil(max(h, w) / (PIECE_LENGTH * size))))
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


def refine(job: PairJob, hc: np.ndarray, anchors_i: np.ndarray,
           anchors_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Match full-resolution windows, frame j warped so the matcher sees nearly aligned images;
    returns correspondences (N, 2) in grid pixels, frame i's and frame j's. ``anchors_i`` and
    ``anchors_j``: the inlier correspondences of the fit ``hc`` (i to j). A strip pair's windows
    tile its whole overlap along the strip, ends included, placed across it by the anchors
    (:func:`nacmosaic.strip_pairs.window_centres`), each warped by the local fit of the anchors
    near it (:func:`nacmosaic.strip_pairs.local_transform`), each refining at most
    ``config.strip_window_matches`` of its coarse matches (the matcher's ``capped``); any other
    pair's sit on up to ``config.refine_windows`` spread anchors, warped by ``hc``."""
    col0, row0, col1, row1 = job.box
    size = job.config.refine_size
    matcher = job.matcher
    if job.strip:
        centres = window_centres(job.box, anchors_i, size)
        axis = long_axis(job.box)
        pulls = [local_transform(anchors_i, anchors_j, c, axis, job.config.model, hc) for c in centres]
        if job.config.strip_window_matches is not None:
            matcher = matcher.capped(job.config.strip_window_matches)
    else:  # no more windows than it takes to tile the overlap once
        n_windows = min(job.config.refine_windows, max(1, int(math.ceil((col1 - col0) * (row1 - row0) / size ** 2))))
        centres = anchors_i[spread_points(anchors_i, n_windows)] if len(anchors_i) else np.zeros((0, 2))
        pulls = [hc] * len(centres)
    out_i, out_j = [], []
    for (cx, cy), pull in zip(centres, pulls):
        found = _refine_window(job, matcher, pull, cx, cy)
        if found is not None:
            out_i.append(found[0])
            out_j.append(found[1])
    if not out_i:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(out_i), np.concatenate(out_j)


def _covered(job: PairJob, common: np.ndarray) -> bool:
    """Whether a refinement window whose pixels valid in both frames are ``common`` (rows, cols)
    is worth matching: :data:`MIN_REFINE_COVERAGE` of it in common, or for a strip pair that
    share of its lines along the overlap's long axis (an LE/RE overlap is a band a few dozen
    pixels wide: a square window holds it on every line, yet under a fifth of its pixels) and at
    least as many common pixels as the smallest window has."""
    if not job.strip:
        return common.mean() >= MIN_REFINE_COVERAGE
    along_rows = long_axis(job.box) == 1
    lines = common.any(axis=1 if along_rows else 0)
    return lines.mean() >= MIN_REFINE_COVERAGE and common.sum() >= MIN_REFINE_SIDE ** 2


def _refine_window(job: PairJob, matcher, hc: np.ndarray, cx: float, cy: float):
    """The locally consistent matches by ``matcher`` of one full-resolution window centred near
    (cx, cy), or None."""
    col0, row0, col1, row1 = job.box
    size = job.config.refine_size
    x0 = int(np.clip(round(cx - size / 2), col0, max(col1 - size, col0)))
    y0 = int(np.clip(round(cy - size / 2), row0, max(row1 - size, row0)))
    w, h = min(size, col1 - x0), min(size, row1 - y0)
    if w < MIN_REFINE_SIDE or h < MIN_REFINE_SIDE:
        return None
    a = warp_to_grid(job.frame_i, job.grid, x0, y0, w, h)
    b = warp_to_grid(job.frame_j, job.grid, x0, y0, w, h, pull=hc)
    if not _covered(job, a.valid & b.valid):
        return None
    m = matcher.match(a.values, b.values, a.valid, b.valid)
    if len(m) < MIN_REFINE_MATCHES:
        return None
    qi = m.points0 + [x0, y0]
    qj = apply(hc, m.points1 + [x0, y0])
    # Points are already nearly aligned: keep the locally consistent ones.
    d = m.points0 - m.points1
    ok = np.linalg.norm(d - np.median(d, axis=0), axis=1) < LOCAL_CONSISTENCY * job.config.threshold
    return qi[ok], qj[ok]
