"""Renders of the ``--dem`` under one frame's sun: the ground a frame is tied to.

For a frame with a known sun, the DEM is resampled onto the mosaic grid decimated to the DEM's own
pixel (the working grid: never finer than the DEM supports, never coarser than the mosaic), over
the frame's footprint grown by the search margin, plus room up-sun for shadows cast from outside;
holes are filled for rendering and written as nodata. The render (synth's orthographic renderer,
cast shadows with the solar-disk penumbra) is a small float32 GeoTIFF in ``<out>.work/dem/``,
named by a hash of the DEM's content, the sun, the window and the renderer version, so a repeated
build reuses it.

Conventions (docs/conventions.md): grid pixels (x, y) are pixel-centre based; Affine transforms are
pixel-corner based; sun azimuth is degrees clockwise from grid north of the mosaic CRS.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from affine import Affine
from rasterio.windows import Window, from_bounds

from nacbase.atomic import atomic_output
from nacbase.rasters import open_raster
from nacmosaic.dem_check import DemSource
from nacmosaic.frames import Frame, same_crs
from nacmosaic.grid import MosaicGrid, frame_to_map
from nacmosaic.overlap import Footprint
from nacmosaic.sun import map_to_lonlat, north_to_grid
from synth.dem_io import read_heights

#: photometric model of the renders (the frames' own is unknown; lunar-Lambert is the usual fit)
TIE_PHOTOMETRY = "lunar_lambert"
#: raised whenever the same DEM, sun and window would render different pixels here
TIE_RENDER_VERSION = 1
#: shadows are cast into the window from at most this many working pixels up-sun
MAX_SHADOW_PAD_PX = 512
#: DEM pixels read around the needed area, for the resampling kernel
READ_PAD_PX = 3
#: a render covering less of its window than this share (DEM edge or holes) ties nothing
MIN_COVERED_SHARE = 0.2
#: nodata value of a render GeoTIFF (renders are radiance over exposure, 0-1)
RENDER_NODATA = -1.0
#: a finer DEM is averaged (not interpolated) onto the working grid below this ratio of pixels
AVERAGE_BELOW = 0.75


@dataclass(frozen=True)
class TieRender:
    """A frame's render: its GeoTIFF, the sun it was lit by (mosaic-grid degrees), the working
    pixel (metres) and the share of its window the DEM covered."""

    path: Path
    azimuth_deg: float
    elevation_deg: float
    pixel_m: float
    covered: float


def sun_in_grid(frame: Frame, grid: MosaicGrid) -> tuple[float, float] | None:
    """The frame's sun as (azimuth clockwise from grid north of the mosaic CRS, elevation),
    degrees, or None when unknown. Label and ``--sun`` azimuths are in the frame's own map and
    are turned at its centre when the mosaic CRS differs; index azimuths already are in the
    mosaic grid (:mod:`nacmosaic.index_sun`)."""
    sun = frame.sun
    if sun is None:
        return None
    centre = np.array([[(frame.width - 1) / 2, (frame.height - 1) / 2]])
    if sun.reference == "north":
        cx, cy = frame_to_map(frame, centre, grid.crs)[0]
        lon, lat = map_to_lonlat(grid.crs, cx, cy)
        return north_to_grid(sun, grid.crs, lon, lat).azimuth_deg, sun.elevation_deg
    if sun.source == "index" or grid.crs is None or frame.crs is None or same_crs(frame.crs, grid.crs):
        return sun.azimuth_deg, sun.elevation_deg
    # a step of one frame pixel towards the sun in the frame's map, traced into the mosaic CRS
    a = math.radians(sun.azimuth_deg)
    m0 = np.array(frame.transform * (centre[0, 0] + 0.5, centre[0, 1] + 0.5))
    m1 = m0 + frame.pixel_size * np.array([math.sin(a), math.cos(a)])
    g = _to_crs(frame.crs, grid.crs, np.stack([m0, m1]))
    d = g[1] - g[0]
    return math.degrees(math.atan2(d[0], d[1])) % 360.0, sun.elevation_deg


def _to_crs(src, dst, pts: np.ndarray) -> np.ndarray:
    from rasterio.warp import transform as warp_transform

    x, y = warp_transform(src, dst, list(pts[:, 0]), list(pts[:, 1]))
    return np.stack([np.asarray(x), np.asarray(y)], 1)


def working_factor(dem: DemSource, grid: MosaicGrid) -> float:
    """Grid pixels per working pixel: the DEM's pixel over the mosaic's, at least 1."""
    return max(dem.pixel_m / grid.res, 1.0)


def render_window(window: Footprint, factor: float) -> tuple[int, int, int, int]:
    """The whole working pixels (col0, row0, col1, row1) covering a grid ``window``."""
    return (int(math.floor(window.x0 / factor)), int(math.floor(window.y0 / factor)),
            int(math.ceil(window.x1 / factor)), int(math.ceil(window.y1 / factor)))


def render_key(dem: DemSource, sun: tuple[float, float], transform: Affine, shape: tuple[int, int],
               grid: MosaicGrid) -> str:
    """The cache key of one render: DEM content, sun, window, CRS and renderer versions."""
    from synth.render import RENDER_VERSION

    blob = json.dumps([dem.sha256, [round(v, 6) for v in sun], [round(v, 6) for v in list(transform)[:6]],
                       list(shape), grid.crs.to_wkt() if grid.crs else None, RENDER_VERSION,
                       TIE_RENDER_VERSION, TIE_PHOTOMETRY])
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def render_for_frame(dem: DemSource, frame: Frame, grid: MosaicGrid, window: Footprint,
                     folder: Path) -> TieRender | None:
    """The DEM rendered under ``frame``'s sun over the grid ``window`` (the frame's footprint
    grown by the search margin), written to (or found in) ``folder``; None when the frame has no
    sun or the DEM covers too little of the window."""
    sun = sun_in_grid(frame, grid)
    if sun is None:
        return None
    factor = working_factor(dem, grid)
    work = grid.decimated(factor)
    col0, row0, col1, row1 = render_window(window, factor)
    transform = work.transform @ Affine.translation(col0, row0)
    shape = (row1 - row0, col1 - col0)
    key = render_key(dem, sun, transform, shape, grid)
    path = folder / f"{frame.path.stem}.dem-{key[:12]}.tif"
    pixel_m = work.res
    if path.exists():
        return TieRender(path, sun[0], sun[1], pixel_m, _covered(path))
    pad = _shadow_pad_px(dem.relief_m, sun[1], pixel_m)
    padded = transform @ Affine.translation(-pad, -pad)
    heights = sample_dem(dem, padded, (shape[0] + 2 * pad, shape[1] + 2 * pad), grid.crs, factor)
    image = _render(heights, pixel_m, sun)[pad:pad + shape[0], pad:pad + shape[1]]
    covered = float(np.mean(image != RENDER_NODATA))
    if covered < MIN_COVERED_SHARE:
        return None
    folder.mkdir(parents=True, exist_ok=True)
    _write(path, image, transform, grid.crs, sun)
    return TieRender(path, sun[0], sun[1], pixel_m, covered)


def _shadow_pad_px(relief_m: float, elevation_deg: float, pixel_m: float) -> int:
    """Working pixels up-sun from which the DEM's relief can cast a shadow into the window."""
    reach_m = relief_m / max(math.tan(math.radians(elevation_deg)), 1e-6)
    return int(min(math.ceil(reach_m / pixel_m), MAX_SHADOW_PAD_PX))


