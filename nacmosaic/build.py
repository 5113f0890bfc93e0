"""The mosaic pipeline behind ``nacmosaic build``: a chain of stage calls

    frames -> grid and overlap graph -> pairwise registration -> global adjustment
           -> tone -> compositing (COG) -> report, preview, match pictures

Long stages keep their results in ``<out>.work/`` (pair matches, :mod:`nacmosaic.pair_cache`) and
skip work already done, so an interrupted build resumes. Coordinates follow docs/conventions.md;
corrections are 3x3 transforms in mosaic-grid pixels (see :mod:`nacmosaic.adjust`).
"""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from nacbase.atomic import check_output_path
from nacbase.errors import ModelError, ParameterError, RegistrationError, first_line
from nacbase.progress import track
from nacmosaic.alongtrack import DEFAULT_KNOT_SPACING_LINES, check_spacing
from nacmosaic.alongtrack_plot import check_plots_dir, write_displacement_plots
from nacmosaic.compose import ComposeConfig, write_mosaic
from nacmosaic.dem_tie import check_build_dem, gain_anchors, solve_with_ties, tie_frames
from nacmosaic.engine import check_engine_options, open_engine
from nacmosaic.frames import (Frame, FrameStats, drop_duplicate_paths, first_placed, frame_stats, open_frame,
                              open_frames)
from nacmosaic.grid import mosaic_grid
from nacmosaic.match_pictures import write_match_pictures
from nacmosaic.matcher_spec import MatcherSpec
from nacmosaic.overlap import footprint, isolated_frames, overlap_pairs
from nacmosaic.pair_cache import PairCache
from nacmosaic.pair_tasks import PairTask, run_pair_task
from nacmosaic.register import NO_OVERLAP, PairRegistration, RegistrationConfig
from nacmosaic.report import BuildRecord, build_report, preview_path, report_path, write_json, write_preview
from nacmosaic.qgis_project import qgis_output_paths, write_qgis_outputs
from nacmosaic.lit_check import check_frames_lit
from nacmosaic.solve import TONES, adjust_frames, tone_gains
from nacmosaic.units import unit_scales
from nacmosaic.worklock import WorkLock, remove_stale_temporaries

log = logging.getLogger(__name__)

DEFAULT_MATCHER = "loftr"
FALLBACK_MATCHER = "sift"

#: output pixels of spare grid around the search margin, for resampling at the grid's edge
GRID_MARGIN_PIXELS = 4
#: a pair's shift may reach this many search margins (each frame may be off by one)...
MAX_SHIFT_MARGINS = 2
#: ...plus this slack (grid pixels) for the fit's own error at the window centre
SHIFT_SLACK_PX = 8


@dataclass(frozen=True)
class BuildConfig:
    """Options of ``nacmosaic build`` (see the CLI help for each). Lengths: ``res`` and
    ``search_margin_m`` in metres of the mosaic CRS. ``matcher`` None = the learned model when
    installed, else SIFT. ``anchor``: a frame's file name, stem or 0-based index. ``workers``:
    processes of a local Dask cluster running pair registration and compositing tiles (1 = this
    process alone); ``scheduler``: address of a running ``dask.distributed`` scheduler to use
    instead (see :mod:`nacmosaic.engine`)."""

    crs: str | None = None
    res: float | None = None
    search_margin_m: float = 100.0
    matcher: str | None = None
    anchor: str | None = None
    reference: Path | None = None
    dem: Path | None = None  # ground control: frames tied to renders of this DEM (nacmosaic.dem_tie)
    require_connected: bool = False
    tone: str = "none"
    sun_csv: Path | None = None
    index: Path | None = None  # LROC CUMINDEX.TAB: sun geometry by product id (nacmosaic.index_sun)
    index_label: Path | None = None  # its PDS3 label, when not beside it
    matches_dir: Path | None = None
    overwrite: bool = False
    fresh: bool = False  # clear the pair cache in <out>.work/pairs before registering
    workers: int = 1
    scheduler: str | None = None
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    # knots of the strips' displacement along track (registration.along_track picks the strips)
    knot_spacing_lines: float = DEFAULT_KNOT_SPACING_LINES
    compose: ComposeConfig = field(default_factory=ComposeConfig)

    def validate(self) -> None:
        """Raise :class:`ParameterError` for an option no build can run with."""
        self.compose.validate()
        self.registration.validate()
        if self.tone not in TONES:
            raise ParameterError("tone", f"{self.tone!r}: choose one of {', '.join(TONES)}")
        if not self.search_margin_m >= 0:
            raise ParameterError("search_margin_m", f"{self.search_margin_m}: must be >= 0 metres")
        check_engine_options(self.workers, self.scheduler)
        check_spacing(self.knot_spacing_lines)
        if self.index is not None:
            from nacmosaic.products.cumindex import label_beside

            if not Path(self.index).is_file():
                raise ParameterError("index", f"{self.index}: no such file")
            label_beside(self.index, self.index_label)


