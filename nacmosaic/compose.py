"""Compositing: warp each frame (once, directly from its source pixels) into the mosaic grid and
blend, streaming tile by tile so memory follows the tile size, not the mosaic size; then write
a Cloud-Optimized GeoTIFF.

Grid pixel coordinates follow docs/conventions.md ((0, 0) = centre of the top-left pixel).
Each frame comes with a ``pull`` (3x3): output grid pixel -> grid position under the frame's
input georeferencing (the inverse of its correction).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import rasterio
import rasterio.shutil
from rasterio._err import CPLE_BaseError
from rasterio.errors import RasterioError
from rasterio.windows import Window

from nacbase.atomic import atomic_output, write_failure
from nacbase.errors import ParameterError
from nacbase.gdal_messages import gdal_failures
from nacbase.rasters import open_raster
from nacmosaic.alongtrack import DisplacedPull, displaced_bbox
from nacmosaic.blend import get_blender
from nacmosaic.coverage import cells_in_grid, data_cells, tiles_reached
from nacmosaic.engine import SerialEngine
from nacmosaic.frames import Frame, FrameStats
from nacmosaic.grid import EDGE_TOLERANCE_PX, MosaicGrid, frame_edge_points, frame_to_grid
from nacmosaic.transforms import apply, shift_matrix
from nacmosaic.warp import warp_to_grid

log = logging.getLogger(__name__)

#: the smallest compositing tile (pixels): below it the halo dominates the work
MIN_TILE = 64
#: block side (pixels) of the working GeoTIFF and of the COG
BLOCK_PX = 512
#: GDAL block cache (MB) while the COG is written: GDAL's default, 5 % of the machine's memory,
#: filled to 1.2 GB copying a full-size mosaic (1.95 GB) on a 24 GB machine, the build's peak;
#: with 256 MB the copy peaked at 109 MB and took 38 s against 44-54 s
COG_CACHE_MB = 256
#: halo beyond the edge ramp (pixels), so the distance transform sees past the ramp
RAMP_HALO_PX = 4
#: box blur (pixels) smoothing the lit mask before it weights pixels, so seams avoid shadow areas
LIT_BLUR_PX = 9
#: weight of the uncapped edge distance (up to ``TIE_BREAK_RAMPS`` ramps) that breaks ties mid-overlap
TIE_BREAK_WEIGHT = 1e-3
TIE_BREAK_RAMPS = 4
#: smallest weight of a valid pixel, so a valid pixel always beats an invalid one
MIN_VALID_WEIGHT = 1e-6
#: mosaic pixels above which compositing warns first: 2**32 px is about 16 NAC frames (5064 x
#: 52224 px each) side by side; a larger grid usually means a header claims a size its data does not fill
LARGE_MOSAIC_PIXELS = 2**32
#: tiles composed at once in one process (:attr:`ComposeConfig.threads`): a tile's warps and
#: pyramid run mostly in numpy and OpenCV, which release the GIL, yet on one thread a full-size
#: build composed on one of two cores; each thread holds one tile's arrays. On 4 strips of 5064 x
#: 4096 from one pair cache, 2 threads against 1: compose tiles 14.3-17.2 s against 22.1-24.0, peak
#: RSS 757 against 493 MB; a full-size build peaked at 1456 MB, in compose
DEFAULT_COMPOSE_THREADS = max(1, min(os.cpu_count() or 1, 4))
#: overviews add at most a third to a raster's pixels (1/4 + 1/16 + ...)
OVERVIEW_SHARE = 1 / 3


@dataclass(frozen=True)
class ComposeConfig:
    """``blend``: strategy name (:data:`nacmosaic.blend.BLENDERS`); ``tile``: output tile side
    in pixels; ``edge_ramp``: distance (grid pixels) over which a frame's weight rises from its
    edge or nodata; ``shadow_weight``: relative weight of shadowed pixels, so seams avoid them;
    ``threads``: tiles composed at once by a build in one process (the serial engine; a Dask
    cluster's workers set their own), each holding its warped frames and pyramid."""

    blend: str = "multiband"
    tile: int = 1024
    edge_ramp: float = 64.0
    shadow_weight: float = 0.05
    levels: int = 5
    threads: int = DEFAULT_COMPOSE_THREADS

    def validate(self) -> None:
        """Raise :class:`ParameterError` for an unknown blend or a tile under :data:`MIN_TILE`."""
        if self.tile < MIN_TILE:
            raise ParameterError("tile", f"{self.tile}: must be at least {MIN_TILE} pixels")
        get_blender(self.blend)
        if self.threads < 1:
            raise ParameterError("threads", f"{self.threads}: must be at least 1")


@dataclass(frozen=True)
class Placement:
    """A frame to composite: its ``pull`` in output grid pixels, tone ``gain``, shadow level
    (frame units) and its bounding box in output grid pixel-edge coordinates (x0, y0, x1, y1)."""

    frame: Frame
    pull: "np.ndarray | DisplacedPull"  # DisplacedPull: a strip with its along-track displacement
    gain: float
    shadow_level: float
    bbox: tuple[float, float, float, float]
    #: boxes (N, 4) of output-grid pixel edges where the frame may hold data (nacmosaic.coverage);
    #: None = anywhere in ``bbox``
    cells: np.ndarray | None = None


@dataclass(frozen=True)
class WrittenMosaic:
    """The written mosaic's grid, its offset (whole pixels, x and y) in the working grid, and the
    compositing counts (tiles, dtype, nodata)."""

    grid: MosaicGrid
    offset: tuple[int, int]
    counts: dict


def write_mosaic(frames: Sequence[Frame], stats: Sequence[FrameStats], transforms, gains, grid: MosaicGrid,
                 output: Path, config: ComposeConfig, scratch: Path, engine=None,
                 displacements=None) -> WrittenMosaic:
    """Composite every placed frame (``transforms``: corrections in working-grid pixels, None =
    left out; ``displacements``: per frame its along-track displacement or None, see
    :mod:`nacmosaic.alongtrack`) into ``output`` (COG, written atomically; the tiles stream
    through the run's own ``scratch`` file, removed on every way out; ``engine`` computes them,
    see :func:`compose`)."""
    keep = [k for k, h in enumerate(transforms) if h is not None and k < len(frames)]
    disp = {k: displacements[k] for k in keep
            if displacements and k < len(displacements) and displacements[k] is not None}
    bboxes = {k: corrected_bbox(frames[k], grid, transforms[k], disp.get(k)) for k in keep}
    out_grid, c0, r0 = output_grid(grid, list(bboxes.values()))
    to_out, from_out = shift_matrix(-c0, -r0), shift_matrix(c0, r0)
    placements = []
    for k in keep:
        pull = to_out @ np.linalg.inv(transforms[k]) @ from_out
        if k in disp:
            pull = DisplacedPull(pull, disp[k])
        b = bboxes[k]
        placements.append(Placement(frames[k], pull, float(gains[k]), stats[k].shadow_level,
                                    (b[0] - c0, b[1] - r0, b[2] - c0, b[3] - r0)))
    # only the tiles a frame's data reaches warp it (a header far larger than its data costs nothing)
    placements = [replace(pl, cells=cells_in_grid(pl.frame, grid, transforms[k], data_cells(pl.frame), bboxes[k],
                                                   (c0, r0))) for k, pl in zip(keep, placements)]
    dtype, nodata = output_dtype([frames[k] for k in keep])
    try:
        counts = compose(placements, out_grid, scratch, dtype, nodata, config, engine)
        with atomic_output(output) as final_tmp:
            write_cog(scratch, final_tmp, output)
    finally:
        scratch.unlink(missing_ok=True)
    counts.update(dtype=dtype, nodata=nodata)
    return WrittenMosaic(out_grid, (c0, r0), counts)


def output_dtype(frames: Sequence[Frame]) -> tuple[str, float]:
    """The mosaic's dtype (the frames' common one, else float32) and nodata (the first frame's,
    else NaN for floats and 0 for integers)."""
    dtypes = {f.dtype for f in frames}
    dtype = dtypes.pop() if len(dtypes) == 1 else "float32"
    first = frames[0]
    if np.dtype(dtype).kind == "f":
        return dtype, first.nodata if first.nodata is not None else float("nan")
    return dtype, first.nodata if first.nodata is not None else 0


def corrected_bbox(frame: Frame, grid: MosaicGrid, correction: np.ndarray,
                   displacement=None) -> tuple[float, float, float, float]:
    """Bounds (grid pixel-edge coordinates) of a frame after its correction (and its along-track
    displacement, whose extremes grow the bounds on each side)."""
    p = apply(correction, frame_to_grid(frame, grid, frame_edge_points(frame)))
    if displacement is not None:
        return displaced_bbox(p, displacement)
    return float(p[:, 0].min() + 0.5), float(p[:, 1].min() + 0.5), float(p[:, 0].max() + 0.5), float(p[:, 1].max() + 0.5)


def output_grid(grid: MosaicGrid, bboxes: Sequence[tuple[float, float, float, float]]) -> tuple[MosaicGrid, int, int]:
    """The whole-pixel window of ``grid`` covering every bbox: ``(subgrid, col_off, row_off)``."""
    # The tolerance keeps round-off (1e-9 px past an edge) from adding a row or column.
    x0 = math.floor(min(b[0] for b in bboxes) + EDGE_TOLERANCE_PX)
    y0 = math.floor(min(b[1] for b in bboxes) + EDGE_TOLERANCE_PX)
    x1 = math.ceil(max(b[2] for b in bboxes) - EDGE_TOLERANCE_PX)
    y1 = math.ceil(max(b[3] for b in bboxes) - EDGE_TOLERANCE_PX)
    return grid.subgrid(x0, y0, x1 - x0, y1 - y0), x0, y0


def output_profile(grid: MosaicGrid, dtype: str, nodata: float) -> dict:
    """Profile of the tiled working GeoTIFF the tiles stream into. Sparse: the blocks of tiles no
    frame reaches are never stored, and read back as nodata."""
    return dict(driver="GTiff", width=grid.width, height=grid.height, count=1, dtype=dtype,
                crs=grid.crs, transform=grid.transform, nodata=nodata, tiled=True,
                blockxsize=BLOCK_PX, blockysize=BLOCK_PX, compress="deflate", zlevel=1, bigtiff="IF_SAFER",
                sparse_ok=True)


def _tiles(width: int, height: int, tile: int):
    for r in range(0, height, tile):
        for c in range(0, width, tile):
            yield c, r, min(tile, width - c), min(tile, height - r)


@dataclass(frozen=True)
class TileJob:
    """One compositing tile: its window ``box`` (col, row, width, height; whole output pixels),
    computed with ``halo`` pixels of context each side, from the ``placements`` whose bbox
    reaches that context (in compositing order), into ``dtype`` with ``nodata``."""

    box: tuple[int, int, int, int]
    halo: int
    placements: tuple[Placement, ...]
    grid: MosaicGrid
    dtype: str
    nodata: float
    config: ComposeConfig


def _blender(config: ComposeConfig):
    return get_blender(config.blend, **({"levels": config.levels} if config.blend == "multiband" else {}))


def compose(placements: Sequence[Placement], grid: MosaicGrid, dst: Path, dtype: str, nodata: float,
            config: ComposeConfig = ComposeConfig(), engine=None) -> dict:
    """Blend ``placements`` on ``grid`` into a tiled GeoTIFF at ``dst``, one tile at a time.

    Each tile is computed with a halo (context for the pyramid and the edge-distance weights)
    whose origin sits on the blender's lattice, so tiles join without seams. Tiles are computed
    by ``engine`` (:mod:`nacmosaic.engine`; None = in this process) and written here, in order,
    by this process alone. Returns counts.
    """
    blender = _blender(config)
    ramp = float(config.edge_ramp)
    align = max(blender.align, 1)
    halo = int(math.ceil(max(blender.halo, ramp + RAMP_HALO_PX) / align) * align)
    tile = int(math.ceil(config.tile / align) * align)
    tiles = list(_tiles(grid.width, grid.height, tile))
    reach = [None if pl.cells is None else tiles_reached(pl.cells, grid.width, grid.height, tile, halo)
             for pl in placements]
    placements = [replace(pl, cells=None) for pl in placements]  # jobs need not carry them (to workers)
    jobs = [TileJob(box, halo, _reaching(placements, box, halo, reach, tile), grid, dtype, nodata, config)
            for box in tiles]
    warn_if_large(grid, jobs, dtype)
    # a tile no frame's data reaches is never computed nor written: its blocks stay unstored in
    # the sparse working file, which reads them as nodata
    todo = [n for n, job in enumerate(jobs) if job.placements]
    written = 0
    try:
        with open_raster(dst, "w", **output_profile(grid, dtype, nodata)) as out:
            blocks = (engine or SerialEngine()).map(compose_tile, [jobs[n] for n in todo], "compose tiles",
                                                    bounded=True, threads=config.threads)
            for n, (block, has_data) in zip(todo, blocks):
                written += has_data
                out.write(block, 1, window=Window(*tiles[n]))
        with open_raster(dst):  # a file whose closing failed (a full disk) may have no directory
            pass
    except (RasterioError, CPLE_BaseError) as err:
        raise write_failure(dst, err, "write the mosaic") from None
    return {"tiles": len(tiles), "tiles_with_data": written, "tiles_composed": len(todo), "tile": tile,
            "halo": halo}


def warn_if_large(grid: MosaicGrid, jobs: Sequence[TileJob], dtype: str) -> bool:
    """Warn, before compositing, when the mosaic exceeds :data:`LARGE_MOSAIC_PIXELS`: its size in
    pixels and metres, the tiles some frame's data reaches (:mod:`nacmosaic.coverage`; the others
    are left nodata without reading any frame) and an upper bound of the disk it needs (those tiles
    uncompressed, with overviews, in the scratch file and the COG). Returns whether it warned."""
    pixels = grid.width * grid.height
    if pixels <= LARGE_MOSAIC_PIXELS:
        return False
    reached = [j for j in jobs if j.placements]
    reached_px = sum(j.box[2] * j.box[3] for j in reached)
    disk = 2 * reached_px * np.dtype(dtype).itemsize * (1 + OVERVIEW_SHARE)
    log.warning("the mosaic is %d x %d px (%.1f Gpx, %.0f x %.0f km): %d of %d tiles hold frame data "
                "and will be composed; up to %.1f GB of disk (scratch and COG, before compression). "
                "If that is more than the frames cover, check their sizes and georeferencing.",
                grid.width, grid.height, pixels / 1e9, grid.width * grid.res / 1e3, grid.height * grid.res / 1e3,
                len(reached), len(jobs), disk / 1e9)
    return True


def _reaching(placements: Sequence[Placement], box: tuple[int, int, int, int], halo: int,
              reach: Sequence[np.ndarray | None] | None = None, tile: int = 1) -> tuple[Placement, ...]:
    """The placements whose bbox touches the tile ``box`` grown by ``halo`` pixels, in order, and
    (``reach``: per placement, its :func:`nacmosaic.coverage.tiles_reached` of ``tile`` px tiles,
    None = bbox only) whose data reaches that tile."""
    c, r, w, h = box
    hc0, hr0, hw, hh = c - halo, r - halo, w + 2 * halo, h + 2 * halo
    hits = reach if reach is not None else [None] * len(placements)
    return tuple(pl for pl, hit in zip(placements, hits)
                 if not (pl.bbox[2] < hc0 or pl.bbox[3] < hr0 or pl.bbox[0] > hc0 + hw or pl.bbox[1] > hr0 + hh)
                 and (hit is None or hit[r // tile, c // tile]))


def compose_tile(job: TileJob) -> tuple[np.ndarray, bool]:
    """The blended tile of ``job`` as a ``(height, width)`` array of its dtype (nodata where no
    frame is valid), and whether any frame reached it."""
    c, r, w, h = job.box
    halo, config = job.halo, job.config
    hc0, hr0 = c - halo, r - halo
    hw, hh = w + 2 * halo, h + 2 * halo
    ramp = float(config.edge_ramp)
    warped = []
    for pl in job.placements:
        wp = warp_to_grid(pl.frame, job.grid, hc0, hr0, hw, hh, pull=pl.pull)
        if wp.valid.any():
            warped.append((pl, wp))
    if not warped:
        return np.full((h, w), job.nodata, dtype=job.dtype), False
    inner = (slice(halo, halo + h), slice(halo, halo + w))
    if len(warped) == 1:
        # One frame alone: every blender gives its pixels back (multiband to float32 round-off,
        # under 0.01 of a count), so skip the weights and the pyramid; most of a strip's area is here.
        pl, wp = warped[0]
        return to_dtype(wp.values[inner] * np.float32(pl.gain), wp.valid[inner], job.dtype, job.nodata), True
    values = [wp.values * np.float32(pl.gain) for pl, wp in warped]
    weights = [_weights(wp.values, wp.valid, pl.shadow_level, ramp, config.shadow_weight) for pl, wp in warped]
    mosaic, valid = _blender(config)(values, weights)
    return to_dtype(mosaic[inner], valid[inner], job.dtype, job.nodata), True


def _weights(values: np.ndarray, valid: np.ndarray, shadow_level: float, ramp: float, shadow_weight: float) -> np.ndarray:
    """Blend weight: rises over ``ramp`` pixels from the frame's edge or nodata, and is
    ``shadow_weight`` times lower in shadow; 0 where invalid."""
    dist = cv2.distanceTransform(valid.astype(np.uint8), cv2.DIST_L2, 3)
    w = np.clip(dist / ramp, 0.0, 1.0)
    lit = cv2.blur(((values > shadow_level) & valid).astype(np.float32), (LIT_BLUR_PX, LIT_BLUR_PX))
    w = w * (shadow_weight + (1.0 - shadow_weight) * lit)
    # A tiny term from the uncapped distance breaks ties so seams fall mid-overlap.
    w = w + TIE_BREAK_WEIGHT * np.minimum(dist, TIE_BREAK_RAMPS * ramp) / ramp
    return np.where(valid, np.maximum(w, MIN_VALID_WEIGHT), 0.0).astype(np.float32)


def to_dtype(values: np.ndarray, valid: np.ndarray, dtype: str, nodata: float) -> np.ndarray:
    """Convert blended values to the output dtype; valid pixels never equal ``nodata``."""
    dt = np.dtype(dtype)
    if dt.kind == "f":
        out = values.astype(dt)
        out[~valid] = nodata
        return out
    info = np.iinfo(dt)
    out = np.clip(np.rint(values), info.min, info.max).astype(dt)
    clash = valid & (out == nodata)
    out[clash] = nodata + 1 if nodata < info.max else nodata - 1
    out[~valid] = nodata
    return out


def write_cog(src: Path, dst: Path, named: Path | None = None) -> None:
    """Copy the tiled working GeoTIFF to a Cloud-Optimized GeoTIFF (deflate, 512 px blocks,
    internal overviews by averaging). A copy during which GDAL signalled an error is a failure
    even when GDAL finishes it (on a full disk the COG driver does, leaving blocks cut short).
    ``named``: the path errors name (the final output ``dst`` is a temporary of), default ``dst``."""
    try:
        with gdal_failures() as failures, rasterio.Env(GDAL_CACHEMAX=COG_CACHE_MB):
            rasterio.shutil.copy(str(src), str(dst), driver="COG", compress="DEFLATE", blocksize=BLOCK_PX,
                                 overview_resampling="AVERAGE", overviews="AUTO", bigtiff="IF_SAFER",
                                 num_threads="ALL_CPUS")  # deflate is most of the copy; blocks compress apart
    except (RasterioError, CPLE_BaseError) as err:
        raise write_failure(named or dst, err, "write the COG") from None
    if failures:
        raise write_failure(named or dst, OSError(failures[0]), "write the COG")
