"""Pixel <-> map coordinate conversion: the one place where the pixel-centre convention of image
points meets rasterio's pixel-corner ``Affine``.
"""

from __future__ import annotations

import numpy as np
from affine import Affine


def pixel_centre_to_map(transform: Affine, points_xy: np.ndarray) -> np.ndarray:
    """Map (x, y) image points (pixel-centre origin) to map coordinates (metres), shape (N, 2)."""
    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2) + 0.5
    a, b, c, d, e, f = transform.a, transform.b, transform.c, transform.d, transform.e, transform.f
    return np.stack([a * pts[:, 0] + b * pts[:, 1] + c, d * pts[:, 0] + e * pts[:, 1] + f], axis=1)


def map_to_pixel_centre(transform: Affine, points_map: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pixel_centre_to_map`: map coordinates (metres) to (x, y) image points."""
    inv = ~transform
    pts = np.asarray(points_map, dtype=np.float64).reshape(-1, 2)
    cols = inv.a * pts[:, 0] + inv.b * pts[:, 1] + inv.c
    rows = inv.d * pts[:, 0] + inv.e * pts[:, 1] + inv.f
    return np.stack([cols - 0.5, rows - 0.5], axis=1)
