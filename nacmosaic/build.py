"""The mosaic pipeline behind ``nacmosaic build``: a chain of stage calls

    frames -> grid and overlap graph -> pairwise registration -> global adjustment
           -> tone -> compositing (COG) -> report, preview, match pictures

Long stages keep their results in ``<out>.work/`` (pair matches) and skip work already done, so
an interrupted build resumes. Coordinates follow docs/conventions.md; corrections are 3x3
transforms in mosaic-grid pixels (see :mod:`nacmosaic.adjust`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from affine import Affine

from nacmosaic.adjust import Constraint, adjust, best_connected, solve_gains
from nacbase.atomic import atomic_output, check_output_path
from nacmosaic.compose import (ComposeConfig, Placement, compose, corrected_bbox, output_grid, shift_matrix,
                               write_cog)
from nacbase.errors import InputError, NacMosaicError, RegistrationError
from nacmosaic.frames import Frame, FrameStats, frame_stats, open_frame, open_frames
from nacmosaic.geometry import (NO_OVERLAP, PairResult, RegistrationConfig, apply, check_model, register_pair,
                                residuals, warp_to_grid)
from nacmosaic.overlap import MosaicGrid, connected_groups, footprint, isolated_frames, mosaic_grid, overlap_pairs
from nacbase.progress import track
from nacmosaic.report import preview_path, report_path, write_json, write_preview

log = logging.getLogger(__name__)

TONES = ("none", "gain")
DEFAULT_MATCHER = "loftr"
FALLBACK_MATCHER = "sift"


@dataclass(frozen=True)
class BuildConfig:
    """Options of ``nacmosaic build`` (see the CLI help for each). Lengths: ``res`` and
    ``search_margin_m`` in metres of the mosaic CRS. ``matcher`` None = the learned model when
    installed, else SIFT. ``anchor``: a frame's file name, stem or 0-based index."""

    crs: str | None = None
    res: float | None = None
    search_margin_m: float = 100.0
    matcher: str | None = None
    anchor: str | None = None
    reference: Path | None = None
    require_connected: bool = False
    tone: str = "none"
    sun_csv: Path | None = None
    matches_dir: Path | None = None
    overwrite: bool = False
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    compose: ComposeConfig = field(default_factory=ComposeConfig)


def choose_matcher(name: str | None):
    """The matcher for ``--matcher name``; with no name, the learned ``loftr`` model if its bundled
    weights are installed, else SIFT with a warning. Returns ``(matcher, name)``."""
    from nacmosaic.match.base import get_matcher

    if name:
        return get_matcher(name), name
    try:
        return get_matcher(DEFAULT_MATCHER), DEFAULT_MATCHER
    except (NacMosaicError, ImportError, OSError) as err:
        log.warning("learned matcher %r is not available (%s); falling back to %r, which is weak across "
                    "large sun-azimuth differences", DEFAULT_MATCHER, err, FALLBACK_MATCHER)
        return get_matcher(FALLBACK_MATCHER), FALLBACK_MATCHER


# ---------------------------------------------------------------------------------------------
# Stages


def load_frames(inputs: Sequence[Path], sun_csv: Path | None) -> tuple[list[Frame], list[FrameStats]]:
    """Open every frame and measure its brightness; an all-shadow or empty frame is an error."""
    frames = open_frames(inputs, sun_csv)
    stats = [frame_stats(f) for f in track(frames, "frame statistics", len(frames))]
    if len(frames) > 1:
        typical = float(np.median([s.contrast for s in stats]))
        for f, s in zip(frames, stats):
            if s.valid_fraction == 0:
                raise InputError(f"{f.path}: has no valid pixels (all nodata); remove it from the inputs")
            if s.contrast <= 0.05 * typical:
                raise InputError(f"{f.path}: all shadow (no lit terrain to register); remove it from the inputs")
    return frames, stats


def parse_crs(crs: str | None):
    """``--crs`` (authority code, PROJ string or WKT) as a rasterio CRS, None = first frame's."""
    if crs is None:
        return None
    from pyproj import CRS as PCRS
    from pyproj.exceptions import CRSError
    from rasterio.crs import CRS

    try:
        return CRS.from_wkt(PCRS.from_user_input(crs).to_wkt())
    except (CRSError, Exception) as err:  # rasterio raises CRSError subclasses of its own
        raise InputError(f"--crs {crs!r}: not a CRS PROJ knows ({str(err).splitlines()[0][:120]})") from None


