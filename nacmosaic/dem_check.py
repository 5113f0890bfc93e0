"""The ``--dem`` raster of ``nacmosaic build``: opened, checked and described before any work.

A DEM may be any raster GDAL reads, in any lunar CRS (projected or geographic); heights are band 1
times its scale plus its offset, in metres. A DEM is refused, in one line naming the file, when
it cannot be read, has no CRS, overlaps none of the frames, or has relief no lunar terrain has
(heights in kilometres read as metres look flat; a pixel size or height unit off by a thousand
makes every slope near vertical).

Lengths are metres; the DEM's pixel size is measured in the mosaic CRS at the DEM's overlap with
the frames; slopes are degrees from horizontal.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from rasterio.errors import RasterioError
from rasterio.windows import Window

from nacbase.errors import ParameterError, first_line
from nacbase.rasters import open_raster
from nacmosaic.grid import MosaicGrid
from synth.dem_io import read_heights

#: the Moon's whole relief is about 20 km (Hertz crater floor to the highest far-side peak):
#: a larger height range is not lunar terrain in metres
MAX_RELIEF_M = 25_000.0
#: a DEM whose median slope exceeds this is not terrain: heights or pixel size are in the wrong unit
MAX_MEDIAN_SLOPE_DEG = 60.0
#: lunar terrain at any DEM pixel has 99th-percentile slopes of degrees; under this it renders as
#: a flat grey, as heights given in kilometres do
MIN_P99_SLOPE_DEG = 0.1
#: the relief check reads at most this many DEM pixels a side, at full resolution
CHECK_WINDOW_PX = 512
#: bytes read at a time when hashing the DEM file
HASH_CHUNK_BYTES = 1 << 20
#: points per side of the DEM's outline traced into the mosaic CRS
OUTLINE_POINTS = 21


@dataclass(frozen=True)
class DemSource:
    """A checked ``--dem`` raster: its file, its content hash (sha256 hex), its CRS (WKT), its
    pixel size in mosaic metres, its bounds in the mosaic CRS (minx, miny, maxx, maxy metres),
    which frames it overlaps (indices) and the height range (metres) seen by the check."""

    path: Path
    sha256: str
    crs_wkt: str
    pixel_m: float
    bounds: tuple[float, float, float, float]
    overlapping: tuple[int, ...]
    relief_m: float


def file_sha256(path: Path) -> str:
    """SHA-256 (hex) of the file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(HASH_CHUNK_BYTES), b""):
            digest.update(chunk)
    return digest.hexdigest()


def check_dem(path: str | Path, frame_bounds: Sequence[tuple[float, float, float, float]],
              grid: MosaicGrid) -> DemSource:
    """Open and check the DEM at ``path`` against the frames' bounds (minx, miny, maxx, maxy in
    the mosaic CRS, metres, each grown by the search margin). Raises :class:`ParameterError`
    (parameter ``dem``) with one line for every refusal named in the module docstring."""
    p = Path(path)
    if not p.is_file():
        raise ParameterError("dem", f"{p}: no such file")
    if grid.crs is None:
        raise ParameterError("dem", f"{p}: the frames have no CRS, so a DEM cannot be placed on them")
    try:
        with open_raster(p) as ds:
            if ds.crs is None:
                raise ParameterError("dem", f"{p}: has no CRS (give the DEM in a lunar CRS, e.g. a GeoTIFF "
                                     "with its projection)")
            bounds = _outline_bounds(ds, grid.crs)
            overlapping = tuple(k for k, b in enumerate(frame_bounds) if _intersects(bounds, b))
            if not overlapping:
                raise ParameterError("dem", f"{p}: overlaps none of the frames (DEM covers x {bounds[0]:.0f}.."
                                     f"{bounds[2]:.0f}, y {bounds[1]:.0f}..{bounds[3]:.0f} m in the mosaic CRS)")
            pixel_m = _pixel_m(ds, grid.crs)
            heights, valid = _check_window(ds, frame_bounds[overlapping[0]], grid.crs)
            crs_wkt = ds.crs.to_wkt()
    except RasterioError as err:
        raise ParameterError("dem", f"{p}: not a raster GDAL can read ({first_line(err, 120)})") from None
    relief = check_relief(p, heights, valid, pixel_m)
    return DemSource(p, file_sha256(p), crs_wkt, pixel_m, bounds, overlapping, relief)


