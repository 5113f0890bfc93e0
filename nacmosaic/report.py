"""Build outputs besides the mosaic: ``<out>.report.json`` (assembled from a :class:`BuildRecord`
gathered along the build) and a preview PNG. Everything is written atomically.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from affine import Affine
from rasterio.enums import Resampling

from nacbase.atomic import atomic_output
from nacbase.rasters import open_raster
from nacmosaic.frames import Frame, FrameStats
from nacmosaic.grid import MosaicGrid, frame_to_grid, frame_to_map
from nacmosaic.match.base import to_uint8
from nacmosaic.register import PairRegistration
from nacmosaic.transforms import apply

if TYPE_CHECKING:
    from nacmosaic.alongtrack import Displacement
    from nacmosaic.build import BuildConfig
    from nacmosaic.compose import WrittenMosaic
    from nacmosaic.solve import Solution

#: points per side of the grid over which a frame's corrected georeferencing is fitted by an Affine
AFFINE_FIT_POINTS = 5
#: longest side (pixels) of the preview PNG
PREVIEW_MAX_SIDE = 1024


def report_path(output: Path) -> Path:
    """``mosaic.tif`` -> ``mosaic.report.json``."""
    return output.with_name(output.stem + ".report.json")


def preview_path(output: Path) -> Path:
    """``mosaic.tif`` -> ``mosaic.preview.png``."""
    return output.with_name(output.stem + ".preview.png")


def _clean(obj):
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: Path, data: dict) -> None:
    """Write ``data`` as indented JSON (NaN becomes null)."""
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(_clean(data), indent=2) + "\n")


def write_preview(mosaic: Path, path: Path, max_side: int = PREVIEW_MAX_SIDE) -> None:
    """A grey PNG of the mosaic (read from its overviews) at most ``max_side`` pixels a side,
    stretched by robust percentiles; nodata is transparent."""
    from PIL import Image

    with open_raster(mosaic) as ds:
        scale = max(ds.width, ds.height) / max_side
        scale = max(scale, 1.0)
        shape = (max(int(ds.height / scale), 1), max(int(ds.width / scale), 1))
        data = ds.read(1, out_shape=shape, resampling=Resampling.average)
        valid = ds.read_masks(1, out_shape=shape, resampling=Resampling.nearest) > 0
    grey = to_uint8(data, valid)
    rgba = np.dstack([grey, grey, grey, np.where(valid, 255, 0).astype(np.uint8)])
    with atomic_output(path) as tmp:
        Image.fromarray(rgba, "RGBA").save(tmp, format="PNG")


# ---------------------------------------------------------------------------------------------
# report.json


@dataclass
class BuildRecord:
    """What ``report.json`` reports, gathered stage by stage as a build runs. ``frames`` and
    ``stats`` are the registered frames (the inputs, then the reference map if any); ``grid`` is
    the working grid; ``excluded`` and ``ref_index`` are indices into ``frames``."""

    inputs: list[Path]
    output: Path
    config: "BuildConfig"
    matcher_name: str
    matcher_fallback: str | None = None  # why SIFT stands in for the learned matcher, None = it does not
    frames: list[Frame] = field(default_factory=list)
    stats: list[FrameStats] = field(default_factory=list)
    ref_index: int | None = None
    grid: MosaicGrid | None = None
    excluded: list[int] = field(default_factory=list)
    results: list[PairRegistration] = field(default_factory=list)
    solution: "Solution | None" = None
    gains: np.ndarray | None = None
    units: object = None  # nacmosaic.units.UnitScales: the mosaic's units and each group's factor
    mosaic: "WrittenMosaic | None" = None
    match_pictures: int = 0
    displacement_plots: list = field(default_factory=list)  # pictures of the strips' displacements
    dem_ties: object = None  # --dem: the frames' ties to the ground (nacmosaic.dem_tie.DemTies)


def build_report(record: BuildRecord, seconds: float) -> dict:
    """The ``report.json`` content of a finished build (``seconds``: its wall time)."""
    frames, solution, config, out_grid = record.frames, record.solution, record.config, record.mosaic.grid
    return dict(
        output=str(record.output), inputs=[str(p) for p in record.inputs],
        reference=None if record.ref_index is None else str(frames[record.ref_index].path),
        crs=None if record.grid.crs is None else record.grid.crs.to_wkt(),
        grid=dict(transform=list(out_grid.transform)[:6], width=out_grid.width, height=out_grid.height,
                  res_m=out_grid.res, offset_in_working_grid=list(record.mosaic.offset)),
        matcher=record.matcher_name, matcher_fallback=record.matcher_fallback, model=config.registration.model, blend=config.compose.blend,
        tone=config.tone, search_margin_m=config.search_margin_m,
        index=None if config.index is None else dict(
            table=str(config.index), label=None if config.index_label is None else str(config.index_label)),
        groups=[[frames[k].name for k in g] for g in solution.groups],
        anchors=[frames[k].name for k in solution.anchors],
        excluded=[frames[k].name for k in record.excluded],
        adjustment=solution.message, frames=[_frame_row(record, k) for k in range(len(record.inputs))],
        pairs=[_pair_row(record, r) for r in record.results], compose=record.mosaic.counts,
        units=None if record.units is None else record.units.record(record.frames),
        match_pictures=record.match_pictures, seconds=seconds, dem=_dem_section(record),
        along_track=dict(mode=config.registration.along_track, knot_spacing_lines=config.knot_spacing_lines,
                         plots=[str(p) for p in record.displacement_plots]),
    )


def _dem_section(record: BuildRecord) -> dict | None:
    """``--dem``: the DEM, the ground RMS and each frame's tie (:func:`nacmosaic.dem_tie.tie_report`)."""
    if record.dem_ties is None:
        return None
    from nacmosaic.dem_tie import tie_report

    return tie_report(record, record.dem_ties)


