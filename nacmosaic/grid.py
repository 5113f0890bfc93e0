"""The mosaic grid and the one place where frame pixels, map metres and grid pixels convert.

A :class:`MosaicGrid` is a north-up raster grid (rasterio ``Affine``, pixel-corner based) in the
mosaic CRS. Grid and frame pixel coordinates (x, y) follow the image convention: (0, 0) is the
centre of the top-left pixel (docs/conventions.md); the half-pixel shift lives in
:mod:`nacbase.geo`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from affine import Affine
from rasterio.crs import CRS

from nacbase.errors import InputError, ParameterError
from nacbase.geo import map_to_pixel_centre, pixel_centre_to_map
from nacmosaic.frames import Frame, first_placed, same_crs, source_coords

#: reprojection round-off tolerated at a grid edge (pixels): an edge 1e-9 px past a boundary is on it
EDGE_TOLERANCE_PX = 1e-6
#: points per side along a frame's outer edge when its footprint is traced
EDGE_POINTS = 9


@dataclass(frozen=True)
class MosaicGrid:
    """``crs``: mosaic CRS (None = plain pixel frame); ``transform``: grid Affine; ``width``,
    ``height``: size in pixels; ``res``: metres per pixel."""

    crs: CRS | None
    transform: Affine
    width: int
    height: int

    @property
    def res(self) -> float:
        return abs(self.transform.a)

    def pixel_to_map(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grid pixel-centre coordinates -> map metres (arrays of any one shape)."""
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        m = pixel_centre_to_map(self.transform, np.stack([x.ravel(), y.ravel()], axis=1))
        return m[:, 0].reshape(x.shape), m[:, 1].reshape(x.shape)

    def map_to_pixel(self, mx: np.ndarray, my: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map metres -> grid pixel-centre coordinates (arrays of any one shape)."""
        mx, my = np.broadcast_arrays(np.asarray(mx, np.float64), np.asarray(my, np.float64))
        p = map_to_pixel_centre(self.transform, np.stack([mx.ravel(), my.ravel()], axis=1))
        return p[:, 0].reshape(mx.shape), p[:, 1].reshape(mx.shape)

    def subgrid(self, col_off: int, row_off: int, width: int, height: int) -> "MosaicGrid":
        """The grid of a window (whole-pixel offsets) of this grid."""
        return MosaicGrid(self.crs, self.transform @ Affine.translation(col_off, row_off), width, height)

    def decimated(self, factor: float) -> "MosaicGrid":
        """The same extent at ``factor`` times coarser pixels."""
        return MosaicGrid(self.crs, self.transform @ Affine.scale(factor),
                          max(int(math.ceil(self.width / factor)), 1), max(int(math.ceil(self.height / factor)), 1))


def frame_edge_points(frame: Frame, n: int = EDGE_POINTS) -> np.ndarray:
    """(x, y) pixel-centre coordinates of points along the frame's outer pixel edges, (4 n, 2)."""
    xs = np.linspace(-0.5, frame.width - 0.5, n)
    ys = np.linspace(-0.5, frame.height - 0.5, n)
    top = np.stack([xs, np.full(n, -0.5)], 1)
    bottom = np.stack([xs, np.full(n, frame.height - 0.5)], 1)
    left = np.stack([np.full(n, -0.5), ys], 1)
    right = np.stack([np.full(n, frame.width - 0.5), ys], 1)
    return np.concatenate([top, right, bottom, left])


def frame_to_map(frame: Frame, points_xy: np.ndarray, crs: CRS | None) -> np.ndarray:
    """Frame pixel-centre points -> map metres in ``crs``, (N, 2) (through the frame's
    ``placement`` when it has one, else its ``transform``)."""
    if frame.placement is not None:
        m = frame.placement.pixel_to_map(points_xy)
    else:
        m = pixel_centre_to_map(frame.transform, points_xy)
    if crs is not None and frame.crs is not None and not same_crs(crs, frame.crs):
        from pyproj import Transformer

        tr = Transformer.from_crs(frame.crs.to_wkt(), crs.to_wkt(), always_xy=True)
        mx, my = tr.transform(m[:, 0], m[:, 1])
        m = np.stack([np.asarray(mx), np.asarray(my)], axis=1)
    return m


def frame_to_grid(frame: Frame, grid: MosaicGrid, points_xy: np.ndarray) -> np.ndarray:
    """Frame pixel-centre points -> grid pixel-centre points under the frame's input
    georeferencing, (N, 2)."""
    m = frame_to_map(frame, points_xy, grid.crs)
    gx, gy = grid.map_to_pixel(m[:, 0], m[:, 1])
    return np.stack([gx, gy], 1)


def grid_to_frame(frame: Frame, grid: MosaicGrid, gx: np.ndarray, gy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grid pixel-centre coordinates -> the frame's pixel-centre coordinates under its input
    georeferencing (arrays of any one shape)."""
    direct = _direct_affine(frame, grid)
    if direct is not None:  # one affine, without the map-coordinate arrays in between
        gx, gy = np.asarray(gx, np.float64), np.asarray(gy, np.float64)
        return direct.a * gx + direct.b * gy + direct.c, direct.d * gx + direct.e * gy + direct.f
    mx, my = grid.pixel_to_map(gx, gy)
    return source_coords(frame, mx, my, grid.crs)


def _direct_affine(frame: Frame, grid: MosaicGrid) -> Affine | None:
    """Grid pixel centre -> frame pixel centre as one affine, when the frame is placed by its own
    affine transform in the grid's CRS (no reprojection, no index placement); else None."""
    if frame.placement is not None:
        return None
    if grid.crs is not None and frame.crs is not None and not same_crs(grid.crs, frame.crs):
        return None
    return Affine.translation(-0.5, -0.5) * ~frame.transform * grid.transform * Affine.translation(0.5, 0.5)


def mosaic_grid(frames: Sequence[Frame], crs: CRS | None = None, res: float | None = None,
                margin_m: float = 0.0) -> MosaicGrid:
    """A north-up grid covering every frame's footprint grown by ``margin_m`` metres.

    ``crs`` defaults to the CRS of the first placed frame (georeferenced or index-placed), ``res``
    (metres per pixel) to the finest input. The grid's pixel edges fall on that frame's lattice
    when resolutions agree, so that frame is not resampled.
    """
    if not frames:
        raise InputError("no frames to mosaic")
    first = first_placed(frames)
    crs = crs if crs is not None else first.crs
    if res is None:
        res = min(_pixel_size_in(f, crs) for f in frames)
    if not (res > 0 and math.isfinite(res)):
        raise ParameterError("res", f"{res}: must be a positive number of metres per pixel")
    pts = np.concatenate([frame_to_map(f, frame_edge_points(f), crs) for f in frames])
    minx, miny = pts.min(axis=0) - margin_m
    maxx, maxy = pts.max(axis=0) + margin_m
    ox, oy = first.transform.c, first.transform.f
    if first.transform.e > 0 and first.placement is None:  # a plain pixel frame (y grows down in map units too)
        x0 = ox + _floor((minx - ox) / res) * res
        y0 = oy + _floor((miny - oy) / res) * res
        transform = Affine(res, 0, x0, 0, res, y0)
        width = _ceil((maxx - x0) / res)
        height = _ceil((maxy - y0) / res)
    else:
        x0 = ox + _floor((minx - ox) / res) * res
        y0 = oy + _ceil((maxy - oy) / res) * res
        transform = Affine(res, 0, x0, 0, -res, y0)
        width = _ceil((maxx - x0) / res)
        height = _ceil((y0 - miny) / res)
    return MosaicGrid(crs, transform, max(width, 1), max(height, 1))


def _floor(v: float) -> int:
    return int(math.floor(v + EDGE_TOLERANCE_PX))


def _ceil(v: float) -> int:
    return int(math.ceil(v - EDGE_TOLERANCE_PX))


def _pixel_size_in(frame: Frame, crs: CRS | None) -> float:
    if crs is None or frame.crs is None or same_crs(crs, frame.crs):
        return frame.pixel_size
    cx, cy = (frame.width - 1) / 2, (frame.height - 1) / 2
    m = frame_to_map(frame, np.array([[cx, cy], [cx + 1, cy], [cx, cy + 1]]), crs)
    (ax, ay), (bx, by) = m[1] - m[0], m[2] - m[0]
    # one input pixel's area in map units (2D cross product), as a square's side
    return float(math.sqrt(abs(ax * by - ay * bx)))