def register_pairs(frames: Sequence[Frame], stats: Sequence[FrameStats], grid: MosaicGrid, pairs, matcher,
                   matcher_name: str, config: RegistrationConfig, margin_px: float, workdir: Path) -> list[PairResult]:
    """Register every overlapping pair, reusing results cached in ``workdir`` by an earlier run."""
    results = []
    for pair in track(pairs, "register pairs", len(pairs)):
        fi, fj = frames[pair.i], frames[pair.j]
        key = _pair_key(fi, fj, pair.window, grid, matcher_name, config)
        cached = _load_pair(workdir, key, pair.i, pair.j)
        if cached is None:
            cached = register_pair(fi, fj, grid, pair.window, matcher, config,
                                   (stats[pair.i].shadow_level, stats[pair.j].shadow_level), pair.i, pair.j,
                                   max_shift_px=2 * margin_px + 8)
            _save_pair(workdir, key, cached)
        level = logging.INFO if cached.accepted or cached.reason == NO_OVERLAP else logging.WARNING
        log.log(level, "pair %s - %s: %s (%d matches, %d inliers, RMS %.2f px)", fi.name, fj.name,
                "accepted" if cached.accepted else f"rejected: {cached.reason}", cached.matches, cached.inliers,
                cached.rms)
        results.append(cached)
    return results


@dataclass
class Solution:
    """Corrections per frame (None = excluded), the connected groups, each group's anchor, and
    frames left unregistered."""

    transforms: list
    groups: list
    anchors: list
    main_group: int
    pair_rms: dict
    message: str


def adjust_frames(n: int, frames: Sequence[Frame], results: Sequence[PairResult], model: str,
                  anchor: int | None, reference: int | None, excluded: Sequence[int],
                  require_connected: bool, grid: MosaicGrid) -> Solution:
    """Global adjustment over all accepted pairs, one fixed frame per connected group."""
    accepted = [r for r in results if r.accepted]
    constraints = [Constraint(r.i, r.j, r.points_i, r.points_j) for r in accepted]
    candidates = [k for k in range(n) if k not in excluded]
    groups = [g for g in connected_groups(n, [(r.i, r.j) for r in accepted]) if g[0] not in excluded or len(g) > 1]
    groups = [[k for k in g if k in candidates] for g in groups]
    groups = [g for g in groups if g]
    if reference is not None:
        main = next(gi for gi, g in enumerate(groups) if reference in g)
    elif anchor is not None:
        main = next(gi for gi, g in enumerate(groups) if anchor in g)
    else:
        main = 0
    anchors = []
    fixed = {}
    for gi, g in enumerate(groups):
        if reference is not None and reference in g:
            a = reference
        elif anchor is not None and anchor in g:
            a = anchor
        else:
            a = best_connected(g, constraints)
        anchors.append(a)
        fixed[a] = np.eye(3)
    others = [g for gi, g in enumerate(groups) if gi != main]
    if others:
        names = "; ".join(", ".join(frames[k].name for k in g) for g in others)
        what = "the reference map" if reference is not None else "the anchor's group"
        if require_connected:
            raise RegistrationError(f"frames not connected to {what} by accepted pairs: {names} "
                                    "(drop --require-connected to mosaic them at their own georeferencing)")
        log.warning("frames not connected to %s: %s; each such group is kept at its own "
                    "georeferencing", what, names)
    centres = np.zeros((n, 2))
    scales = np.ones(n)
    for k, f in enumerate(frames):
        x0, y0, x1, y1 = corrected_bbox(f, grid, np.eye(3))
        centres[k] = ((x0 + x1) / 2 - 0.5, (y0 + y1) / 2 - 0.5)
        scales[k] = max(x1 - x0, y1 - y0) / 2
    sol = adjust(n, constraints, model, fixed, centres, scales)
    transforms = list(sol.transforms)
    for k in candidates:
        if transforms[k] is None:
            transforms[k] = np.eye(3)
    for k in excluded:
        transforms[k] = None
    pair_rms = {(c.i, c.j): r for c, r in zip(constraints, sol.pair_rms)}
    return Solution(transforms, groups, anchors, main, pair_rms, sol.message)


