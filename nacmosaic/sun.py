"""Sun geometry of input frames: from label keywords (ISIS3 cube labels, PDS3 labels, our
GeoTIFF tags) or a sidecar CSV.

Sun azimuth is degrees clockwise from map north, elevation degrees above the horizon
(docs/conventions.md).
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

# Label keywords (ISIS3 cube labels, PDS3 labels, our GeoTIFF tags), compared case-insensitively.
_INCIDENCE_KEYS = ("incidenceangle", "incidence_angle")
_AZIMUTH_KEYS = ("subsolarazimuth", "sub_solar_azimuth", "subsolargroundazimuth", "solar_azimuth")


@dataclass(frozen=True)
class FrameSun:
    """A frame's sun direction, degrees clockwise from map north and degrees above the horizon,
    and where it came from (``source``: ``label`` or ``sidecar``)."""

    azimuth_deg: float
    elevation_deg: float
    source: str = "label"


def read_sun_csv(path: str | os.PathLike) -> dict[str, FrameSun]:
    """Read a sidecar CSV with columns ``file,azimuth_deg,elevation_deg`` (degrees)."""
    p = Path(path)
    try:
        with open(p, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as err:
        raise ParameterError("sun_csv", f"{p}: cannot read ({err.strerror})") from None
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


def sun_from_tags(tags: Mapping[str, object]) -> FrameSun | None:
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
    return FrameSun(az % 360.0, el, "label")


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
