"""Build outputs besides the mosaic: ``<out>.report.json``, a preview PNG and per-pair match
pictures. Everything is written atomically.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from rasterio.enums import Resampling

from nacbase.atomic import atomic_output
from nacmosaic.match.base import to_uint8
from nacbase.rasters import open_raster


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


def write_preview(mosaic: Path, path: Path, max_side: int = 1024) -> None:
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