def build_mosaic(inputs: Sequence[str | Path], output: str | Path, config: BuildConfig = BuildConfig(),
                 engine=None) -> dict:
    """Register and mosaic ``inputs`` into the COG ``output``; also writes ``<out>.report.json``
    and ``<out>.preview.png`` (and match pictures with ``matches_dir``). Returns the report.
    ``engine`` (:mod:`nacmosaic.engine`) runs pair registration and compositing tiles; None = the
    one ``config.workers`` / ``config.scheduler`` name, opened and closed here. Every engine
    writes the same bytes."""
    t_start = time.perf_counter()
    inputs, output = drop_duplicate_paths(inputs), Path(output)  # a frame given twice is used once
    validate(inputs, output, config)
    # one build per output at a time; what a killed run of it left is removed once locked
    with WorkLock(output.with_name(output.name + ".work"), output) as lock:
        remove_stale_temporaries([output, report_path(output), preview_path(output), *qgis_output_paths(output)])
        if engine is None:
            with open_engine(config.workers, config.scheduler) as opened:
                return _build(inputs, output, config, opened, t_start, lock)
        return _build(inputs, output, config, engine, t_start, lock)


def _build(inputs: list[Path], output: Path, config: BuildConfig, engine, t_start: float, lock: WorkLock) -> dict:
    """The stages of :func:`build_mosaic`, on validated arguments (``t_start``: its start time),
    with ``lock`` held on the work folder."""
    workdir = lock.workdir

    matcher, matcher_name, fallback = choose_matcher(config.matcher)
    matcher_spec = MatcherSpec.of(matcher_name, matcher)
    record = BuildRecord(inputs, output, config, matcher_name, matcher_fallback=fallback)
    frames, stats, place = _load_inputs(record, config)
    record.frames, record.stats, record.ref_index = with_reference(frames, stats, config.reference)
    anchor = anchor_index(config.anchor, frames)
    margin_m = _search_margin_m(frames, config.search_margin_m, place)
    record.grid = mosaic_grid(record.frames, parse_crs(config.crs), config.res,
                              margin_m=margin_m + GRID_MARGIN_PIXELS * (config.res or 0))
    margin_px = margin_m / record.grid.res
    dem = check_build_dem(config.dem, record.frames, len(record.inputs), record.grid, margin_px) if config.dem else None
    pairs = overlap_pairs([footprint(f, record.grid) for f in record.frames], margin_px)
    record.excluded = exclude_isolated(record.frames, pairs, record.ref_index, config.require_connected)
    if anchor is not None and anchor in record.excluded:
        raise ParameterError("anchor", f"{config.anchor}: that frame overlaps no other frame")

    cache = PairCache(workdir)
    if config.fresh:
        cache.clear()
    record.results = register_pairs(record, pairs, matcher_spec, margin_px, cache, engine)
    if place is not None:  # index priors: move them by their pair fits before the adjustment
        from nacmosaic.index_reseat import reseat

        record.frames, record.results, _ = reseat(record.frames, record.results, record.grid)
        frames = record.frames[:len(frames)]
    if dem is not None:  # renders join record.frames after the inputs (and the reference), never composited
        record.dem_ties = tie_frames(record, dem, margin_px, matcher_spec, PairCache(workdir), engine, workdir / "dem")
    solve = functools.partial(_adjust, record, config, anchor)
    record.solution = solve() if dem is None else solve_with_ties(solve, record.dem_ties, record.excluded)
    record.units, record.gains = _gains(record, frames, stats)
    record.mosaic = write_mosaic(frames, stats, record.solution.transforms, record.gains, record.grid, output,
                                 config.compose, lock.scratch("mosaic.tiles", ".tif"), engine,
                                 displacements=record.solution.displacements)
    write_preview(output, preview_path(output))
    record.displacement_plots = write_displacement_plots(record, output)
    if config.matches_dir:
        record.match_pictures = _match_pictures(record, Path(config.matches_dir))
    report = build_report(record, time.perf_counter() - t_start)
    write_json(report_path(output), report)
    write_qgis_outputs(record, report)  # <out>.footprints.gpkg and <out>.qgs
    return report


