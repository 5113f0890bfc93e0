"""The pair-registration stage: match two frames over their overlap, fit a plane transform, refine
it at full resolution, and accept or reject the pair; and the same placement rule for matches
that are already in hand (:func:`place_pair`).

Points are (x, y) grid pixel-centre coordinates (docs/conventions.md). For a pair (i, j), ``h``
maps where a ground point appears in frame i's input-georeferenced placement to where it appears
in frame j's.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from nacbase.errors import ParameterError
from nacmosaic.adjust import Constraint, adjust, frame_normalisation
from nacmosaic.alongtrack import check_mode
from nacmosaic.frames import Frame
from nacmosaic.grid import MosaicGrid
from nacmosaic.match.coherence import CoherentMatcher
from nacmosaic.overlap import footprint
from nacmosaic.pair_matching import CoarseFit, PairJob, coarse_fit, refine
from nacmosaic.strip_pairs import POINTS_PER_WINDOW, STRIP_WINDOW_MATCHES, local_rms, point_budget
from nacmosaic.transforms import apply, check_model, estimate, rms, spread_points

log = logging.getLogger(__name__)

NO_OVERLAP = "no common valid pixels"

#: an overlap window narrower than this (grid pixels) is not matched
MIN_WINDOW_PX = 16
#: the smallest working size accepted (pixels): below it a matcher sees too little ground
MIN_WORKING_SIZE = 64
#: a decimation this close to 1 counts as full resolution (the coarse match needs no refinement)
FULL_RESOLUTION = 1.01


@dataclass(frozen=True)
class RegistrationConfig:
    """Pairwise registration settings (pixels are grid pixels).

    ``working_size``: the overlap is matched at a resolution where its longer side is at most
    this many pixels, unless that would leave its shorter side under ``min_short_side``: then it
    is matched in pieces of about ``working_size`` along its length; a failed coarse match is
    retried at double resolution until it succeeds or the working images would exceed
    ``max_work_pixels``. ``refine_windows``/``refine_size``: local full-resolution windows used to
    refine the coarse transform; ``strip_window_matches``: coarse matches a strip pair's window
    refines at most (None: all; :data:`nacmosaic.strip_pairs.STRIP_WINDOW_MATCHES`);
    ``refine_passes``: rounds of full-resolution matching (the first
    is the refinement by the coarse fit, or the coarse match itself when the overlap was matched at
    full resolution), each later round with frame j warped by the latest fit. ``min_inliers`` and
    ``max_rms`` (pixels) reject weak pairs; ``max_points``: inliers kept per pair, spread over the
    overlap, for the adjustment; ``min_valid_fraction``: share of the working window both frames
    must cover. ``dense_retry``: a pair rejected for too few inliers is registered again with the
    matcher's dense variant, filtered by motion coherence (matchers without one are not retried);
    on a dark overlap a coarse cell gives at most one match, so the sparse grid's count is capped
    by the ground both frames see lit.
    """

    model: str = "homography"
    working_size: int = 1024
    threshold: float = 1.0
    refine_windows: int = 8
    refine_size: int = 384
    refine_passes: int = 2
    strip_window_matches: int | None = STRIP_WINDOW_MATCHES
    min_inliers: int = 25
    max_rms: float = 1.0
    max_points: int = 400
    min_valid_fraction: float = 0.05
    min_short_side: int = 256
    max_work_pixels: int = 4_000_000
    dense_retry: bool = True
    along_track: str = "auto"  # which frames are strips (nacmosaic.alongtrack): their pairs fit locally

    def validate(self) -> None:
        """Raise :class:`ParameterError` for a setting no registration can run with."""
        if self.working_size < MIN_WORKING_SIZE:
            raise ParameterError("working_size", f"{self.working_size}: must be at least {MIN_WORKING_SIZE} pixels")
        check_model(self.model)
        if self.strip_window_matches is not None and self.strip_window_matches < POINTS_PER_WINDOW:
            raise ParameterError("strip_window_matches", f"{self.strip_window_matches}: must be at least "
                                 f"{POINTS_PER_WINDOW}, the matches a strip pair keeps per window")
        if self.refine_passes < 1:
            raise ParameterError("refine_passes", f"{self.refine_passes}: must be at least 1")
        check_mode(self.along_track)
        if self.min_inliers < 1:  # below 1 every pair would pass, even one with no match at all
            raise ParameterError("min_inliers", f"{self.min_inliers}: must be at least 1")


@dataclass
class PairRegistration:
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


@dataclass(frozen=True)
class PairVerdict:
    """Build's decision on a pair's final fit: ``reason`` is ``"ok"`` or why it was rejected;
    ``rms``: residual of the inliers in pixels."""

    accepted: bool
    reason: str
    rms: float
    short_of_inliers: bool = False


def accept_pair(h: np.ndarray, points_i: np.ndarray, points_j: np.ndarray, config: RegistrationConfig,
                max_shift_px: float | None = None, shift_at: tuple[float, float] | None = None,
                strip: bool = False) -> PairVerdict:
    """Build's acceptance rule for the transform ``h`` (i -> j) and its inlier correspondences
    (N, 2 pixels): at least ``config.min_inliers`` of them, RMS residual at most ``config.max_rms``
    pixels (for a ``strip`` pair, the residual of local fits along the overlap,
    :func:`nacmosaic.strip_pairs.local_rms`), and, with ``max_shift_px``, a shift of the point
    ``shift_at`` (x, y) no larger."""
    n = len(points_i)
    err = local_rms(points_i, points_j, config.model) if strip else rms(h, points_i, points_j)
    if n < config.min_inliers:
        return PairVerdict(False, f"too few inliers ({n} < {config.min_inliers})", err, short_of_inliers=True)
    if not err <= config.max_rms:
        return PairVerdict(False, f"RMS residual {err:.2f} px > {config.max_rms} px", err)
    if max_shift_px is not None:
        if shift_at is None:
            raise ParameterError("shift_at", "is needed with max_shift_px")
        centre = np.array([shift_at], np.float64)
        shift = float(np.linalg.norm(apply(h, centre) - centre))
        if shift > max_shift_px:
            return PairVerdict(False, f"shift {shift:.0f} px exceeds the search margin", err)
    return PairVerdict(True, "ok", err)


def place_pair(points_0: np.ndarray, points_1: np.ndarray, bbox_0: tuple[float, float, float, float],
               bbox_1: tuple[float, float, float, float],
               config: RegistrationConfig = RegistrationConfig()) -> np.ndarray | None:
    """Where build places frame 1 from these matches alone, frame 0 fixed: a robust fit of
    ``config.model`` at ``config.threshold``, :func:`accept_pair`, at most ``config.max_points``
    inliers spread over their extent, then the global adjustment with each frame normalised by
    its bbox (pixel-edge coordinates, e.g. (0, 0, W, H)). Points are (N, 2) pixel-centre
    coordinates. Returns frame 1's correction (3x3: its pixel -> where frame 0 sees that ground),
    or None when build would reject the pair."""
    p0, p1 = np.asarray(points_0, np.float64), np.asarray(points_1, np.float64)
    h, inliers = estimate(p0, p1, config.model, threshold=config.threshold)
    if h is None:
        return None
    p0, p1 = p0[inliers], p1[inliers]
    if not accept_pair(h, p0, p1, config).accepted:
        return None
    keep = spread_points(p0, config.max_points)
    (c0, s0), (c1, s1) = frame_normalisation(bbox_0), frame_normalisation(bbox_1)
    placed = adjust(2, [Constraint(0, 1, p0[keep], p1[keep])], config.model, {0: np.eye(3)},
                    np.array([c0, c1]), np.array([s0, s1]))
    return placed.transforms[1]


def register_pair(frame_i: Frame, frame_j: Frame, grid: MosaicGrid, window, matcher, config: RegistrationConfig,
                  shadow_levels: tuple[float, float] = (0.0, 0.0), i: int = 0, j: int = 1,
                  max_shift_px: float | None = None) -> PairRegistration:
    """Register two frames over their overlap ``window`` (a :class:`nacmosaic.overlap.Footprint`).

    Matches the overlap at a working resolution, fits ``config.model`` with MAGSAC++, refines in
    full-resolution local windows (frame j pre-warped by the coarse fit), fits again, repeats the
    refinement with the latest fit until ``config.refine_passes`` rounds are done, and judges the
    pair with :func:`accept_pair` (``max_shift_px``: largest plausible shift, grid pixels). With
    ``config.dense_retry``, a pair short of inliers is registered once more with the matcher's
    dense variant (when it has one), filtered by motion coherence: the dense grid samples the same
    ground at several shifts, and a wrong patch repeated on each agrees with itself.
    """
    args = (frame_i, frame_j, grid, window, config, shadow_levels, i, j, max_shift_px)
    result = _register_once(matcher, *args)
    if result.accepted or not result.short_of_inliers or not config.dense_retry:
        return result
    dense = matcher.dense_variant()
    if dense is None:
        return result
    log.info("pair %s - %s: %s; matching again on the dense grid", frame_i.name, frame_j.name, result.reason)
    again = _register_once(CoherentMatcher(dense), *args)
    if again.accepted:
        again.grid_shifts = dense.grid_shifts
        return again
    result.reason += f"; on the dense grid: {again.reason}"
    return result


def too_small_reason(frame: Frame, grid: MosaicGrid) -> str | None:
    """Why ``frame`` cannot be registered on ``grid`` whatever it overlaps (its footprint, in grid
    pixels, is under :data:`MIN_WINDOW_PX` a side, e.g. a 5 x 5 px cut-out), else None. The pair's
    window can be larger, grown by the search margin, so that check alone does not see it."""
    fp = footprint(frame, grid)
    w, h = fp.x1 - fp.x0, fp.y1 - fp.y0
    if min(w, h) >= MIN_WINDOW_PX:
        return None
    return (f"{frame.name} is {w:.0f} x {h:.0f} px in the mosaic grid: too small to register "
            f"(a pair needs at least {MIN_WINDOW_PX} x {MIN_WINDOW_PX} px of common ground)")


def overlap_box(window, grid: MosaicGrid) -> tuple[int, int, int, int]:
    """The whole grid pixels (col0, row0, col1, row1) covering ``window``, clipped to the grid."""
    col0, row0 = max(int(math.floor(window.x0)), 0), max(int(math.floor(window.y0)), 0)
    col1, row1 = min(int(math.ceil(window.x1)), grid.width), min(int(math.ceil(window.y1)), grid.height)
    return col0, row0, col1, row1


def _register_once(matcher, frame_i: Frame, frame_j: Frame, grid: MosaicGrid, window, config: RegistrationConfig,
                   shadow_levels: tuple[float, float], i: int, j: int,
                   max_shift_px: float | None) -> PairRegistration:
    """One registration of the pair with ``matcher`` (see :func:`register_pair`)."""
    box = overlap_box(window, grid)
    col0, row0, col1, row1 = box
    if col1 - col0 < MIN_WINDOW_PX or row1 - row0 < MIN_WINDOW_PX:
        return PairRegistration(i, j, False, "overlap window too small")
    small = too_small_reason(frame_i, grid) or too_small_reason(frame_j, grid)
    if small is not None:  # not matched: too few common valid pixels would misname the problem
        return PairRegistration(i, j, False, small)
    job = PairJob(frame_i, frame_j, grid, box, matcher, config)
    coarse = coarse_fit(job, shadow_levels)
    if coarse.empty:
        return PairRegistration(i, j, False, NO_OVERLAP, decimation=coarse.decimation, window=box)
    common = dict(matches=coarse.matches, means=coarse.means, decimation=coarse.decimation, window=box)
    if coarse.h is None:
        n_in = int(coarse.inliers.sum())
        return PairRegistration(i, j, False, f"too few coarse inliers ({n_in} of {coarse.matches} matches)",
                                inliers=n_in, short_of_inliers=True, **common)
    fine = _fine_fit(job, coarse)
    if fine is None:
        return PairRegistration(i, j, False, "no consistent transform at full resolution", short_of_inliers=True,
                                **common)
    hf, inl_f, fi, fj = fine
    pi, pj = fi[inl_f], fj[inl_f]
    verdict = accept_pair(hf, pi, pj, config, max_shift_px, ((col0 + col1) / 2, (row0 + row1) / 2), job.strip)
    common["matches"] = max(coarse.matches, len(fi))
    result = PairRegistration(i, j, verdict.accepted, verdict.reason, inliers=int(inl_f.sum()), rms=verdict.rms,
                              h=hf, points_i=pi, points_j=pj, short_of_inliers=verdict.short_of_inliers, **common)
    budget = point_budget(box, config.max_points, config.refine_size) if job.strip else config.max_points
    if len(pi) > budget:
        keep = spread_points(pi, budget)
        result.points_i, result.points_j = pi[keep], pj[keep]
    return result


def _fine_fit(job: PairJob, coarse: CoarseFit):
    """The full-resolution fit from the coarse one: ``(h, inliers, points_i, points_j)`` over
    ``config.refine_passes`` rounds, or None when no consistent transform is found."""
    config = job.config
    p0, p1, inl = coarse.p0, coarse.p1, coarse.inliers
    if coarse.decimation > FULL_RESOLUTION:
        fi, fj = refine(job, coarse.h, p0[inl], p1[inl])
    else:  # the overlap was already matched at full resolution
        fi, fj = p0, p1
    if len(fi) < config.min_inliers:
        fi, fj = p0[inl], p1[inl]
    hf, inl_f = job.estimate(fi, fj, config.threshold)
    if hf is None:
        return None
    # The fine stage pulls each match toward its coarse cell by a share of the residual offset, so
    # one refinement leaves a bias that grows with the residual the coarse fit left; matching again
    # with frame j warped by the refined fit starts nearer zero offset.
    for _ in range(config.refine_passes - 1):
        gi, gj = refine(job, hf, fi[inl_f], fj[inl_f])
        if len(gi) < config.min_inliers:
            break
        h2, inl2 = job.estimate(gi, gj, config.threshold)
        if h2 is None:
            break
        hf, inl_f, fi, fj = h2, inl2, gi, gj
    return hf, inl_f, fi, fj
