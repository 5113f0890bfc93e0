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
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import rasterio
import rasterio.shutil
from rasterio.errors import RasterioError
from rasterio.windows import Window

from nacmosaic.blend import get_blender
from nacbase.errors import OutputError
from nacmosaic.frames import Frame
from nacmosaic.geometry import apply, warp_to_grid
from nacmosaic.overlap import MosaicGrid, frame_edge_points, frame_to_map
from nacbase.progress import track
from nacbase.rasters import open_raster

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ComposeConfig:
    """``blend``: strategy name (:data:`nacmosaic.blend.BLENDERS`); ``tile``: output tile side
    in pixels; ``edge_ramp``: distance (grid pixels) over which a frame's weight rises from its
    edge or nodata; ``shadow_weight``: relative weight of shadowed pixels, so seams avoid them."""

    blend: str = "multiband"
    tile: int = 1024
    edge_ramp: float = 64.0
    shadow_weight: float = 0.05
    levels: int = 5


@dataclass(frozen=True)
class Placement:
    """A frame to composite: its ``pull`` in output grid pixels, tone ``gain``, shadow level
    (frame units) and its bounding box in output grid pixel-edge coordinates (x0, y0, x1, y1)."""

    frame: Frame
    pull: np.ndarray
    gain: float
    shadow_level: float
    bbox: tuple[float, float, float, float]


def corrected_bbox(frame: Frame, grid: MosaicGrid, correction: np.ndarray) -> tuple[float, float, float, float]:
    """Bounds (grid pixel-edge coordinates) of a frame after its correction."""
    m = frame_to_map(frame, frame_edge_points(frame), grid.crs)
    gx, gy = grid.map_to_pixel(m[:, 0], m[:, 1])
    p = apply(correction, np.stack([gx, gy], 1))
    return float(p[:, 0].min() + 0.5), float(p[:, 1].min() + 0.5), float(p[:, 0].max() + 0.5), float(p[:, 1].max() + 0.5)


def output_grid(grid: MosaicGrid, bboxes: Sequence[tuple[float, float, float, float]]) -> tuple[MosaicGrid, int, int]:
    """The whole-pixel window of ``grid`` covering every bbox: ``(subgrid, col_off, row_off)``."""
    # The tolerance keeps round-off (1e-9 px past an edge) from adding a row or column.
    x0 = math.floor(min(b[0] for b in bboxes) + 1e-6)
    y0 = math.floor(min(b[1] for b in bboxes) + 1e-6)
    x1 = math.ceil(max(b[2] for b in bboxes) - 1e-6)
    y1 = math.ceil(max(b[3] for b in bboxes) - 1e-6)
    return grid.subgrid(x0, y0, x1 - x0, y1 - y0), x0, y0


def shift_matrix(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0, dx], [0, 1.0, dy], [0, 0, 1.0]])


def output_profile(grid: MosaicGrid, dtype: str, nodata: float) -> dict:
    """Profile of the tiled working GeoTIFF the tiles stream into."""
    return dict(driver="GTiff", width=grid.width, height=grid.height, count=1, dtype=dtype,
                crs=grid.crs, transform=grid.transform, nodata=nodata, tiled=True,
                blockxsize=512, blockysize=512, compress="deflate", zlevel=1, bigtiff="IF_SAFER")


def _tiles(width: int, height: int, tile: int):
    for r in range(0, height, tile):
        for c in range(0, width, tile):
            yield c, r, min(tile, width - c), min(tile, height - r)


def compose(placements: Sequence[Placement], grid: MosaicGrid, dst: Path, dtype: str, nodata: float,
            config: ComposeConfig = ComposeConfig()) -> dict:
    """Blend ``placements`` on ``grid`` into a tiled GeoTIFF at ``dst``, one tile at a time.

    Each tile is computed with a halo (context for the pyramid and the edge-distance weights)
    whose origin sits on the blender's lattice, so tiles join without seams. Returns counts.
    """
    blender = get_blender(config.blend, **({"levels": config.levels} if config.blend == "multiband" else {}))
    ramp = float(config.edge_ramp)
    align = max(blender.align, 1)
    halo = int(math.ceil(max(blender.halo, ramp + 4) / align) * align)
    tile = int(math.ceil(config.tile / align) * align)
    tiles = list(_tiles(grid.width, grid.height, tile))
    written = 0
    try:
        with open_raster(dst, "w", **output_profile(grid, dtype, nodata)) as out:
            for c, r, w, h in track(tiles, "compose tiles", len(tiles)):
                hc0, hr0 = c - halo, r - halo
                hw, hh = w + 2 * halo, h + 2 * halo
                values, weights = [], []
                for pl in placements:
                    bx0, by0, bx1, by1 = pl.bbox
                    if bx1 < hc0 or by1 < hr0 or bx0 > hc0 + hw or by0 > hr0 + hh:
                        continue
                    wp = warp_to_grid(pl.frame, grid, hc0, hr0, hw, hh, pull=pl.pull)
                    if not wp.valid.any():
                        continue
                    values.append(wp.values * np.float32(pl.gain))
                    weights.append(_weights(wp.values, wp.valid, pl.shadow_level, ramp, config.shadow_weight))
                block = np.full((h, w), nodata, dtype=dtype)
                if values:
                    mosaic, valid = blender(values, weights)
                    inner = (slice(halo, halo + h), slice(halo, halo + w))
                    block = to_dtype(mosaic[inner], valid[inner], dtype, nodata)
                    written += 1
                out.write(block, 1, window=Window(c, r, w, h))
    except RasterioError as err:
        raise OutputError(f"{dst}: cannot write the mosaic ({err})") from None
    return {"tiles": len(tiles), "tiles_with_data": written, "tile": tile, "halo": halo}


def _weights(values: np.ndarray, valid: np.ndarray, shadow_level: float, ramp: float, shadow_weight: float) -> np.ndarray:
    """Blend weight: rises over ``ramp`` pixels from the frame's edge or nodata, and is
    ``shadow_weight`` times lower in shadow; 0 where invalid."""
    dist = cv2.distanceTransform(valid.astype(np.uint8), cv2.DIST_L2, 3)
    w = np.clip(dist / ramp, 0.0, 1.0)
    lit = cv2.blur(((values > shadow_level) & valid).astype(np.float32), (9, 9))
    w = w * (shadow_weight + (1.0 - shadow_weight) * lit)
    # A tiny term from the uncapped distance breaks ties so seams fall mid-overlap.
    w = w + 1e-3 * np.minimum(dist, 4 * ramp) / ramp
    return np.where(valid, np.maximum(w, 1e-6), 0.0).astype(np.float32)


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


def write_cog(src: Path, dst: Path) -> None:
    """Copy the tiled working GeoTIFF to a Cloud-Optimized GeoTIFF (deflate, 512 px blocks,
    internal overviews by averaging)."""
    try:
        rasterio.shutil.copy(str(src), str(dst), driver="COG", compress="DEFLATE", blocksize=512,
                             overview_resampling="AVERAGE", overviews="AUTO", bigtiff="IF_SAFER")
    except RasterioError as err:
        raise OutputError(f"{dst}: cannot write the COG ({err})") from None