def check_relief(path: Path, heights: np.ndarray, valid: np.ndarray, pixel_m: float) -> float:
    """Refuse heights (metres, on ``pixel_m`` metre pixels) no lunar terrain has; returns their range."""
    if valid.sum() < 4:
        raise ParameterError("dem", f"{path}: has no valid heights where it overlaps the frames (all nodata)")
    h = heights[valid]
    relief = float(h.max() - h.min())
    if relief > MAX_RELIEF_M:
        raise ParameterError("dem", f"{path}: heights span {relief / 1000:.0f} km, more than the Moon's whole "
                             f"relief (about 20 km): are they in the wrong unit (not metres)?")
    slopes = _slopes_deg(heights, valid, pixel_m)
    if slopes.size == 0:
        return relief
    median, p99 = float(np.median(slopes)), float(np.percentile(slopes, 99))
    if median > MAX_MEDIAN_SLOPE_DEG:
        raise ParameterError("dem", f"{path}: median slope {median:.0f} deg over {pixel_m:.3g} m pixels (heights "
                             f"span {relief:.4g} m): heights or pixel size are not in metres")
    if p99 < MIN_P99_SLOPE_DEG:
        raise ParameterError("dem", f"{path}: nearly flat: heights span {relief:.3g} m and 99% of slopes are under "
                             f"{p99:.3f} deg over {pixel_m:.3g} m pixels: are the heights in kilometres?")
    return relief


def _slopes_deg(heights: np.ndarray, valid: np.ndarray, pixel_m: float) -> np.ndarray:
    """Slopes (degrees) between horizontal neighbours where both are valid."""
    dx = np.abs(np.diff(heights, axis=1))[valid[:, 1:] & valid[:, :-1]]
    dy = np.abs(np.diff(heights, axis=0))[valid[1:, :] & valid[:-1, :]]
    return np.degrees(np.arctan(np.concatenate([dx, dy]) / pixel_m))


def _check_window(ds, frame_bounds, crs) -> tuple[np.ndarray, np.ndarray]:
    """Full-resolution heights of at most :data:`CHECK_WINDOW_PX` a side at the centre of the
    DEM's overlap with one frame."""
    from rasterio.warp import transform as warp_transform

    cx, cy = (frame_bounds[0] + frame_bounds[2]) / 2, (frame_bounds[1] + frame_bounds[3]) / 2
    xs, ys = warp_transform(crs, ds.crs, [cx], [cy])
    col, row = ~ds.transform * (xs[0], ys[0])
    half = CHECK_WINDOW_PX // 2
    col0 = int(min(max(col - half, 0), max(ds.width - CHECK_WINDOW_PX, 0)))
    row0 = int(min(max(row - half, 0), max(ds.height - CHECK_WINDOW_PX, 0)))
    window = Window(col0, row0, min(CHECK_WINDOW_PX, ds.width), min(CHECK_WINDOW_PX, ds.height))
    return read_heights(ds, window)


def _outline_bounds(ds, crs) -> tuple[float, float, float, float]:
    """The DEM's bounds in ``crs`` (metres), from its traced outline (curved edges included)."""
    from rasterio.warp import transform as warp_transform

    t = np.linspace(0, 1, OUTLINE_POINTS)
    cols = np.concatenate([t * ds.width, np.full_like(t, ds.width), t[::-1] * ds.width, np.zeros_like(t)])
    rows = np.concatenate([np.zeros_like(t), t * ds.height, np.full_like(t, ds.height), t[::-1] * ds.height])
    x, y = ds.transform * (cols, rows)
    mx, my = warp_transform(ds.crs, crs, list(np.ravel(x)), list(np.ravel(y)))
    mx, my = np.asarray(mx), np.asarray(my)
    ok = np.isfinite(mx) & np.isfinite(my)
    if not ok.any():
        return (math.inf, math.inf, -math.inf, -math.inf)
    return float(mx[ok].min()), float(my[ok].min()), float(mx[ok].max()), float(my[ok].max())


def _pixel_m(ds, crs) -> float:
    """The DEM's pixel size in mosaic metres at its centre (area of one pixel, as a square's side)."""
    from rasterio.warp import transform as warp_transform

    c, r = ds.width / 2, ds.height / 2
    pts = [ds.transform * (c, r), ds.transform * (c + 1, r), ds.transform * (c, r + 1)]
    mx, my = warp_transform(ds.crs, crs, [p[0] for p in pts], [p[1] for p in pts])
    ax, ay, bx, by = mx[1] - mx[0], my[1] - my[0], mx[2] - mx[0], my[2] - my[0]
    return float(math.sqrt(abs(ax * by - ay * bx)))


def _intersects(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]
