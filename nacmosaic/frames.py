"""Input frames: open a raster (GeoTIFF, ISIS3 ``.cub``, PDS3 ``.IMG``/``.LBL``) as a :class:`Frame`
and read resampled windows of it, never the whole frame.

Conventions (docs/conventions.md): image points are (x, y) pixels with (0, 0) the centre of the
top-left pixel; transforms are rasterio ``Affine`` (pixel-corner based); map units are metres. Sun geometry
comes from :mod:`nacmosaic.sun`.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Mapping, Sequence

import cv2
import numpy as np
from affine import Affine
from rasterio.crs import CRS
from rasterio._err import CPLE_BaseError
from rasterio.enums import Resampling
from rasterio.errors import RasterioError, RasterioIOError
from rasterio.windows import Window

from nacbase.errors import InputError, RasterReadError, UnsupportedFormatError, first_line
from nacbase.geo import map_to_pixel_centre
from nacbase.rasters import open_raster
from nacmosaic.products import Product, describe_product
from nacmosaic.products.pixels import read_pixels
from nacmosaic.products.product import check_readable
from nacmosaic.sun import FrameSun, label_tags, read_sun_csv, sun_for_frame

if TYPE_CHECKING:
    from nacmosaic.strip_placement import StripPlacement

log = logging.getLogger(__name__)

#: smallest usable raster side (pixels): bilinear sampling needs two pixels each way
MIN_FRAME_SIDE = 2
#: source pixels read around the sampled points: the bilinear neighbours plus rounding
READ_PAD_PX = 2
#: read the source decimated (area average) above this many source pixels per output pixel
DECIMATED_READ_STEP = 1.5
#: the read's sampling step is measured at every this many output rows and columns
SAMPLING_STEP_STRIDE = 8
#: remap coordinate given to non-finite sample points: outside any buffer, so they read invalid
_OUTSIDE = -10.0
#: an output pixel is valid when its interpolated mask weight is this close to 1 (all neighbours valid)
FULL_MASK_WEIGHT = 0.999
#: frame statistics are read decimated to at most this many pixels a side
STATS_MAX_SIDE = 512
#: the shadow level sits this share of the p1-p99 brightness range above p1
SHADOW_LEVEL_FRACTION = 0.06
#: two projected CRSs count as the same when sample points within this distance of the origin (m)...
CRS_PROBE_EXTENT_M = 1e5
CRS_PROBE_POINTS = 5
#: ...map to themselves within this tolerance (m)
CRS_PROBE_TOLERANCE_M = 1e-6


@dataclass(frozen=True)
class Frame:
    """One input raster (band 1 is used).

    ``transform`` maps pixel corners to metres in ``crs`` (rasterio ``Affine``). A frame without
    georeferencing has ``georeferenced=False`` and is placed in the pixel frame of the first frame.
    ``nodata`` is the declared nodata value (None if none); per-pixel validity comes from GDAL's
    mask (nodata, mask band or alpha) and finiteness, and from the product's special values.
    ``product``: what the label says the file is (kind, product id, units, pixel model: EDR
    decompanding, CDR scaling, special pixels, NAC-R mirroring), see :mod:`nacmosaic.products`.
    ``placement``: for a frame placed without map georeferencing (an index footprint,
    :mod:`nacmosaic.index_placement`), its line-by-line pixel <-> map mapping in ``crs``; then
    ``transform`` is only its best-fitting Affine (pixel size, reports). None = ``transform`` places it.
    """

    path: Path
    crs: CRS | None
    transform: Affine
    width: int
    height: int
    dtype: str
    nodata: float | None
    sun: FrameSun | None
    georeferenced: bool
    product: Product | None = None
    placement: "StripPlacement | None" = None

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def placed(self) -> bool:
        """Whether the frame has a placement of its own: map georeferencing or an index footprint."""
        return self.georeferenced or self.placement is not None

    @property
    def pixel_size(self) -> float:
        """Metres per pixel (geometric mean of the two axes)."""
        t = self.transform
        return math.sqrt(abs(t.a * t.e - t.b * t.d))


def open_frame(path: str | os.PathLike, sun_table: Mapping[str, FrameSun] | None = None) -> Frame:
    """Open ``path`` as a :class:`Frame` (reads the header only).

    The product kind comes from the file's label (:func:`nacmosaic.products.describe_product`),
    not its extension. Sun geometry: ``sun_table`` (keyed by file name, path or stem: an explicit
    table wins), else the label, else None. Raises :class:`UnsupportedFormatError` for files GDAL
    cannot read as rasters, and the products' errors for a truncated label or an EDR whose
    companding cannot be inverted.
    """
    p = Path(path)
    if not p.exists():
        raise RasterReadError(f"{p}: no such file")
    if p.is_dir():
        raise UnsupportedFormatError(f"{p}: is a directory, expected a raster file")
    check_readable(p)  # a truncated PDS3 label is named as such, before GDAL tries the file
    try:
        with open_raster(p) as ds:
            if ds.count < 1 or ds.width < MIN_FRAME_SIDE or ds.height < MIN_FRAME_SIDE:
                raise UnsupportedFormatError(f"{p}: raster has no usable band")
            crs = ds.crs
            transform = ds.transform
            georef = crs is not None and not transform.is_identity
            nodata = ds.nodata
            product = describe_product(p, ds)
            sun = sun_for_frame(label_tags(ds), crs if georef else None, transform, ds.width, ds.height)
            frame = Frame(p, crs if georef else None, transform, ds.width, ds.height,
                          ds.dtypes[0], None if nodata is None else float(nodata), sun, georef, product)
    except RasterioIOError as err:
        raise UnsupportedFormatError(f"{p}: not a raster GDAL can read ({first_line(err)})") from None
    except (RasterioError, CPLE_BaseError) as err:  # GDAL errors rasterio passes through unwrapped
        raise RasterReadError(f"{p}: {first_line(err)}") from None
    for warning in product.warnings:
        log.warning("%s", warning)
    if sun_table:
        hit = sun_table.get(p.name) or sun_table.get(str(p)) or sun_table.get(p.stem)
        if hit is not None:
            frame = replace(frame, sun=hit)
    return frame


def open_frames(paths: Sequence[str | os.PathLike], sun_csv: str | os.PathLike | None = None,
                place: Callable[[list[Frame]], list[Frame]] | None = None) -> list[Frame]:
    """Open every input frame; ``place`` (e.g. index placement, :mod:`nacmosaic.index_placement`)
    may then place frames or leave some out; frames still without georeferencing get the first
    frame's pixel frame (its CRS and transform, or plain pixel coordinates) with a warning."""
    if not paths:
        raise InputError("no input frames given")
    table = read_sun_csv(sun_csv) if sun_csv else None
    frames = [open_frame(p, table) for p in paths]
    if place is not None:
        frames = place(frames)
    # the pixel frame lent to unplaced frames is a placed frame's, whatever the input order
    first = first_placed(frames)
    out = []
    for f in frames:
        if not f.placed:
            log.warning("%s has no georeferencing: placing it in the pixel frame of %s "
                        "(registration must find its position; use a large search margin)",
                        f.name, first.name)
            f = replace(f, crs=first.crs, transform=first.transform if first.georeferenced else Affine.identity())
        out.append(f)
    return out