def _load_inputs(record: BuildRecord, config: BuildConfig):
    """The input frames and their statistics, placed by the index where they have no map
    georeferencing and given its sun geometry. Returns ``(frames, stats, placer or None)``."""
    place = None
    if config.index is not None:  # priors from index footprints for unprojected frames
        from nacmosaic.index_placement import index_placer

        place = index_placer(config.index, config.index_label, parse_crs(config.crs))
    frames, stats = load_frames(record.inputs, config.sun_csv, place)
    if config.index is not None:
        from nacmosaic.index_sun import with_index_sun

        frames = with_index_sun(frames, config.index, config.index_label, parse_crs(config.crs) or first_placed(frames).crs,
                                rows=place.rows)
        record.inputs = [f.path for f in frames]  # an unprojected frame the index lacks is left out
    return frames, stats, place


def _search_margin_m(frames: Sequence[Frame], asked_m: float, place) -> float:
    """The search margin (metres): as asked, or with index priors (``place``) at least what covers
    the least certain prior (:func:`nacmosaic.index_placement.search_margin_m`)."""
    if place is None:
        return asked_m
    from nacmosaic.index_placement import search_margin_m

    return search_margin_m(frames, asked_m)


def _gains(record: BuildRecord, frames: Sequence[Frame], stats: Sequence[FrameStats]):
    """The mosaic's units (:mod:`nacmosaic.units`) and each frame's gain: its units' factor times
    its tone gain. Only composited ``frames`` count for units: a reference map or a DEM render has
    units of its own that no mosaic pixel takes."""
    anchors = gain_anchors(record.solution, record.dem_ties)
    units = unit_scales(frames, stats, _units_reference(anchors, record.solution, len(frames)))
    factors = np.ones(len(record.frames))
    factors[:len(frames)] = units.factors
    return units, tone_gains(len(record.frames), record.results, record.config.tone, anchors, factors)


def _match_pictures(record: BuildRecord, folder: Path) -> list:
    """One picture per pair, and with ``--dem`` one per frame beside its render."""
    pictures = write_match_pictures(record.frames, record.grid, record.results, folder)
    if record.dem_ties is not None:  # on the working grid frame and render were matched on
        pictures += write_match_pictures(record.frames, record.dem_ties.work_grid,
                                         record.dem_ties.registrations(), folder)
    return pictures