def sample_dem(dem: DemSource, transform: Affine, shape: tuple[int, int], crs, factor: float) -> np.ndarray:
    """The DEM's heights (float64 metres, NaN = no data) on the north-up grid ``transform`` of
    ``shape`` (rows, cols) in ``crs``, reprojected from the DEM's own CRS."""
    from rasterio.enums import Resampling
    from rasterio.warp import reproject, transform_bounds

    rows, cols = shape
    out = np.full(shape, np.nan, np.float64)
    left, top = transform * (0, 0)
    right, bottom = transform * (cols, rows)
    with open_raster(dem.path) as ds:
        bounds = transform_bounds(crs, ds.crs, left, bottom, right, top, densify_pts=21)
        win = from_bounds(*bounds, transform=ds.transform)
        c0 = max(int(math.floor(win.col_off)) - READ_PAD_PX, 0)
        r0 = max(int(math.floor(win.row_off)) - READ_PAD_PX, 0)
        c1 = min(int(math.ceil(win.col_off + win.width)) + READ_PAD_PX, ds.width)
        r1 = min(int(math.ceil(win.row_off + win.height)) + READ_PAD_PX, ds.height)
        if c1 <= c0 or r1 <= r0:
            return out
        window = Window(c0, r0, c1 - c0, r1 - r0)
        heights, valid = read_heights(ds, window)
        src_t, src_crs = ds.window_transform(window), ds.crs
    if valid.any():
        heights = heights - np.median(heights[valid])  # radii (LOLA) become heights; float32 keeps cm
    heights[~valid] = np.nan
    finer = dem.pixel_m < AVERAGE_BELOW * abs(transform.a)
    reproject(heights, out, src_transform=src_t, src_crs=src_crs, src_nodata=np.nan, dst_transform=transform,
              dst_crs=crs, dst_nodata=np.nan, resampling=Resampling.average if finer else Resampling.bilinear)
    return out


def _render(heights: np.ndarray, pixel_m: float, sun: tuple[float, float]) -> np.ndarray:
    """Radiance over exposure (float32, 0-1) of ``heights`` (NaN = hole); holes and the pixels
    whose normals touch them are :data:`RENDER_NODATA`."""
    import cv2

    from synth.dem_io import fill_nearest
    from synth.render import Sun, render_ortho

    valid = np.isfinite(heights)
    if not valid.any():
        return np.full(heights.shape, RENDER_NODATA, np.float32)
    filled = fill_nearest(np.where(valid, heights, 0).astype(np.float32), valid)
    r = render_ortho(filled, pixel_m, Sun(*sun), photometry=TIE_PHOTOMETRY, shadows=True)
    image = np.clip(r.radiance / np.float32(r.exposure), 0, 1).astype(np.float32)
    # normals are central differences: a pixel next to a hole is shaded from filled heights
    near_hole = cv2.dilate((~valid).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    image[near_hole] = RENDER_NODATA
    return image


def _write(path: Path, image: np.ndarray, transform: Affine, crs, sun: tuple[float, float]) -> None:
    import rasterio

    rows, cols = image.shape
    with atomic_output(path) as tmp:
        with rasterio.open(tmp, "w", driver="GTiff", width=cols, height=rows, count=1, dtype="float32", crs=crs,
                           transform=transform, nodata=RENDER_NODATA, compress="deflate") as ds:
            ds.write(image, 1)
            ds.update_tags(NACMOSAIC_DEM_SUN_AZIMUTH=f"{sun[0]:.6f}", NACMOSAIC_DEM_SUN_ELEVATION=f"{sun[1]:.6f}")


def _covered(path: Path) -> float:
    with open_raster(path) as ds:
        return float(np.mean(ds.read_masks(1) > 0))
