"""Sun geometry of input frames: from label keywords (ISIS3 cube labels, PDS3 labels, our
GeoTIFF tags) or a sidecar CSV.

Sun azimuth is degrees clockwise from grid north (map +y, image up) of the frame's map, elevation
degrees above the horizon (docs/conventions.md). This module is the one place where label
conventions are turned into that:

- ``SUB_SOLAR_AZIMUTH`` / ``SubSolarAzimuth`` (PDS, LROC index, ISIS) and ``NORTH_AZIMUTH`` /
  ``NorthAzimuth`` are degrees clockwise from the image's reference axis (centre to right edge).
  In a map-projected image the right edge is grid east, so grid azimuth = SUB_SOLAR_AZIMUTH + 90;
  without a map, the sun clockwise from true north is SUB_SOLAR_AZIMUTH - NORTH_AZIMUTH.
- ``SubSolarGroundAzimuth`` (ISIS ``campt``) is already clockwise from true north.
- A true-north azimuth becomes a grid azimuth by adding the grid convergence at the frame
  centre (:func:`north_to_grid_azimuth`); a :class:`FrameSun` with ``reference="north"`` is one
  that has no map yet.
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

from rasterio.errors import RasterioError

from nacbase.errors import ParameterError

# Label keywords (ISIS3 cube labels, PDS3 labels, GeoTIFF tags), compared case-insensitively.
_INCIDENCE_KEYS = ("incidenceangle", "incidence_angle")
#: clockwise from the image's reference axis (centre to right edge)
_IMAGE_AZIMUTH_KEYS = ("subsolarazimuth", "sub_solar_azimuth")
_NORTH_AXIS_KEYS = ("northazimuth", "north_azimuth")
#: clockwise from true north
_NORTH_REFERENCED_KEYS = ("subsolargroundazimuth", "solar_azimuth")
#: grid azimuth of the image's reference axis (the right edge points to grid east)
RIGHT_EDGE_GRID_AZIMUTH = 90.0
#: latitude step (degrees) used to find the direction of north on a map
_NORTH_STEP_DEG = 1e-4


@dataclass(frozen=True)
class FrameSun:
    """A frame's sun direction, degrees clockwise from north and degrees above the horizon, and
    where it came from (``source``: ``label``, ``index`` or ``sidecar``). ``reference``: ``grid``
    (clockwise from grid north of the frame's map: the convention) or ``north`` (clockwise from
    true north at the frame centre, for a frame with no map yet)."""

    azimuth_deg: float
    elevation_deg: float
    source: str = "label"
    reference: str = "grid"


#: the columns a --sun CSV must name in its first line (any order; more columns are ignored)
SUN_CSV_COLUMNS = ("file", "azimuth_deg", "elevation_deg")


def read_sun_csv(path: str | os.PathLike) -> dict[str, FrameSun]:
    """Read a sidecar CSV with columns ``file,azimuth_deg,elevation_deg`` (degrees)."""
    p = Path(path)
    try:
        with open(p, newline="") as fh:
            reader = csv.DictReader(fh)
            rows = list(reader)
            header = [name.strip() for name in reader.fieldnames or ()]
    except OSError as err:
        raise ParameterError("sun_csv", f"{p}: cannot read ({err.strerror})") from None
    except (UnicodeDecodeError, csv.Error) as err:
        raise ParameterError("sun_csv", f"{p}: not a text CSV ({err})") from None
    missing = [c for c in SUN_CSV_COLUMNS if c not in header]
    if missing:  # a header-less file would otherwise take its first row for the header
        raise ParameterError("sun_csv", f"{p}: header {','.join(header) or '(empty)'} lacks "
                             f"{','.join(missing)} (expected {','.join(SUN_CSV_COLUMNS)})")
    if not rows:
        raise ParameterError("sun_csv", f"{p}: has a header but no rows")
    rows = [{(k or "").strip(): v for k, v in row.items()} for row in rows]
    table: dict[str, FrameSun] = {}
    for n, row in enumerate(rows, start=2):
        try:
            name = row["file"].strip()
            az, el = float(row["azimuth_deg"]), float(row["elevation_deg"])
        except (KeyError, TypeError, ValueError, AttributeError):
            raise ParameterError("sun_csv", f"{p}: line {n} needs columns file,azimuth_deg,elevation_deg") from None
        if not 0.0 <= el <= 90.0:
            raise ParameterError("sun_csv", f"{p}: line {n}: elevation {el} outside 0-90 deg")
        table[name] = FrameSun(az % 360.0, el, "sidecar")
        table[Path(name).name] = table[name]
    return table


def sun_from_tags(tags: Mapping[str, object], map_projected: bool = True) -> FrameSun | None:
    """Find sun geometry in label keywords (nested dicts from JSON label domains allowed).

    Incidence angle i gives elevation 90 - i (flat-surface approximation). ``map_projected``: the
    image rows run along grid x (a north-up map transform), so an image-referenced
    ``SUB_SOLAR_AZIMUTH`` gives the grid azimuth directly; otherwise it needs ``NORTH_AZIMUTH``
    and gives a true-north azimuth (``reference="north"``), or None without it.
    """
    inc = _find_key(tags, _INCIDENCE_KEYS)
    if inc is None or not 0.0 <= 90.0 - inc <= 90.0:
        return None
    el = 90.0 - inc
    image_az = _find_key(tags, _IMAGE_AZIMUTH_KEYS)
    if image_az is not None:
        if map_projected:
            return FrameSun((image_az + RIGHT_EDGE_GRID_AZIMUTH) % 360.0, el, "label")
        north_axis = _find_key(tags, _NORTH_AXIS_KEYS)
        if north_axis is not None:
            return FrameSun((image_az - north_axis) % 360.0, el, "label", "north")
    true_az = _find_key(tags, _NORTH_REFERENCED_KEYS)
    if true_az is not None:
        return FrameSun(true_az % 360.0, el, "label", "north")
    return None


def sun_for_frame(tags: Mapping[str, object], crs, transform, width: int, height: int) -> FrameSun | None:
    """The label's sun for a frame with map ``crs`` and ``transform`` (None for no map), as a grid
    azimuth whenever the frame has a map (true-north azimuths are turned at the frame centre)."""
    north_up = crs is not None and transform.b == 0 and transform.d == 0 and transform.a > 0 > transform.e
    sun = sun_from_tags(tags, map_projected=north_up)
    if sun is None or sun.reference == "grid" or crs is None:
        return sun
    cx, cy = transform * (width / 2.0, height / 2.0)
    lon, lat = map_to_lonlat(crs, cx, cy)
    return north_to_grid(sun, crs, lon, lat)


def map_to_lonlat(crs, x: float, y: float) -> tuple[float, float]:
    """Longitude and latitude (degrees, the CRS's own geographic datum) of map point (x, y) metres."""
    from pyproj import CRS as PCRS
    from pyproj import Transformer

    pcrs = PCRS.from_user_input(crs.to_wkt() if hasattr(crs, "to_wkt") else crs)
    lon, lat = Transformer.from_crs(pcrs, pcrs.geodetic_crs, always_xy=True).transform(x, y)
    return float(lon), float(lat)


def grid_convergence_deg(crs, lon: float, lat: float) -> float:
    """Grid azimuth of true north (degrees clockwise from grid north, map +y) at (lon, lat)
    degrees in ``crs``; 0 on the central meridian of a polar stereographic grid."""
    from pyproj import CRS as PCRS
    from pyproj import Transformer

    pcrs = PCRS.from_user_input(crs.to_wkt() if hasattr(crs, "to_wkt") else crs)
    tr = Transformer.from_crs(pcrs.geodetic_crs, pcrs, always_xy=True)
    step = _NORTH_STEP_DEG if lat + _NORTH_STEP_DEG <= 90.0 else -_NORTH_STEP_DEG
    x0, y0 = tr.transform(lon, lat)
    x1, y1 = tr.transform(lon, lat + step)
    dx, dy = (x1 - x0, y1 - y0) if step > 0 else (x0 - x1, y0 - y1)
    return math.degrees(math.atan2(dx, dy)) % 360.0


def north_to_grid(sun: FrameSun, crs, lon: float, lat: float) -> FrameSun:
    """``sun`` with a true-north azimuth turned into the grid azimuth of ``crs`` at (lon, lat)."""
    if sun.reference == "grid":
        return sun
    az = (sun.azimuth_deg + grid_convergence_deg(crs, lon, lat)) % 360.0
    return FrameSun(az, sun.elevation_deg, sun.source, "grid")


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


def label_tags(ds) -> dict:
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
