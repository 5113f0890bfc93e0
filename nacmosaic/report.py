"""Build outputs besides the mosaic: ``<out>.report.json``, a preview PNG and per-pair match
pictures. Everything is written atomically.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import rasterio
from rasterio.enums import Resampling

from nacmosaic.atomic import atomic_output
from nacmosaic.match.base import to_uint8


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

    with rasterio.open(mosaic) as ds:
        scale = max(ds.width, ds.height) / max_side
        scale = max(scale, 1.0)
        shape = (max(int(ds.height / scale), 1), max(int(ds.width / scale), 1))
        data = ds.read(1, out_shape=shape, resampling=Resampling.average)
        valid = ds.read_masks(1, out_shape=shape, resampling=Resampling.nearest) > 0
    grey = to_uint8(data, valid)
    rgba = np.dstack([grey, grey, grey, np.where(valid, 255, 0).astype(np.uint8)])
    with atomic_output(path) as tmp:
        Image.fromarray(rgba, "RGBA").save(tmp, format="PNG")


def draw_matches(image0: np.ndarray, image1: np.ndarray, points0: np.ndarray, points1: np.ndarray,
                 title: str = "", max_lines: int = 200) -> np.ndarray:
    """Side-by-side RGB picture of two images with lines between matched (x, y) points
    (pixel-centre coordinates of each image)."""
    a, b = to_uint8(image0), to_uint8(image1)
    h = max(a.shape[0], b.shape[0])
    gap = 8
    canvas = np.zeros((h, a.shape[1] + gap + b.shape[1], 3), np.uint8)
    canvas[:a.shape[0], :a.shape[1]] = a[..., None]
    canvas[:b.shape[0], a.shape[1] + gap:] = b[..., None]
    off = a.shape[1] + gap
    n = len(points0)
    step = max(1, int(math.ceil(n / max_lines)))
    rng = np.random.default_rng(0)
    for k in range(0, n, step):
        colour = tuple(int(c) for c in rng.integers(80, 256, 3))
        p = (int(round(points0[k][0])), int(round(points0[k][1])))
        q = (int(round(points1[k][0])) + off, int(round(points1[k][1])))
        cv2.line(canvas, p, q, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, p, 2, colour, -1)
        cv2.circle(canvas, q, 2, colour, -1)
    if title:
        cv2.putText(canvas, title, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 0), 1, cv2.LINE_AA)
    return canvas


def write_picture(path: Path, rgb: np.ndarray) -> None:
    """Write an RGB uint8 array as PNG."""
    from PIL import Image

    with atomic_output(path) as tmp:
        Image.fromarray(rgb, "RGB").save(tmp, format="PNG")
