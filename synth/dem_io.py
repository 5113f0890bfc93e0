"""Read real DEMs (LOLA GeoTIFF, PDS3 .IMG/.LBL, ISIS3 .cub, anything GDAL reads) into a
:class:`synth.dem.Dem`, and write a Dem as a float32 GeoTIFF.

Heights come out as float32 metres with the band's scale/offset applied, row 0 = north edge;
nodata pixels are marked in ``Dem.valid`` and filled with the nearest valid height so that
renderers and slope filters see no spikes.
"""

from __future__ import annotations

import logging
import math
import os
import warnings

import numpy as np
from scipy import ndimage

from nacbase.atomic import atomic_output, check_output_path
from nacbase.errors import InputError, OutputError, RasterReadError, UnsupportedFormatError, first_line
from synth.dem import Dem

log = logging.getLogger(__name__)

# Written for invalid pixels; the most negative float32, as LOLA float products use.
NODATA = float(np.finfo(np.float32).min)
# IAU 2015 mean lunar radius (metres), the reference of LOLA radius products without a CRS.
MOON_RADIUS_M = 1737400.0
# Values within this distance (metres) of the reference radius are taken for radii, not heights.
_RADIUS_WINDOW_M = 50000.0
# GeoTIFF block side (pixels) of written DEMs; smaller rasters are written in strips.
_TILE_PX = 256