def tone_gains(n: int, results: Sequence[PairResult], tone: str, anchors: Sequence[int]) -> np.ndarray:
    """Per-frame brightness gains (``--tone gain``), or ones."""
    if tone == "none":
        return np.ones(n)
    means = [(r.i, r.j, r.means[0], r.means[1]) for r in results if r.accepted and r.means]
    return solve_gains(n, means, anchors)


def write_mosaic(frames: Sequence[Frame], stats: Sequence[FrameStats], transforms, gains, grid: MosaicGrid,
                 output: Path, config: ComposeConfig, workdir: Path) -> tuple[MosaicGrid, int, int, dict]:
    """Composite every placed frame into ``output`` (COG, atomic). Returns the output grid, its
    offset in the working grid and compositing counts."""
    keep = [k for k, h in enumerate(transforms) if h is not None and k < len(frames)]
    bboxes = {k: corrected_bbox(frames[k], grid, transforms[k]) for k in keep}
    out_grid, c0, r0 = output_grid(grid, list(bboxes.values()))
    to_out, from_out = shift_matrix(-c0, -r0), shift_matrix(c0, r0)
    placements = []
    for k in keep:
        pull = to_out @ np.linalg.inv(transforms[k]) @ from_out
        b = bboxes[k]
        placements.append(Placement(frames[k], pull, float(gains[k]), stats[k].shadow_level,
                                    (b[0] - c0, b[1] - r0, b[2] - c0, b[3] - r0)))
    dtypes = {frames[k].dtype for k in keep}
    dtype = dtypes.pop() if len(dtypes) == 1 else "float32"
    first = frames[keep[0]]
    if np.dtype(dtype).kind == "f":
        nodata = first.nodata if first.nodata is not None else float("nan")
    else:
        nodata = first.nodata if first.nodata is not None else 0
    tmp = workdir / "mosaic.tiles.tif"
    counts = compose(placements, out_grid, tmp, dtype, nodata, config)
    with atomic_output(output) as final_tmp:
        write_cog(tmp, final_tmp)
    tmp.unlink(missing_ok=True)
    counts.update(dtype=dtype, nodata=nodata)
    return out_grid, c0, r0, counts


def write_match_pictures(frames, grid, results, directory: Path) -> int:
    """One side-by-side picture per pair of its accepted inliers (or of nothing, if rejected),
    lines coloured by their residual under the pair's final transform (red = 0, blue >= 2 px)."""
    from nacmosaic.match.base import Matches
    from nacmosaic.match.plot import write_match_plot

    directory.mkdir(parents=True, exist_ok=True)
    n = 0
    for r in track(results, "match pictures", len(results)):
        col0, row0, col1, row1 = r.window
        if col1 <= col0 or row1 <= row0 or r.reason == NO_OVERLAP:
            continue
        dec = r.decimation
        ww, wh = max(int(round((col1 - col0) / dec)), 8), max(int(round((row1 - row0) / dec)), 8)
        a = warp_to_grid(frames[r.i], grid, col0, row0, ww, wh, dec)
        b = warp_to_grid(frames[r.j], grid, col0, row0, ww, wh, dec)
        to_work = lambda p: (p - [col0, row0] + 0.5) / dec - 0.5  # noqa: E731
        if r.accepted:
            score = np.clip(1.0 - residuals(r.h, r.points_i, r.points_j) / 2.0, 0.0, 1.0)
            matches = Matches(to_work(r.points_i), to_work(r.points_j), score)
        else:
            matches = Matches.empty()
        title = (f"{frames[r.i].path.stem} - {frames[r.j].path.stem}: "
                 + (f"{r.inliers} inliers, RMS {r.rms:.2f} px (colour = residual 2 .. 0 px)" if r.accepted
                    else f"rejected ({r.reason})"))
        write_match_plot(directory / f"{frames[r.i].path.stem}__{frames[r.j].path.stem}.png",
                         np.where(a.valid, a.values, 0), np.where(b.valid, b.values, 0), matches, title=title)
        n += 1
    return n