def _frame_row(record: BuildRecord, k: int) -> dict:
    """One input frame's entry: its input, then where the build placed it (or why not)."""
    f, grid, solution = record.frames[k], record.grid, record.solution
    row = dict(file=str(f.path), name=f.name, width=f.width, height=f.height, dtype=f.dtype,
               georeferenced=f.georeferenced, input_transform=list(f.transform)[:6],
               sun=None if f.sun is None else asdict(f.sun), prior=_prior(f, record.config.search_margin_m))
    h = solution.transforms[k]
    if h is None:
        row.update(status="excluded", reason="overlaps no other frame")
        return row
    disp = solution.displacements[k] if k < len(solution.displacements) else None
    aff, dev = final_geotransform(f, grid, h, disp)
    shift_m = _centre_shift_m(f, grid, h)
    total_m = float(np.hypot(*shift_m))
    gi = {m: gi for gi, g in enumerate(solution.groups) for m in g}.get(k)
    status = "registered" if gi is not None and len(solution.groups[gi]) > 1 else "unregistered"
    row.update(status=status, group=gi, anchor=bool(gi is not None and solution.anchors[gi] == k),
               correction_grid_px=h, transform=list(aff)[:6], affine_fit_max_error_px=dev,
               shift_m=dict(east=shift_m[0], north=shift_m[1], total=total_m),
               shift_px=dict(x=shift_m[0] / f.pixel_size, y=-shift_m[1] / f.pixel_size,
                             total=total_m / f.pixel_size),
               gain=float(record.gains[k]), stats=asdict(record.stats[k]))
    if f.placement is not None:  # the total move from the index prior, re-seating included
        from nacmosaic.index_reseat import moved_from_prior_m

        row["prior"]["moved_m"] = moved_from_prior_m(f, grid, h)
    if disp is not None:  # a strip: its displacement along track, grid pixels, added to the correction
        row.update(along_track=disp.curve())
    return row


def _prior(f: Frame, margin_m: float) -> dict:
    """Where the frame's input placement came from, its expected error and the search margin it
    got (metres); ``shift_m`` is how far registration moved it from there."""
    p = f.placement
    if p is None:
        return dict(source="georeferencing" if f.georeferenced else "first frame's pixel frame",
                    error_m=None, search_margin_m=margin_m)
    return dict(source=p.source, error_m=p.error_m, search_margin_m=max(p.margin_m, margin_m),
                reseat_grid_px=None if p.reseat_grid_px is None else np.asarray(p.reseat_grid_px).tolist())


