"""Ground control for ``nacmosaic build --dem``: each frame with a known sun is registered to a
render of the DEM under that sun (:mod:`nacmosaic.dem_render`), and the result enters the global
adjustment as an absolute tie next to the frame-to-frame pairs.

A render is one more frame of the adjustment, fixed at identity (as a ``--reference`` map is),
with one pair: (frame, its render), registered by the build's own pair registration and pair
cache, on the mosaic grid decimated to the DEM's pixel (the working grid). Renders are never
composited. After the adjustment, a tie whose residual shows it disagrees with the frame's
neighbours beyond its own uncertainty is flagged and the set is solved again without it, worst
first, so one bad tie cannot drag the set.

Points and corrections are grid pixels (x, y pixel centres) of the mosaic grid; a working-grid
point p is at grid (p + 0.5) * factor - 0.5 (:func:`nacmosaic.warp.work_to_grid`). Shifts are
reported in metres east and north.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from nacbase.progress import track
from nacmosaic.dem_check import DemSource, check_dem
from nacmosaic.dem_render import TieRender, render_for_frame, working_factor
from nacmosaic.frames import frame_stats, open_frame
from nacmosaic.grid import MosaicGrid, frame_to_grid
from nacmosaic.overlap import Footprint, footprint
from nacmosaic.pair_cache import PairCache
from nacmosaic.pair_tasks import PairTask, run_pair_task
from nacmosaic.register import PairRegistration
from nacmosaic.transforms import apply, spread_points

log = logging.getLogger(__name__)

#: a tie disagrees with its neighbours when, after adjustment, it is off by more than this many
#: times its own fit RMS...
OUTLIER_SIGMAS = 3.0
#: ...and more than this many DEM pixels (what a render can pin down)
OUTLIER_MIN_DEM_PX = 1.0
#: at most this many re-solves, each dropping the worst tie
MAX_OUTLIER_ROUNDS = 5
#: working pixels of slack on a tie's largest plausible shift (the frame alone may be off)
TIE_SHIFT_SLACK_PX = 4
#: a tie enters the adjustment as this many of its inliers, spread over the frame: far fewer than
#: a pair's (adjust.PAIR_WEIGHT_POINTS), as a tie is about a DEM pixel precise where a pair is a
#: tenth of a frame pixel; the ties then set where the set lies, the pairs keep its shape
TIE_WEIGHT_POINTS = 16


@dataclass
class DemTie:
    """The tie of input frame ``frame``: ``status`` is ``used``, ``flagged`` (an outlier, left
    out of the final solve), ``rejected`` (its registration failed: ``reason``), ``no sun`` or
    ``outside the DEM``. ``render_index``: the render's index among the build's frames;
    ``result``: its registration in grid pixels (``work``: as registered, working-grid pixels);
    ``residual_px``: RMS of its points after the final adjustment (grid pixels, also for a
    flagged tie); ``seconds``: rendering and registration time."""

    frame: int
    status: str
    reason: str = ""
    render: TieRender | None = None
    render_index: int | None = None
    result: PairRegistration | None = None
    work: PairRegistration | None = None
    residual_px: float | None = None
    seconds: float = 0.0
    name: str = ""


@dataclass
class DemTies:
    """Every input frame's tie to the DEM ``source``, the working grid (mosaic grid decimated by
    ``factor``) they were registered on, and the total seconds they took."""

    source: DemSource
    factor: float
    work_grid: MosaicGrid
    ties: list[DemTie] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def grid_res(self) -> float:
        """Metres per mosaic-grid pixel."""
        return self.work_grid.res / self.factor

    def used(self) -> list[DemTie]:
        return [t for t in self.ties if t.status == "used"]

    def ground(self) -> list[int]:
        """Render indices of the ties the adjustment uses (its fixed ground frames)."""
        return [t.render_index for t in self.used()]

    def results(self) -> list[PairRegistration]:
        """The used ties' registrations in grid pixels (the adjustment's constraints)."""
        return [t.result for t in self.used()]

    def registrations(self) -> list[PairRegistration]:
        """Every registered tie as registered (working-grid pixels), for match pictures."""
        return [t.work for t in self.ties if t.work is not None]


def frame_map_bounds(fp: Footprint, grid: MosaicGrid) -> tuple[float, float, float, float]:
    """A grid footprint (pixel edges) as map bounds (minx, miny, maxx, maxy metres)."""
    x0, y0 = grid.transform * (fp.x0, fp.y0)
    x1, y1 = grid.transform * (fp.x1, fp.y1)
    return min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1)


def check_build_dem(dem_path: Path, frames, n_inputs: int, grid: MosaicGrid, margin_px: float) -> DemSource:
    """The checked DEM for the first ``n_inputs`` of ``frames`` (one-line errors, before any work)."""
    bounds = [frame_map_bounds(footprint(f, grid).grown(margin_px), grid) for f in frames[:n_inputs]]
    return check_dem(dem_path, bounds, grid)


def tie_frames(record, dem: DemSource, margin_px: float, matcher_spec, cache: PairCache, engine,
               folder: Path) -> DemTies:
    """Render the DEM for every input frame with a sun (not excluded), append the renders to
    ``record.frames`` / ``record.stats``, and register each frame to its render."""
    t0 = time.perf_counter()
    grid, n_inputs = record.grid, len(record.inputs)
    factor = working_factor(dem, grid)
    ties = DemTies(dem, factor, grid.decimated(factor))
    todo = []
    for k in track(range(n_inputs), "render the DEM", n_inputs):
        t = time.perf_counter()
        tie = _render_tie(record, dem, k, margin_px, folder)
        tie.seconds, tie.name = time.perf_counter() - t, record.frames[k].name
        ties.ties.append(tie)
        if tie.render is not None:
            todo.append(tie)
    _warn_untied(record, ties)
    _register(record, ties, todo, margin_px, matcher_spec, cache, engine)
    ties.seconds = time.perf_counter() - t0
    return ties


def _render_tie(record, dem: DemSource, k: int, margin_px: float, folder: Path) -> DemTie:
    frame = record.frames[k]
    if k in record.excluded:
        return DemTie(k, "excluded", "overlaps no other frame")
    if frame.sun is None:
        return DemTie(k, "no sun", "sun unknown (no label, index or --sun entry)")
    if k not in dem.overlapping:
        return DemTie(k, "outside the DEM", "the DEM does not reach this frame")
    window = footprint(frame, record.grid).grown(margin_px)
    render = render_for_frame(dem, frame, record.grid, window, folder)
    if render is None:
        return DemTie(k, "outside the DEM", "the DEM covers too little of this frame")
    rf = open_frame(render.path)
    record.frames.append(rf)
    record.stats.append(frame_stats(rf))
    return DemTie(k, "rendered", render=render, render_index=len(record.frames) - 1)


def _warn_untied(record, ties: DemTies) -> None:
    for status in ("no sun", "outside the DEM"):
        names = [record.frames[t.frame].name for t in ties.ties if t.status == status]
        if names:
            log.warning("%s: %s; tied to the ground only through neighbours", ", ".join(names),
                        "no sun known" if status == "no sun" else "not covered by the DEM")


def _register(record, ties: DemTies, todo: Sequence[DemTie], margin_px: float, matcher_spec, cache: PairCache,
              engine) -> None:
    """Register each rendered tie through the pair cache and ``engine``, on the working grid."""
    config, frames, stats, work, f = record.config.registration, record.frames, record.stats, ties.work_grid, \
        ties.factor
    windows = [_work_window(footprint(frames[t.frame], record.grid).grown(margin_px), f) for t in todo]
    keys = [cache.key(frames[t.frame], frames[t.render_index], w, work, matcher_spec, config)
            for t, w in zip(todo, windows)]
    results = [cache.load(key, t.frame, t.render_index) for key, t in zip(keys, todo)]
    missing = [n for n, r in enumerate(results) if r is None]
    tasks = [PairTask(frames[todo[n].frame], frames[todo[n].render_index], work, windows[n], config,
                      (stats[todo[n].frame].shadow_level, stats[todo[n].render_index].shadow_level),
                      todo[n].frame, todo[n].render_index, margin_px / f + TIE_SHIFT_SLACK_PX) for n in missing]
    for n, r in zip(missing, engine.map(run_pair_task, tasks, "tie frames to the DEM", matcher_spec)):
        cache.save(keys[n], r)
        results[n] = r
    for t, r in zip(todo, results):
        t.work, t.result = r, _weighted(to_grid(r, f))
        t.status, t.reason = ("used", "") if r.accepted else ("rejected", r.reason)
        level = logging.INFO if r.accepted else logging.WARNING
        log.log(level, "DEM tie %s: %s (%d inliers, RMS %.2f DEM px)", frames[t.frame].name,
                "accepted" if r.accepted else f"rejected: {r.reason}", r.inliers, r.rms)


def _weighted(r: PairRegistration) -> PairRegistration:
    """``r`` with at most :data:`TIE_WEIGHT_POINTS` of its inliers, spread over their extent."""
    if len(r.points_i) <= TIE_WEIGHT_POINTS:
        return r
    keep = spread_points(r.points_i, TIE_WEIGHT_POINTS)
    return replace(r, points_i=r.points_i[keep], points_j=r.points_j[keep])


def _work_window(fp: Footprint, factor: float) -> Footprint:
    """A grid footprint (pixel edges) in working-grid pixel edges."""
    return Footprint(fp.x0 / factor, fp.y0 / factor, fp.x1 / factor, fp.y1 / factor)


def to_grid(r: PairRegistration, factor: float) -> PairRegistration:
    """A working-grid registration in mosaic-grid pixels (points, transform and RMS)."""
    s = np.array([[factor, 0, 0.5 * factor - 0.5], [0, factor, 0.5 * factor - 0.5], [0, 0, 1.0]])
    h = None if r.h is None else s @ r.h @ np.linalg.inv(s)
    return replace(r, points_i=apply(s, r.points_i) if len(r.points_i) else r.points_i,
                   points_j=apply(s, r.points_j) if len(r.points_j) else r.points_j, h=h, rms=r.rms * factor,
                   decimation=r.decimation * factor)


# ---------------------------------------------------------------------------------------------
# Adjustment with the ties, outliers left out


def solve_with_ties(solve, ties: DemTies, excluded: Sequence[int]):
    """Adjust with every used tie, then, while the worst tie disagrees with its neighbours
    (:func:`disagreement_px` over its tolerance), flag it and adjust again without it.
    ``solve(results, ground, excluded)`` runs the build's adjustment; returns its last solution."""
    for _ in range(MAX_OUTLIER_ROUNDS + 1):
        unused = [t.render_index for t in ties.ties if t.render_index is not None and t.status != "used"]
        solution = solve(ties.results(), ties.ground(), [*excluded, *unused])
        _record_residuals(ties, solution)
        worst = max(ties.used(), key=lambda t: disagreement_px(t) / tolerance_px(t, ties.factor), default=None)
        if worst is None or disagreement_px(worst) <= tolerance_px(worst, ties.factor):
            return solution
        worst.status = "flagged"
        worst.reason = (f"disagrees with its neighbours by {disagreement_px(worst) * ties.grid_res:.2f} m after "
                        f"adjustment (tolerance {tolerance_px(worst, ties.factor) * ties.grid_res:.2f} m)")
        log.warning("DEM tie %s: flagged, %s; solving again without it", worst.name, worst.reason)
    return solution