def first_placed(frames: Sequence[Frame]) -> Frame:
    """The first frame with a placement of its own (:attr:`Frame.placed`), else the first frame:
    the one whose CRS and pixel lattice the mosaic takes, whatever the input order."""
    return next((f for f in frames if f.placed), frames[0])


def drop_duplicate_paths(paths: Sequence[str | os.PathLike]) -> list[Path]:
    """``paths`` with every repeat of an earlier file left out, with a warning: the same file
    after resolving links (``./a.tif`` and ``a.tif``, a symlink), or a hard link to it (same
    device and inode). A frame given twice would otherwise be matched against itself."""
    seen: dict[object, Path] = {}
    kept: list[Path] = []
    for item in paths:
        p = Path(item)
        try:
            st = p.stat()
            identity: object = (st.st_dev, st.st_ino)
        except OSError:  # missing: opening it later says so; compare by resolved path meanwhile
            identity = p.resolve()
        if identity in seen:
            same = "" if str(p) == str(seen[identity]) else f" (the same file as {seen[identity]})"
            log.warning("%s: given more than once%s; using it once", p, same)
            continue
        seen[identity] = p
        kept.append(p)
    return kept


# ---------------------------------------------------------------------------------------------
# Windowed, resampled reads


def source_coords(frame: Frame, map_x: np.ndarray, map_y: np.ndarray, map_crs: CRS | None) -> tuple[np.ndarray, np.ndarray]:
    """Frame pixel-centre coordinates (x, y) of map points given in ``map_crs`` (metres)."""
    mx, my = np.asarray(map_x, np.float64), np.asarray(map_y, np.float64)
    if map_crs is not None and frame.crs is not None and not same_crs(map_crs, frame.crs):
        from pyproj import Transformer

        tr = Transformer.from_crs(map_crs.to_wkt(), frame.crs.to_wkt(), always_xy=True)
        mx, my = tr.transform(mx, my)
        mx, my = np.asarray(mx), np.asarray(my)
    if frame.placement is not None:
        return frame.placement.map_to_pixel(mx, my)
    xy = map_to_pixel_centre(frame.transform, np.stack([mx.ravel(), my.ravel()], axis=1))
    return xy[:, 0].reshape(mx.shape), xy[:, 1].reshape(mx.shape)


