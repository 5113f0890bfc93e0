"""Input frames: open a raster (GeoTIFF, ISIS3 ``.cub``, PDS3 ``.IMG``/``.LBL``) as a :class:`Frame`
and read resampled windows of it, never the whole frame.

Conventions (docs/conventions.md): image points are (x, y) pixels with (0, 0) the centre of the
top-left pixel; transforms are rasterio ``Affine`` (pixel-corner based); map units are metres;
sun azimuth is degrees clockwise from map north, elevation degrees above the horizon.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import cv2
import numpy as np
from affine import Affine
from rasterio.crs import CRS
from rasterio._err import CPLE_BaseError
from rasterio.enums import Resampling
from rasterio.errors import RasterioError, RasterioIOError
from rasterio.windows import Window

from nacbase.errors import InputError, RasterReadError, UnsupportedFormatError
from nacbase.geo import map_to_pixel_centre
from nacbase.rasters import open_raster

log = logging.getLogger(__name__)

# Label keywords (ISIS3 cube labels, PDS3 labels, our GeoTIFF tags), compared case-insensitively.
_INCIDENCE_KEYS = ("incidenceangle", "incidence_angle")
_AZIMUTH_KEYS = ("subsolarazimuth", "sub_solar_azimuth", "subsolargroundazimuth", "solar_azimuth")


@dataclass(frozen=True)
class Sun:
    """Sun direction for a frame: degrees clockwise from map north, degrees above the horizon.
    ``source`` says where it came from (``label``, ``sidecar``)."""

    azimuth_deg: float
    elevation_deg: float
    source: str = "label"


@dataclass(frozen=True)
class Frame:
    """One input raster (band 1 is used).

    ``transform`` maps pixel corners to metres in ``crs`` (rasterio ``Affine``). A frame without
    georeferencing has ``georeferenced=False`` and is placed in the pixel frame of the first frame.
    ``nodata`` is the declared nodata value (None if none); per-pixel validity comes from GDAL's
    mask (nodata, mask band or alpha) and finiteness.
    """

    path: Path
    crs: CRS | None
    transform: Affine
    width: int
    height: int
    dtype: str
    nodata: float | None
    sun: Sun | None
    georeferenced: bool

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def pixel_size(self) -> float:
        """Metres per pixel (geometric mean of the two axes)."""
        t = self.transform
        return math.sqrt(abs(t.a * t.e - t.b * t.d))


def open_frame(path: str | os.PathLike, sun_table: Mapping[str, Sun] | None = None) -> Frame:
    """Open ``path`` as a :class:`Frame` (reads the header only).

    Sun geometry: the label first, else ``sun_table`` (keyed by file name or path), else None.
    Raises :class:`UnsupportedFormatError` for files GDAL cannot read as rasters.
    """
    p = Path(path)
    if not p.exists():
        raise RasterReadError(f"{p}: no such file")
    if p.is_dir():
        raise UnsupportedFormatError(f"{p}: is a directory, expected a raster file")
    try:
        with open_raster(p) as ds:
            if ds.count < 1 or ds.width < 2 or ds.height < 2:
                raise UnsupportedFormatError(f"{p}: raster has no usable band")
            crs = ds.crs
            transform = ds.transform
            georef = crs is not None and not transform.is_identity
            nodata = ds.nodata
            sun = sun_from_tags(_all_tags(ds))
            frame = Frame(p, crs if georef else None, transform, ds.width, ds.height,
                          ds.dtypes[0], None if nodata is None else float(nodata), sun, georef)
    except RasterioIOError as err:
        raise UnsupportedFormatError(f"{p}: not a raster GDAL can read ({_first_line(err)})") from None
    except (RasterioError, CPLE_BaseError) as err:  # GDAL errors rasterio passes through unwrapped
        raise RasterReadError(f"{p}: {_first_line(err)}") from None
    if frame.sun is None and sun_table:
        hit = sun_table.get(p.name) or sun_table.get(str(p)) or sun_table.get(p.stem)
        if hit is not None:
            frame = replace(frame, sun=hit)
    return frame


def open_frames(paths: Sequence[str | os.PathLike], sun_csv: str | os.PathLike | None = None) -> list[Frame]:
    """Open every input frame; frames without georeferencing get the first frame's pixel frame
    (its CRS and transform, or plain pixel coordinates) with a warning."""
    if not paths:
        raise InputError("no input frames given")
    table = read_sun_csv(sun_csv) if sun_csv else None
    frames = [open_frame(p, table) for p in paths]
    first = frames[0]
    out = []
    for f in frames:
        if not f.georeferenced:
            log.warning("%s has no georeferencing: placing it in the pixel frame of %s "
                        "(registration must find its position; use a large --search-margin)",
                        f.name, first.name)
            f = replace(f, crs=first.crs, transform=first.transform if first.georeferenced else Affine.identity())
        out.append(f)
    return out


def read_sun_csv(path: str | os.PathLike) -> dict[str, Sun]:
    """Read a sidecar CSV with columns ``file,azimuth_deg,elevation_deg`` (degrees)."""
    p = Path(path)
    try:
        with open(p, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as err:
        raise InputError(f"--sun {p}: cannot read ({err.strerror})") from None
    table: dict[str, Sun] = {}
    for n, row in enumerate(rows, start=2):
        try:
            name = row["file"].strip()
            az, el = float(row["azimuth_deg"]), float(row["elevation_deg"])
        except (KeyError, TypeError, ValueError, AttributeError):
            raise InputError(f"--sun {p}: line {n} needs columns file,azimuth_deg,elevation_deg") from None
        if not 0.0 <= el <= 90.0:
            raise InputError(f"--sun {p}: line {n}: elevation {el} outside 0-90 deg")
        table[name] = Sun(az % 360.0, el, "sidecar")
        table[Path(name).name] = table[name]
    return table


def sun_from_tags(tags: Mapping[str, object]) -> Sun | None:
    """Find sun geometry in label keywords (nested dicts from JSON label domains allowed).

    Incidence angle i gives elevation 90 - i (flat-surface approximation); the sub-solar azimuth
    is taken as degrees clockwise from north.
    """
    inc = _find_key(tags, _INCIDENCE_KEYS)
    az = _find_key(tags, _AZIMUTH_KEYS)
    if inc is None or az is None:
        return None
    el = 90.0 - inc
    if not 0.0 <= el <= 90.0:
        return None
    return Sun(az % 360.0, el, "label")


def _find_key(tree: object, keys: Iterable[str]) -> float | None:
    keys = tuple(keys)
    if isinstance(tree, Mapping):
        for k, v in tree.items():
            if str(k).lower() in keys:
                val = _as_float(v)
                if val is not None:
                    return val
        for v in tree.values():
            if isinstance(v, (Mapping, list)):
                found = _find_key(v, keys)
                if found is not None:
                    return found
    elif isinstance(tree, list):
        for v in tree:
            found = _find_key(v, keys)
            if found is not None:
                return found
    return None


def _as_float(v: object) -> float | None:
    if isinstance(v, Mapping):  # ISIS JSON labels give {"value": 12.3, "unit": "DEGREE"}
        v = v.get("value", v.get("_value"))
    if isinstance(v, str):
        v = v.split("<")[0].strip()
    try:
        out = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return out if math.isfinite(out) else None


def _all_tags(ds) -> dict:
    """Every metadata item of a dataset, JSON label domains (``json:ISIS3``) parsed."""
    tags: dict = dict(ds.tags())
    try:
        namespaces = ds.tag_namespaces() or []
    except RasterioError:
        namespaces = []
    for ns in namespaces:
        if ns.startswith("json:"):
            try:
                tags[ns] = _json_domain(ds.tags(ns=ns))
            except (ValueError, RasterioError):
                continue
        elif not ns.startswith("xml:") and ns not in ("IMAGE_STRUCTURE", "DERIVED_SUBDATASETS"):
            try:
                tags[ns] = dict(ds.tags(ns=ns))
            except RasterioError:
                continue
    return tags


def _json_domain(raw: Mapping[str, str]) -> dict:
    # GDAL hands a JSON label domain over as one string, which rasterio splits at its first
    # ':' as if it were KEY:VALUE; join it back before parsing.
    if not raw:
        return {}
    if len(raw) == 1:
        key, value = next(iter(raw.items()))
        for text in (f"{key}:{value}", value):
            try:
                return json.loads(text)
            except ValueError:
                continue
        raise ValueError("unparsable JSON label")
    return dict(raw)


def _first_line(err: Exception) -> str:
    return str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__


# ---------------------------------------------------------------------------------------------
# Windowed, resampled reads


def source_coords(frame: Frame, map_x: np.ndarray, map_y: np.ndarray, map_crs: CRS | None) -> tuple[np.ndarray, np.ndarray]:
    """Frame pixel-centre coordinates (x, y) of map points given in ``map_crs`` (metres)."""
    mx, my = np.asarray(map_x, np.float64), np.asarray(map_y, np.float64)
    if map_crs is not None and frame.crs is not None and not _same_crs(map_crs, frame.crs):
        from pyproj import Transformer

        tr = Transformer.from_crs(map_crs.to_wkt(), frame.crs.to_wkt(), always_xy=True)
        mx, my = tr.transform(mx, my)
        mx, my = np.asarray(mx), np.asarray(my)
    xy = map_to_pixel_centre(frame.transform, np.stack([mx.ravel(), my.ravel()], axis=1))
    return xy[:, 0].reshape(mx.shape), xy[:, 1].reshape(mx.shape)


_CRS_CACHE: dict[tuple[str, str], bool] = {}


def _same_crs(a: CRS, b: CRS) -> bool:
    """True when two CRSs give the same coordinates: equal definitions, or (as when a GeoTIFF
    spells a polar stereographic projection as an equivalent variant) identical numbers for
    sample points within 100 km of the origin."""
    key = (a.to_wkt(), b.to_wkt())
    if key not in _CRS_CACHE:
        from pyproj import CRS as PCRS
        from pyproj import Transformer
        from pyproj.exceptions import ProjError

        pa, pb = PCRS.from_wkt(key[0]), PCRS.from_wkt(key[1])
        same = key[0] == key[1] or pa.equals(pb, ignore_axis_order=True)
        if not same and pa.is_projected and pb.is_projected:
            g = np.linspace(-1e5, 1e5, 5)
            x, y = np.meshgrid(g, g)
            try:
                tx, ty = Transformer.from_crs(pa, pb, always_xy=True).transform(x.ravel(), y.ravel())
                same = bool(np.all(np.isfinite(tx)) and np.allclose(tx, x.ravel(), atol=1e-6)
                            and np.allclose(ty, y.ravel(), atol=1e-6))
            except ProjError:
                same = False
        _CRS_CACHE[key] = same
    return _CRS_CACHE[key]


def read_window(frame: Frame, src_x: np.ndarray, src_y: np.ndarray,
                interpolation: int = cv2.INTER_LINEAR) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``frame`` at frame pixel-centre coordinates ``src_x``, ``src_y`` (float arrays of
    the output shape), reading only the source window they cover.

    When the output is coarser than the source (more than 1.5 source pixels per output pixel)
    the window is read decimated with area averaging, so memory follows the output size.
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
    x0 = max(int(math.floor(src_x[inside].min())) - 2, 0)
    y0 = max(int(math.floor(src_y[inside].min())) - 2, 0)
    x1 = min(int(math.ceil(src_x[inside].max())) + 3, frame.width)
    y1 = min(int(math.ceil(src_y[inside].max())) + 3, frame.height)
    win_w, win_h = x1 - x0, y1 - y0
    # Source pixels per output pixel, from the coordinate gradients.
    step = _sampling_step(src_x, src_y)
    dec = step if step > 1.5 else 1.0
    out_w, out_h = max(int(round(win_w / dec)), 1), max(int(round(win_h / dec)), 1)
    sx, sy = win_w / out_w, win_h / out_h
    try:
        with open_raster(frame.path) as ds:
            win = Window(x0, y0, win_w, win_h)
            kw = dict(window=win, out_shape=(out_h, out_w), resampling=Resampling.average) if dec > 1 else dict(window=win)
            data = ds.read(1, masked=False, **kw).astype(np.float32, copy=False)
            mask = ds.read_masks(1, **({**kw, "resampling": Resampling.nearest} if dec > 1 else kw)) > 0
    except RasterioError as err:
        raise RasterReadError(f"{frame.path}: read failed ({_first_line(err)})") from None
    mask &= np.isfinite(data)
    data = np.where(mask, data, 0.0).astype(np.float32)
    # Pixel centres of the (possibly decimated) window buffer.
    map_x = ((np.where(finite, src_x, -10.0) - x0 + 0.5) / sx - 0.5).astype(np.float32)
    map_y = ((np.where(finite, src_y, -10.0) - y0 + 0.5) / sy - 0.5).astype(np.float32)
    values = _remap(data, map_x, map_y, interpolation)
    weight = _remap(mask.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR)
    valid = (weight > 0.999) & finite
    values[~valid] = 0.0
    return values, valid


def _remap(src: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, interpolation: int) -> np.ndarray:
    # OpenCV's remap is limited to SHRT_MAX-sized sources; windows here are far smaller, but
    # split the output into row strips so map arrays stay modest.
    return cv2.remap(src, map_x, map_y, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def _sampling_step(src_x: np.ndarray, src_y: np.ndarray) -> float:
    if src_x.ndim != 2 or min(src_x.shape) < 2:
        return 1.0
    dx = np.hypot(np.diff(src_x, axis=1), np.diff(src_y, axis=1))
    dy = np.hypot(np.diff(src_x, axis=0), np.diff(src_y, axis=0))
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


def frame_stats(frame: Frame, max_side: int = 512) -> FrameStats:
    """Statistics of ``frame`` from a decimated read (at most ``max_side`` pixels a side)."""
    dec = max(frame.width, frame.height) / max_side
    dec = max(dec, 1.0)
    out_w, out_h = max(int(frame.width / dec), 2), max(int(frame.height / dec), 2)
    try:
        with open_raster(frame.path) as ds:
            data = ds.read(1, out_shape=(out_h, out_w), resampling=Resampling.nearest).astype(np.float64)
            mask = ds.read_masks(1, out_shape=(out_h, out_w), resampling=Resampling.nearest) > 0
    except RasterioError as err:
        raise RasterReadError(f"{frame.path}: read failed ({_first_line(err)})") from None
    mask &= np.isfinite(data)
    if not mask.any():
        return FrameStats(0.0, 0.0, 0.0, 0.0, 0.0)
    p1, p50, p99 = np.percentile(data[mask], [1, 50, 99])
    return FrameStats(float(p1), float(p50), float(p99), float(mask.mean()), float(p1 + 0.06 * (p99 - p1)))