def _adjust(record: BuildRecord, config: BuildConfig, anchor: int | None, ties=(), ground=(), excluded=None):
    """The global adjustment over the accepted pairs plus ``ties`` (DEM ties, whose renders
    ``ground`` are fixed), leaving out ``excluded`` (default: the build's excluded frames)."""
    return adjust_frames(record.frames, [*record.results, *ties], config.registration.model, anchor,
                         record.ref_index, record.excluded if excluded is None else excluded,
                         config.require_connected, record.grid, config.registration.along_track, config.knot_spacing_lines,
                         ground=ground)


def _units_reference(anchors: Sequence[int], solution, n_inputs: int) -> int:
    """The input frame whose units the mosaic takes: the main group's tone anchor when it is an
    input frame (not the reference map or a DEM render), else the first input frame."""
    main = anchors[solution.main_group] if anchors else 0
    return main if main < n_inputs else 0


def validate(inputs: Sequence[Path], output: Path, config: BuildConfig) -> None:
    """Check options and output paths before any work (never write over an input)."""
    config.validate()
    all_inputs = list(inputs) + [Path(p) for p in (config.reference, config.dem) if p]
    check_output_path(output, all_inputs, config.overwrite)
    for side in (report_path(output), preview_path(output), *qgis_output_paths(output)):
        check_output_path(side, all_inputs, config.overwrite)  # side outputs obey --overwrite too
    check_plots_dir(output, config.overwrite)  # <out>.alongtrack/ as well


def choose_matcher(name: str | None):
    """The matcher called ``name``; with no name, the learned ``loftr`` model, or SIFT with a
    warning when no learned model is installed at all. A learned model that is installed but
    damaged (a graph failing its checksum) is a ModelError, never a silent fallback. Returns
    ``(matcher, name, fallback)``: ``fallback`` says why SIFT stands in, else None."""
    from nacmosaic.match.base import get_matcher
    from nacmosaic.match.manifest import BUNDLED_MANIFEST, MODELS_DIR, bundled_manifest_path

    if name:
        return get_matcher(name), name, None
    if bundled_manifest_path() is None:
        fallback = f"no learned model installed ({MODELS_DIR / BUNDLED_MANIFEST} is missing)"
        log.warning("%s; falling back to %r, which is weak across large sun-azimuth differences",
                    fallback, FALLBACK_MATCHER)
        return get_matcher(FALLBACK_MATCHER), FALLBACK_MATCHER, fallback
    try:
        return get_matcher(DEFAULT_MATCHER), DEFAULT_MATCHER, None
    except ModelError as err:
        raise ModelError(f"{err}; the installed learned model is damaged: reinstall nacmosaic, or pass "
                         f"--matcher {FALLBACK_MATCHER} to build without it") from None


# ---------------------------------------------------------------------------------------------
# Input stages


def load_frames(inputs: Sequence[Path], sun_csv: Path | None, place=None) -> tuple[list[Frame], list[FrameStats]]:
    """Open every frame (``place``: see :func:`nacmosaic.frames.open_frames`) and measure its
    brightness; an all-shadow or empty frame is an error."""
    frames = open_frames(inputs, sun_csv, place)
    stats = [frame_stats(f) for f in track(frames, "frame statistics", len(frames))]
    if len(frames) > 1:
        check_frames_lit(frames, stats)  # all nodata or all shadow, among frames of the same units
    return frames, stats


def parse_crs(crs: str | None):
    """``crs`` (authority code, PROJ string or WKT) as a rasterio CRS, None = first frame's."""
    if crs is None:
        return None
    from pyproj import CRS as PCRS
    from pyproj.exceptions import CRSError
    from rasterio.crs import CRS

    try:
        return CRS.from_wkt(PCRS.from_user_input(crs).to_wkt())
    except (CRSError, Exception) as err:  # rasterio raises CRSError subclasses of its own
        raise ParameterError("crs", f"{crs!r}: not a CRS PROJ knows ({first_line(err, 120)})") from None