def _pair_row(record: BuildRecord, r: PairRegistration) -> dict:
    """One registered pair's entry."""
    si, sj = record.frames[r.i].sun, record.frames[r.j].sun
    daz = None if si is None or sj is None else abs((si.azimuth_deg - sj.azimuth_deg + 180) % 360 - 180)
    return dict(frames=[record.frames[r.i].name, record.frames[r.j].name], accepted=r.accepted, reason=r.reason,
                matches=r.matches, inliers=r.inliers, rms_px=r.rms,
                rms_after_adjustment_px=record.solution.pair_rms.get((r.i, r.j)),
                sun_azimuth_difference_deg=daz, matcher=record.matcher_name, working_decimation=r.decimation,
                grid_shifts=r.grid_shifts)


def _centre_shift_m(frame: Frame, grid: MosaicGrid, correction: np.ndarray) -> np.ndarray:
    """How far (map metres, east and north) the correction moves the frame's centre pixel."""
    centre = np.array([[(frame.width - 1) / 2, (frame.height - 1) / 2]])
    m0 = frame_to_map(frame, centre, grid.crs)[0]
    g1 = apply(correction, frame_to_grid(frame, grid, centre))[0]
    return np.array(grid.pixel_to_map(g1[0], g1[1])) - m0


def final_geotransform(frame: Frame, grid: MosaicGrid, correction: np.ndarray,
                       displacement: "Displacement | None" = None) -> tuple[Affine, float]:
    """The frame's corrected georeferencing as the Affine best fitting its plane ``correction``
    over the frame, and the largest per-axis distance (grid pixels) between that Affine and where
    the build places the frame: the exact (possibly projective) plane mapping, plus for a strip
    its along-track ``displacement`` (:class:`nacmosaic.alongtrack.Displacement`), checked on
    every line. So a strip's Affine holds only to within that distance (for a drifting strip,
    about its displacement's extremes): its exact placement needs the ``along_track`` curve. The displacement
    stays out of the fit: over the frame's lines it has zero mean and (unless the model is
    ``translation``) zero linear trend by construction, so it would leave the least-squares
    Affine over the whole frame as it is."""
    n = AFFINE_FIT_POINTS
    xs, ys = np.meshgrid(np.linspace(-0.5, frame.width - 0.5, n), np.linspace(-0.5, frame.height - 0.5, n))
    corners = np.stack([xs.ravel(), ys.ravel()], 1)  # pixel-edge positions in pixel-centre coordinates
    g = apply(correction, frame_to_grid(frame, grid, corners))
    mx, my = grid.pixel_to_map(g[:, 0], g[:, 1])
    a = np.hstack([corners + 0.5, np.ones((len(corners), 1))])  # Affine maps pixel-corner coordinates
    sol, *_ = np.linalg.lstsq(a, np.stack([mx, my], 1), rcond=None)
    aff = Affine(sol[0, 0], sol[1, 0], sol[2, 0], sol[0, 1], sol[1, 1], sol[2, 1])
    fit = np.stack([mx, my], 1) - a @ sol
    if displacement is None:
        return aff, float(np.abs(fit).max() / grid.res)
    lines = np.concatenate([[-0.5], np.arange(frame.height, dtype=np.float64), [frame.height - 0.5]])
    xs, ys = np.meshgrid(np.linspace(-0.5, frame.width - 0.5, n), lines)
    pts = np.stack([xs.ravel(), ys.ravel()], 1)
    g = apply(correction, frame_to_grid(frame, grid, pts)) + displacement.at(pts[:, 1])
    mx, my = grid.pixel_to_map(g[:, 0], g[:, 1])
    fit = np.stack([mx, my], 1) - np.hstack([pts + 0.5, np.ones((len(pts), 1))]) @ sol
    return aff, float(np.abs(fit).max() / grid.res)