def _open(path: str):
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioIOError

    if not os.path.exists(path):
        raise RasterReadError(f"{path}: no such file")
    if os.path.isdir(path):
        raise UnsupportedFormatError(f"{path}: is a directory, not a DEM file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            return rasterio.open(path)
    except RasterioIOError as exc:
        raise UnsupportedFormatError(
            f"{path}: not a raster format GDAL reads (GeoTIFF, PDS3 .IMG/.LBL, ISIS3 .cub): "
            f"{first_line(exc)}") from None


def _wkt2(crs) -> str:
    """WKT2 (as pyproj writes it, like :func:`synth.dem.generate_dem`) of a rasterio CRS."""
    import pyproj

    try:
        return pyproj.CRS.from_wkt(crs.to_wkt()).to_wkt()
    except pyproj.exceptions.CRSError:
        return crs.to_wkt()


def _pixel_size(path: str, transform, pixel_size: float | None) -> float:
    """Metres per pixel from a north-up, square-pixel transform."""
    if transform.is_identity:
        if pixel_size is None:
            raise RasterReadError(f"{path}: has no geotransform, so its metres per pixel are unknown "
                                  "(georeference it first, e.g. with gdal_edit.py -a_ullr and -a_srs)")
        return float(pixel_size)
    if transform.b != 0 or transform.d != 0:
        raise RasterReadError(f"{path}: rotated or sheared geotransform {tuple(transform)[:6]} is not supported")
    if transform.a <= 0 or transform.e >= 0:
        raise RasterReadError(f"{path}: geotransform is not north-up (x size {transform.a}, y size {transform.e})")
    if not math.isclose(transform.a, -transform.e, rel_tol=1e-6):
        raise RasterReadError(f"{path}: pixels are not square ({transform.a} x {-transform.e} map units)")
    return float(transform.a)


def fill_nearest(heights: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Copy of ``heights`` with each invalid pixel set to its nearest valid neighbour's value
    (Euclidean distance in pixels). All-invalid input gives zeros."""
    if valid.all():
        return heights
    if not valid.any():
        return np.zeros_like(heights)
    _, (ri, ci) = ndimage.distance_transform_edt(~valid, return_indices=True)
    return heights[ri, ci]


def _reference_radius(crs_wkt: str | None) -> float:
    """Semi-major axis (metres) of the CRS's ellipsoid, or the lunar radius without a CRS."""
    if crs_wkt is None:
        return MOON_RADIUS_M
    import pyproj

    try:
        ellipsoid = pyproj.CRS.from_wkt(crs_wkt).ellipsoid
    except pyproj.exceptions.CRSError:
        return MOON_RADIUS_M
    return float(ellipsoid.semi_major_metre) if ellipsoid is not None else MOON_RADIUS_M


def _radius_to_height(path: str, data: np.ndarray, valid: np.ndarray, crs_wkt: str | None) -> np.ndarray:
    """Heights above the reference radius when ``data`` (float64 metres) holds planetary radii
    (LOLA PDS products store radius = DN * 0.5 + 1737400); float32 radii would lose decimetres."""
    if not valid.any():
        return data
    radius = _reference_radius(crs_wkt)
    median = float(np.median(data[valid]))
    if abs(median - radius) < _RADIUS_WINDOW_M:
        log.info("%s: values are radii; converting to heights above %.1f m", path, radius)
        return data - radius
    return data


def read_heights(src, window) -> tuple[np.ndarray, np.ndarray]:
    """Band 1 of the open rasterio dataset ``src`` over ``window`` as float64 heights in metres
    (``raw * scale + offset``; planetary radii become heights above the CRS's radius, see
    :func:`read_dem`), and its validity (GDAL's mask and finiteness). Unfilled: invalid pixels
    keep whatever the file holds there."""
    raw = src.read(1, window=window, masked=True)
    scale = src.scales[0] if src.scales and src.scales[0] is not None else 1.0
    offset = src.offsets[0] if src.offsets and src.offsets[0] is not None else 0.0
    data = np.asarray(raw.data, dtype=np.float64) * scale + offset
    valid = ~np.ma.getmaskarray(raw) & np.isfinite(data)
    crs = _wkt2(src.crs) if src.crs is not None else None
    return _radius_to_height(src.name, data, valid, crs), valid


def read_dem(path: str | os.PathLike, window: tuple[int, int, int, int] | None = None,
             pixel_size: float | None = None) -> Dem:
    """Read band 1 of a DEM file.

    ``window`` = ``(col_off, row_off, width, height)`` in pixels of the file; it must lie inside
    the raster. Heights are ``raw * scale + offset`` in float32 metres; a file of planetary radii
    (values within 50 km of the CRS's radius, e.g. LOLA's OFFSET = 1737400) gives heights above
    that radius instead, so float32 keeps centimetres. Nodata (and GDAL's mask)
    becomes ``valid = False``, filled with the nearest valid height. The pixel size (metres) comes
    from the transform, which must be north-up with square pixels; ``pixel_size`` is used only
    for files without a geotransform. The transform is that of the window; ``crs`` is WKT.

    Raises UnsupportedFormatError for files GDAL cannot read, RasterReadError for unusable
    georeferencing, InputError for a bad window.
    """
    from affine import Affine
    from rasterio.errors import RasterioError
    from rasterio.windows import Window

    path = os.fspath(path)
    with _open(path) as src:
        if src.count < 1:
            raise UnsupportedFormatError(f"{path}: has no raster bands")
        if src.crs is not None and src.crs.is_geographic:
            raise RasterReadError(f"{path}: CRS is geographic (degrees); reproject to a projected CRS in metres")
        psize = _pixel_size(path, src.transform, pixel_size)
        if window is None:
            win = Window(0, 0, src.width, src.height)
        else:
            if len(window) != 4:
                raise InputError(f"window {window!r}: need (col_off, row_off, width, height)")
            col_off, row_off, width, height = (int(v) for v in window)
            if width < 1 or height < 1 or col_off < 0 or row_off < 0 \
                    or col_off + width > src.width or row_off + height > src.height:
                raise InputError(f"window {tuple(window)}: outside {path} ({src.width} x {src.height} pixels)")
            win = Window(col_off, row_off, width, height)
        try:
            data, valid = read_heights(src, win)
        except RasterioError as exc:
            raise RasterReadError(f"{path}: cannot read pixels: {exc}") from None
        transform = (None if src.transform.is_identity
                     else src.transform @ Affine.translation(win.col_off, win.row_off))
        crs = _wkt2(src.crs) if src.crs is not None else None
    heights = fill_nearest(data.astype(np.float32), valid)
    log.debug("%s: read %s at %.3f m/px, %d invalid pixels", path, heights.shape, psize, (~valid).sum())
    return Dem(heights=np.ascontiguousarray(heights, dtype=np.float32), pixel_size=psize,
               transform=transform, crs=crs, valid=None if valid.all() else valid)


def write_dem(dem: Dem, path: str | os.PathLike, overwrite: bool = True) -> None:
    """Write ``dem`` as a float32, deflate-compressed GeoTIFF (atomically) with its CRS and
    transform; pixels where ``dem.valid`` is False are written as nodata (:data:`NODATA`).
    A Dem without a transform gets a north-up one at the origin with its pixel size."""
    import rasterio
    from affine import Affine

    heights = np.asarray(dem.heights)
    if heights.ndim != 2:
        raise InputError(f"{path}: DEM heights must be 2-D, got shape {heights.shape}")
    out = check_output_path(path, overwrite=overwrite)
    if out.suffix.lower() not in (".tif", ".tiff"):
        raise OutputError(f"{out}: DEM output must be a GeoTIFF (.tif)")
    data = heights.astype(np.float32, copy=True)
    if dem.valid is not None:
        data[~np.asarray(dem.valid, bool)] = NODATA
    transform = dem.transform if dem.transform is not None else Affine(dem.pixel_size, 0, 0, 0, -dem.pixel_size, 0)
    rows, cols = data.shape
    profile = dict(driver="GTiff", width=cols, height=rows, count=1, dtype="float32",
                   crs=dem.crs, transform=transform, nodata=NODATA, compress="deflate", predictor=3)
    if rows >= _TILE_PX and cols >= _TILE_PX:
        profile.update(tiled=True, blockxsize=_TILE_PX, blockysize=_TILE_PX)
    with atomic_output(out) as tmp:
        with rasterio.open(tmp, "w", **profile) as dst:
            dst.write(data, 1)