def with_reference(frames: list[Frame], stats: list[FrameStats], reference: Path | None):
    """Frames to register: the inputs plus the ``reference`` map (last; not composited).
    Returns ``(frames, stats, reference index or None)``."""
    if reference is None:
        return list(frames), list(stats), None
    ref = open_frame(reference)
    if not ref.georeferenced:
        raise ParameterError("reference", f"{ref.path}: has no georeferencing")
    return [*frames, ref], [*stats, frame_stats(ref)], len(frames)


def anchor_index(anchor: str | None, frames: Sequence[Frame]) -> int | None:
    """The index of the frame ``anchor`` names (file name, stem, path or 0-based index)."""
    if anchor is None:
        return None
    for k, f in enumerate(frames):
        if anchor in (f.name, f.path.stem, str(f.path)):
            return k
    if anchor.isdigit() and int(anchor) < len(frames):
        return int(anchor)
    raise ParameterError("anchor", f"{anchor!r}: not one of the input frames (give a file name or 0-based index)")


def exclude_isolated(frames: Sequence[Frame], pairs, ref_index: int | None, require_connected: bool) -> list[int]:
    """Indices of the frames that overlap no other (left out of the mosaic, with a warning)."""
    isolated = isolated_frames(len(frames), pairs)
    if len(frames) == 1:
        return []
    if ref_index is not None and ref_index in isolated:
        raise ParameterError("reference", f"{frames[ref_index].path}: overlaps none of the frames")
    lonely = [k for k in isolated if k != ref_index]
    if lonely and len(lonely) == len([k for k in range(len(frames)) if k != ref_index]):
        raise RegistrationError("no two frames overlap (check their georeferencing or raise the search margin)")
    for k in lonely:
        if require_connected:
            raise RegistrationError(f"{frames[k].path}: overlaps no other frame (require_connected)")
        log.warning("%s: overlaps no other frame; excluded from the mosaic", frames[k].name)
    return lonely


# ---------------------------------------------------------------------------------------------
# Registration stage


def max_shift_px(margin_px: float) -> float:
    """The largest plausible pair shift (grid pixels) for a search margin of ``margin_px``."""
    return MAX_SHIFT_MARGINS * margin_px + SHIFT_SLACK_PX


def register_pairs(record: BuildRecord, pairs, matcher_spec: MatcherSpec, margin_px: float, cache: PairCache,
                   engine) -> list[PairRegistration]:
    """Register every overlapping pair of ``record.frames``, reusing results in ``cache``; the
    pairs not cached run as tasks on ``engine`` and are cached as their results arrive."""
    config, frames, stats, grid = record.config.registration, record.frames, record.stats, record.grid
    keys = [cache.key(frames[p.i], frames[p.j], p.window, grid, matcher_spec, config) for p in pairs]
    results = [cache.load(key, p.i, p.j) for key, p in zip(keys, pairs)]
    for r in results:
        if r is not None:
            _log_pair(frames, r, " (cached)")
    todo = [n for n, r in enumerate(results) if r is None]
    tasks = [PairTask(frames[pairs[n].i], frames[pairs[n].j], grid, pairs[n].window, config,
                      (stats[pairs[n].i].shadow_level, stats[pairs[n].j].shadow_level), pairs[n].i, pairs[n].j,
                      max_shift_px(margin_px)) for n in todo]
    for n, r in zip(todo, engine.map(run_pair_task, tasks, "register pairs", matcher_spec)):
        cache.save(keys[n], r)
        results[n] = r
        _log_pair(frames, r)
    return results


def _log_pair(frames, r: PairRegistration, note: str = "") -> None:
    level = logging.INFO if r.accepted or r.reason == NO_OVERLAP else logging.WARNING
    rms = f"RMS {r.rms:.2f} px" if np.isfinite(r.rms) else "no fit"  # never "RMS nan px"
    log.log(level, "pair %s - %s: %s (%d matches, %d inliers, %s)%s", frames[r.i].name, frames[r.j].name,
            "accepted" if r.accepted else f"rejected: {r.reason}", r.matches, r.inliers, rms, note)