def _record_residuals(ties: DemTies, solution) -> None:
    """Each rendered tie's RMS after ``solution`` (grid pixels), from the corrected frame."""
    for t in ties.ties:
        if t.result is None or not t.result.accepted:
            continue
        h = solution.transforms[t.frame]
        if h is None:
            t.residual_px = None
            continue
        d = apply(h, t.result.points_i) - t.result.points_j
        t.residual_px = float(np.sqrt(np.mean(np.sum(d ** 2, axis=1))))


def disagreement_px(t: DemTie) -> float:
    """How far (grid pixels) the adjusted frame sits from where its tie alone puts it: the
    residual after adjustment beyond the tie's own fit residual."""
    if t.residual_px is None:
        return 0.0
    return math.sqrt(max(t.residual_px ** 2 - t.result.rms ** 2, 0.0))


def tolerance_px(t: DemTie, factor: float) -> float:
    """The disagreement (grid pixels) a tie may show: :data:`OUTLIER_SIGMAS` fit RMS, at least
    :data:`OUTLIER_MIN_DEM_PX` DEM pixels."""
    return max(OUTLIER_SIGMAS * t.result.rms, OUTLIER_MIN_DEM_PX * factor)


def gain_anchors(solution, ties: DemTies | None) -> list[int]:
    """The frames whose tone gain stays 1: each group's fixed frame, or where that is a render
    (renders have no tone), the group's first input frame."""
    if ties is None:
        return list(solution.anchors)
    renders = {t.render_index for t in ties.ties if t.render_index is not None}
    out = []
    for a, g in zip(solution.anchors, solution.groups):
        out.append(a if a not in renders else next((k for k in g if k not in renders), a))
    return out