_CRS_CACHE: dict[tuple[str, str], bool] = {}


def same_crs(a: CRS, b: CRS) -> bool:
    """True when two CRSs give the same coordinates: equal definitions, or (as when a GeoTIFF
    spells a polar stereographic projection as an equivalent variant) identical numbers for
    sample points within :data:`CRS_PROBE_EXTENT_M` of the origin."""
    key = (a.to_wkt(), b.to_wkt())
    if key not in _CRS_CACHE:
        from pyproj import CRS as PCRS
        from pyproj import Transformer
        from pyproj.exceptions import ProjError

        pa, pb = PCRS.from_wkt(key[0]), PCRS.from_wkt(key[1])
        same = key[0] == key[1] or pa.equals(pb, ignore_axis_order=True)
        if not same and pa.is_projected and pb.is_projected:
            g = np.linspace(-CRS_PROBE_EXTENT_M, CRS_PROBE_EXTENT_M, CRS_PROBE_POINTS)
            x, y = np.meshgrid(g, g)
            try:
                tx, ty = Transformer.from_crs(pa, pb, always_xy=True).transform(x.ravel(), y.ravel())
                same = bool(np.all(np.isfinite(tx)) and np.allclose(tx, x.ravel(), atol=CRS_PROBE_TOLERANCE_M)
                            and np.allclose(ty, y.ravel(), atol=CRS_PROBE_TOLERANCE_M))
            except ProjError:
                same = False
        _CRS_CACHE[key] = same
    return _CRS_CACHE[key]