# ---------------------------------------------------------------------------------------------
# The pipeline


def build_mosaic(inputs: Sequence[str | Path], output: str | Path, config: BuildConfig = BuildConfig()) -> dict:
    """Register and mosaic ``inputs`` into the COG ``output``; also writes ``<out>.report.json``
    and ``<out>.preview.png`` (and match pictures with ``matches_dir``). Returns the report."""
    t_start = time.perf_counter()
    inputs, output = [Path(p) for p in inputs], Path(output)
    validate(inputs, output, config)
    workdir = output.with_name(output.name + ".work")

    matcher, matcher_name = choose_matcher(config.matcher)
    frames, stats = load_frames(inputs, config.sun_csv)
    reg_frames, reg_stats, ref_index = with_reference(frames, stats, config.reference)
    anchor = _anchor_index(config.anchor, frames)
    grid = mosaic_grid(reg_frames, parse_crs(config.crs), config.res,
                       margin_m=config.search_margin_m + 4 * (config.res or 0))
    margin_px = config.search_margin_m / grid.res
    pairs = overlap_pairs([footprint(f, grid) for f in reg_frames], margin_px)
    excluded = _exclude_isolated(reg_frames, pairs, ref_index, config.require_connected)
    if anchor is not None and anchor in excluded:
        raise InputError(f"--anchor {config.anchor}: that frame overlaps no other frame")

    workdir.mkdir(parents=True, exist_ok=True)
    results = register_pairs(reg_frames, reg_stats, grid, pairs, matcher, matcher_name, config.registration,
                             margin_px, workdir)
    solution = adjust_frames(len(reg_frames), reg_frames, results, config.registration.model, anchor, ref_index,
                             excluded, config.require_connected, grid)
    gains = tone_gains(len(reg_frames), results, config.tone, solution.anchors)
    out_grid, c0, r0, counts = write_mosaic(frames, stats, solution.transforms, gains, grid, output,
                                            config.compose, workdir)
    write_preview(output, preview_path(output))
    n_pictures = write_match_pictures(reg_frames, grid, results, Path(config.matches_dir)) if config.matches_dir else 0

    report = _report(inputs, output, config, reg_frames, stats, grid, out_grid, (c0, r0), results, solution, gains,
                     matcher_name, excluded, ref_index, counts, n_pictures, time.perf_counter() - t_start)
    write_json(report_path(output), report)
    return report


def validate(inputs: Sequence[Path], output: Path, config: BuildConfig) -> None:
    """Check options and output paths before any work (never write over an input)."""
    from nacmosaic.blend import get_blender

    check_model(config.registration.model)
    if config.tone not in TONES:
        raise InputError(f"--tone {config.tone!r}: choose one of {', '.join(TONES)}")
    get_blender(config.compose.blend)
    if not config.search_margin_m >= 0:
        raise InputError(f"--search-margin {config.search_margin_m}: must be >= 0 metres")
    if config.registration.refine_passes < 1:
        raise InputError(f"--refine-passes {config.registration.refine_passes}: must be at least 1")
    all_inputs = list(inputs) + ([Path(config.reference)] if config.reference else [])
    check_output_path(output, all_inputs, config.overwrite)
    for side in (report_path(output), preview_path(output)):
        check_output_path(side, all_inputs, overwrite=True)


def with_reference(frames: list[Frame], stats: list[FrameStats], reference: Path | None):
    """Frames to register: the inputs plus the ``--reference`` map (last; not composited).
    Returns ``(frames, stats, reference index or None)``."""
    if reference is None:
        return list(frames), list(stats), None
    ref = open_frame(reference)
    if not ref.georeferenced:
        raise InputError(f"--reference {ref.path}: has no georeferencing")
    return [*frames, ref], [*stats, frame_stats(ref)], len(frames)


