"""Sampling frames on windows of the mosaic grid, at full or decimated ("working") resolution.

Grid pixel coordinates (x, y) are pixel-centre based (docs/conventions.md). A working image of a
window starting at whole grid pixel ``origin`` with ``decimation`` grid pixels per working pixel
has its pixel centres at grid x = (x_work + 0.5) * decimation - 0.5 + origin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nacmosaic.alongtrack import DisplacedPull
from nacmosaic.frames import Frame, read_window
from nacmosaic.grid import MosaicGrid, grid_to_frame

#: the smallest working image side (pixels) a window is sampled at, however strongly decimated
MIN_WORKING_SIDE = 8


@dataclass
class Warped:
    """A frame sampled on a grid window. ``values`` float32 (H, W), ``valid`` bool (H, W),
    ``src_x``/``src_y`` the frame pixel-centre coordinates each output pixel was sampled at."""

    values: np.ndarray
    valid: np.ndarray
    src_x: np.ndarray
    src_y: np.ndarray


def work_to_grid(points, origin, decimation: float) -> np.ndarray:
    """Working-image pixel-centre coordinates -> grid pixel-centre coordinates (``origin``: the
    window's first whole grid pixel, a scalar for one axis or (x, y) for points)."""
    return (np.asarray(points, np.float64) + 0.5) * decimation - 0.5 + origin


def grid_to_work(points, origin, decimation: float) -> np.ndarray:
    """Inverse of :func:`work_to_grid`."""
    return (np.asarray(points, np.float64) - origin + 0.5) / decimation - 0.5


def working_shape(box: tuple[int, int, int, int], decimation: float) -> tuple[int, int]:
    """``(width, height)`` in working pixels of the whole-pixel grid box (col0, row0, col1, row1)."""
    col0, row0, col1, row1 = box
    return (max(int(round((col1 - col0) / decimation)), MIN_WORKING_SIDE),
            max(int(round((row1 - row0) / decimation)), MIN_WORKING_SIDE))


def warp_to_grid(frame: Frame, grid: MosaicGrid, col0: int, row0: int, width: int, height: int,
                 decimation: float = 1.0, pull: np.ndarray | None = None) -> Warped:
    """Sample ``frame`` on a window of ``grid``.

    The window starts at whole grid pixel (``col0``, ``row0``) and has ``width`` x ``height``
    output pixels of ``decimation`` grid pixels each. ``pull`` (3x3) maps a grid pixel to the grid
    position, under the frame's input georeferencing, whose content should appear there
    (the inverse of the frame's correction); None = identity; a
    :class:`nacmosaic.alongtrack.DisplacedPull` also undoes the frame's along-track displacement
    (still one sampling of the frame).
    """
    d = float(decimation)
    xs = work_to_grid(np.arange(width, dtype=np.float64), col0, d)
    ys = work_to_grid(np.arange(height, dtype=np.float64), row0, d)
    gx, gy = np.meshgrid(xs, ys)
    if isinstance(pull, DisplacedPull):
        sx, sy = pull.source(frame, grid, gx, gy)
        values, valid = read_window(frame, sx, sy)
        return Warped(values, valid, sx, sy)
    if pull is not None and not np.allclose(pull, np.eye(3)):
        gx, gy = _project(pull, gx, gy)
    sx, sy = grid_to_frame(frame, grid, gx, gy)
    values, valid = read_window(frame, sx, sy)
    return Warped(values, valid, sx, sy)


def warp_box(frame: Frame, grid: MosaicGrid, box: tuple[int, int, int, int], decimation: float) -> Warped:
    """Sample ``frame`` on the whole-pixel grid box (col0, row0, col1, row1) at ``decimation``
    (its working image, :func:`working_shape`)."""
    width, height = working_shape(box, decimation)
    return warp_to_grid(frame, grid, box[0], box[1], width, height, decimation)


def _project(p: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply the 3x3 ``p`` to coordinate arrays of any one shape."""
    w = p[2, 0] * gx + p[2, 1] * gy + p[2, 2]
    return (p[0, 0] * gx + p[0, 1] * gy + p[0, 2]) / w, (p[1, 0] * gx + p[1, 1] * gy + p[1, 2]) / w