# ---------------------------------------------------------------------------------------------
# Report


def tie_report(record, ties: DemTies) -> dict:
    """The report's ``dem`` section: the DEM, the working pixel, the ground RMS (RMS over the
    used ties of their residual after adjustment) and one row per input frame."""
    res = ties.grid_res
    used = [t.residual_px for t in ties.used() if t.residual_px is not None]
    ground = float(np.sqrt(np.mean(np.square(used)))) if used else None
    return dict(file=str(ties.source.path), sha256=ties.source.sha256, pixel_m=ties.source.pixel_m,
                working_pixel_m=ties.work_grid.res, relief_m=ties.source.relief_m,
                ground_rms_m=None if ground is None else ground * res,
                ground_rms_dem_px=None if ground is None else ground / ties.factor,
                used=len(ties.used()), flagged=[t.name for t in ties.ties if t.status == "flagged"],
                seconds=ties.seconds, frames=[_tie_row(record, t, res) for t in ties.ties])


def _tie_row(record, t: DemTie, res: float) -> dict:
    row = dict(name=t.name, status=t.status, reason=t.reason, seconds=t.seconds)
    if t.render is not None:
        row.update(render=str(t.render.path), sun_grid=dict(azimuth_deg=t.render.azimuth_deg,
                                                            elevation_deg=t.render.elevation_deg),
                   dem_covered=t.render.covered)
    r = t.result
    if r is None:
        return row
    row.update(matches=r.matches, inliers=r.inliers, rms_m=r.rms * res)
    if r.h is not None:
        f = record.frames[t.frame]
        c = frame_to_grid(f, record.grid, np.array([[(f.width - 1) / 2, (f.height - 1) / 2]]))
        d = (apply(r.h, c) - c)[0] * res
        row["implied_shift_m"] = dict(east=float(d[0]), north=float(-d[1]), total=float(np.hypot(*d)))
    if t.residual_px is not None:
        row["residual_after_adjustment_m"] = t.residual_px * res
    return row