def _anchor_index(anchor: str | None, frames: Sequence[Frame]) -> int | None:
    if anchor is None:
        return None
    for k, f in enumerate(frames):
        if anchor in (f.name, f.path.stem, str(f.path)):
            return k
    if anchor.isdigit() and int(anchor) < len(frames):
        return int(anchor)
    raise InputError(f"--anchor {anchor!r}: not one of the input frames (give a file name or 0-based index)")


def _exclude_isolated(frames, pairs, ref_index, require_connected: bool) -> list[int]:
    isolated = isolated_frames(len(frames), pairs)
    if len(frames) == 1:
        return []
    if ref_index is not None and ref_index in isolated:
        raise InputError(f"--reference {frames[ref_index].path}: overlaps none of the frames")
    lonely = [k for k in isolated if k != ref_index]
    if lonely and len(lonely) == len([k for k in range(len(frames)) if k != ref_index]):
        raise RegistrationError("no two frames overlap (check their georeferencing or raise --search-margin)")
    for k in lonely:
        if require_connected:
            raise RegistrationError(f"{frames[k].path}: overlaps no other frame (--require-connected)")
        log.warning("%s: overlaps no other frame; excluded from the mosaic", frames[k].name)
    return lonely


# ---------------------------------------------------------------------------------------------
# Caching of pair results (resumable builds)