def read_window(frame: Frame, src_x: np.ndarray, src_y: np.ndarray,
                interpolation: int = cv2.INTER_LINEAR) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``frame`` at frame pixel-centre coordinates ``src_x``, ``src_y`` (float arrays of
    the output shape), reading only the source window they cover.

    When the output is coarser than the source (over :data:`DECIMATED_READ_STEP` source pixels
    per output pixel) the window is read decimated with area averaging, so memory follows the
    output size.
    Returns ``(values float32, valid bool)``; invalid pixels (nodata, outside the frame, or
    touching either under interpolation) are 0 and False.
    """
    shape = np.shape(src_x)
    values = np.zeros(shape, np.float32)
    valid = np.zeros(shape, bool)
    finite = np.isfinite(src_x) & np.isfinite(src_y)
    inside = finite & (src_x > -1) & (src_y > -1) & (src_x < frame.width) & (src_y < frame.height)
    if not inside.any():
        return values, valid
    # extremes over the inside points without copying them out (a window is millions of points)
    x0 = max(int(math.floor(np.min(src_x, where=inside, initial=np.inf))) - READ_PAD_PX, 0)
    y0 = max(int(math.floor(np.min(src_y, where=inside, initial=np.inf))) - READ_PAD_PX, 0)
    x1 = min(int(math.ceil(np.max(src_x, where=inside, initial=-np.inf))) + READ_PAD_PX + 1, frame.width)  # exclusive
    y1 = min(int(math.ceil(np.max(src_y, where=inside, initial=-np.inf))) + READ_PAD_PX + 1, frame.height)
    win_w, win_h = x1 - x0, y1 - y0
    # Source pixels per output pixel, from the coordinate gradients.
    step = _sampling_step(src_x, src_y)
    dec = step if step > DECIMATED_READ_STEP else 1.0
    out_w, out_h = max(int(round(win_w / dec)), 1), max(int(round(win_h / dec)), 1)
    sx, sy = win_w / out_w, win_h / out_h
    try:
        with open_raster(frame.path) as ds:
            data, mask = read_pixels(ds, _pixels(frame), frame.width, Window(x0, y0, win_w, win_h),
                                     (out_h, out_w) if dec > 1 else None)
    except RasterioError as err:
        raise RasterReadError(f"{frame.path}: read failed ({first_line(err)})") from None
    # Pixel centres of the (possibly decimated) window buffer.
    map_x = ((np.where(finite, src_x, _OUTSIDE) - x0 + 0.5) / sx - 0.5).astype(np.float32)
    map_y = ((np.where(finite, src_y, _OUTSIDE) - y0 + 0.5) / sy - 0.5).astype(np.float32)
    values = _remap(data, map_x, map_y, interpolation)
    weight = _remap(mask.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR)
    valid = (weight > FULL_MASK_WEIGHT) & finite
    values[~valid] = 0.0
    return values, valid


def _pixels(frame: Frame):
    return frame.product.pixels if frame.product is not None else None


def _remap(src: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, interpolation: int) -> np.ndarray:
    # OpenCV's remap is limited to SHRT_MAX-sized sources; windows here are far smaller, but
    # split the output into row strips so map arrays stay modest.
    return cv2.remap(src, map_x, map_y, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def _sampling_step(src_x: np.ndarray, src_y: np.ndarray) -> float:
    """Median source-pixel distance between neighbouring output pixels, from the neighbours of
    every :data:`SAMPLING_STEP_STRIDE`-th output row and column (the mapping is smooth; all of
    them cost as much as the read itself)."""
    if src_x.ndim != 2 or min(src_x.shape) < 2:
        return 1.0
    k = SAMPLING_STEP_STRIDE
    dx = np.hypot(np.diff(src_x[::k], axis=1)[:, ::k], np.diff(src_y[::k], axis=1)[:, ::k])
    dy = np.hypot(np.diff(src_x[:, ::k], axis=0)[::k], np.diff(src_y[:, ::k], axis=0)[::k])
    vals = np.concatenate([dx[np.isfinite(dx)], dy[np.isfinite(dy)]])
    return float(np.median(vals)) if vals.size else 1.0


@dataclass(frozen=True)
class FrameStats:
    """Brightness statistics of a frame's valid pixels (in its own units: DN or I/F), from a
    decimated read. ``shadow_level``: values at or below it are treated as shadow."""

    p1: float
    p50: float
    p99: float
    valid_fraction: float
    shadow_level: float

    @property
    def contrast(self) -> float:
        return self.p99 - self.p1


def frame_stats(frame: Frame, max_side: int = STATS_MAX_SIDE) -> FrameStats:
    """Statistics of ``frame`` from a decimated read (at most ``max_side`` pixels a side)."""
    dec = max(frame.width, frame.height) / max_side
    dec = max(dec, 1.0)
    out_w, out_h = max(int(frame.width / dec), MIN_FRAME_SIDE), max(int(frame.height / dec), MIN_FRAME_SIDE)
    try:
        with open_raster(frame.path) as ds:
            data, mask = read_pixels(ds, _pixels(frame), frame.width, Window(0, 0, frame.width, frame.height),
                                     (out_h, out_w), Resampling.nearest)
    except RasterioError as err:
        raise RasterReadError(f"{frame.path}: read failed ({first_line(err)})") from None
    data = data.astype(np.float64)
    if not mask.any():
        return FrameStats(0.0, 0.0, 0.0, 0.0, 0.0)
    p1, p50, p99 = np.percentile(data[mask], [1, 50, 99])
    shadow_level = float(p1 + SHADOW_LEVEL_FRACTION * (p99 - p1))
    return FrameStats(float(p1), float(p50), float(p99), float(mask.mean()), shadow_level)