def _pair_key(fi: Frame, fj: Frame, window, grid: MosaicGrid, matcher_name: str, config: RegistrationConfig) -> str:
    def ident(f: Frame):
        st = f.path.stat()
        return [str(f.path.resolve()), st.st_size, st.st_mtime_ns, list(f.transform)[:6]]

    blob = json.dumps([ident(fi), ident(fj), asdict(window), list(grid.transform)[:6], grid.crs.to_wkt() if grid.crs else None,
                       matcher_name, asdict(config)], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def _save_pair(workdir: Path, key: str, r: PairResult) -> None:
    meta = dict(accepted=r.accepted, reason=r.reason, matches=r.matches, inliers=r.inliers,
                rms=None if not math.isfinite(r.rms) else r.rms, means=r.means, decimation=r.decimation,
                window=list(r.window), grid_shifts=r.grid_shifts, short_of_inliers=r.short_of_inliers)
    pairs_dir = workdir / "pairs"
    pairs_dir.mkdir(parents=True, exist_ok=True)
    with atomic_output(pairs_dir / f"{key}.npz") as tmp:
        np.savez(tmp, points_i=r.points_i, points_j=r.points_j,
                 h=np.eye(3) if r.h is None else r.h, has_h=r.h is not None, meta=json.dumps(meta))


def _load_pair(workdir: Path, key: str, i: int, j: int) -> PairResult | None:
    path = workdir / "pairs" / f"{key}.npz"
    if not path.exists():
        return None
    try:
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            return PairResult(i, j, bool(meta["accepted"]), meta["reason"], int(meta["matches"]), int(meta["inliers"]),
                              float("nan") if meta["rms"] is None else float(meta["rms"]),
                              z["h"] if bool(z["has_h"]) else None, z["points_i"], z["points_j"],
                              None if meta["means"] is None else tuple(meta["means"]), float(meta["decimation"]),
                              tuple(meta["window"]), int(meta["grid_shifts"]), bool(meta["short_of_inliers"]))
    except (OSError, ValueError, KeyError):
        log.debug("ignoring unreadable cache file %s", path)
        return None


# ---------------------------------------------------------------------------------------------
# The report


def final_geotransform(frame: Frame, grid: MosaicGrid, correction: np.ndarray) -> tuple[Affine, float]:
    """The frame's corrected georeferencing as the Affine best fitting it over the frame, and the
    largest deviation (grid pixels) of that fit from the exact (possibly projective) mapping."""
    from nacmosaic.overlap import frame_to_map

    xs, ys = np.meshgrid(np.linspace(-0.5, frame.width - 0.5, 5), np.linspace(-0.5, frame.height - 0.5, 5))
    corners = np.stack([xs.ravel(), ys.ravel()], 1)  # pixel-edge positions in pixel-centre coordinates
    m = frame_to_map(frame, corners, grid.crs)
    gx, gy = grid.map_to_pixel(m[:, 0], m[:, 1])
    g = apply(correction, np.stack([gx, gy], 1))
    mx, my = grid.pixel_to_map(g[:, 0], g[:, 1])
    a = np.hstack([corners + 0.5, np.ones((len(corners), 1))])  # Affine maps pixel-corner coordinates
    sol, *_ = np.linalg.lstsq(a, np.stack([mx, my], 1), rcond=None)
    aff = Affine(sol[0, 0], sol[1, 0], sol[2, 0], sol[0, 1], sol[1, 1], sol[2, 1])
    fit = np.stack([mx, my], 1) - a @ sol
    return aff, float(np.abs(fit).max() / grid.res)


def _report(inputs, output, config, frames, stats, grid, out_grid, offset, results, solution, gains, matcher_name,
            excluded, ref_index, counts, n_pictures, seconds) -> dict:
    n_input = len(inputs)
    group_of = {k: gi for gi, g in enumerate(solution.groups) for k in g}
    frame_rows = []
    for k, f in enumerate(frames[:n_input]):
        row = dict(file=str(f.path), name=f.name, width=f.width, height=f.height, dtype=f.dtype,
                   georeferenced=f.georeferenced, input_transform=list(f.transform)[:6],
                   sun=None if f.sun is None else asdict(f.sun))
        h = solution.transforms[k]
        if h is None:
            row.update(status="excluded", reason="overlaps no other frame")
        else:
            aff, dev = final_geotransform(f, grid, h)
            centre = np.array([[(f.width - 1) / 2, (f.height - 1) / 2]])
            from nacmosaic.overlap import frame_to_map

            m0 = frame_to_map(f, centre, grid.crs)[0]
            gx, gy = grid.map_to_pixel(np.array([m0[0]]), np.array([m0[1]]))
            g1 = apply(h, np.stack([gx, gy], 1))[0]
            m1 = np.array(grid.pixel_to_map(g1[0], g1[1]))
            shift_m = m1 - m0
            gi = group_of.get(k)
            status = "registered" if gi is not None and len(solution.groups[gi]) > 1 else "unregistered"
            row.update(status=status, group=gi, anchor=bool(gi is not None and solution.anchors[gi] == k),
                       correction_grid_px=h, transform=list(aff)[:6], affine_fit_max_error_px=dev,
                       shift_m=dict(east=shift_m[0], north=shift_m[1], total=float(np.hypot(*shift_m))),
                       shift_px=dict(x=shift_m[0] / f.pixel_size, y=-shift_m[1] / f.pixel_size,
                                     total=float(np.hypot(*shift_m)) / f.pixel_size),
                       gain=float(gains[k]), stats=asdict(stats[k]))
        frame_rows.append(row)
    pair_rows = []
    for r in results:
        si, sj = frames[r.i].sun, frames[r.j].sun
        daz = None if si is None or sj is None else abs((si.azimuth_deg - sj.azimuth_deg + 180) % 360 - 180)
        pair_rows.append(dict(frames=[frames[r.i].name, frames[r.j].name], accepted=r.accepted, reason=r.reason,
                              matches=r.matches, inliers=r.inliers, rms_px=r.rms,
                              rms_after_adjustment_px=solution.pair_rms.get((r.i, r.j)),
                              sun_azimuth_difference_deg=daz, matcher=matcher_name, working_decimation=r.decimation,
                              grid_shifts=r.grid_shifts))
    return dict(
        output=str(output), inputs=[str(p) for p in inputs],
        reference=None if ref_index is None else str(frames[ref_index].path),
        crs=None if grid.crs is None else grid.crs.to_wkt(),
        grid=dict(transform=list(out_grid.transform)[:6], width=out_grid.width, height=out_grid.height,
                  res_m=out_grid.res, offset_in_working_grid=list(offset)),
        matcher=matcher_name, model=config.registration.model, blend=config.compose.blend, tone=config.tone,
        search_margin_m=config.search_margin_m,
        groups=[[frames[k].name for k in g] for g in solution.groups],
        anchors=[frames[k].name for k in solution.anchors],
        excluded=[frames[k].name for k in excluded],
        adjustment=solution.message, frames=frame_rows, pairs=pair_rows, compose=counts,
        match_pictures=n_pictures, seconds=seconds,
    )
