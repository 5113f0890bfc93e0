"""The mosaic grid, frame footprints in it, and the graph of overlapping pairs.

A :class:`MosaicGrid` is a north-up raster grid (rasterio ``Affine``, pixel-corner based) in the
mosaic CRS. Grid pixel coordinates (x, y) follow the image convention: (0, 0) is the centre of
the grid's top-left pixel. Footprints are axis-aligned boxes in grid pixels.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from affine import Affine
from rasterio.crs import CRS

from nacbase.errors import InputError
from nacmosaic.frames import Frame, _same_crs

log = logging.getLogger(__name__)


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
        """Grid pixel-centre coordinates -> map metres."""
        t = self.transform
        return t.a * (x + 0.5) + t.b * (y + 0.5) + t.c, t.d * (x + 0.5) + t.e * (y + 0.5) + t.f

    def map_to_pixel(self, mx: np.ndarray, my: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        inv = ~self.transform
        return inv.a * mx + inv.b * my + inv.c - 0.5, inv.d * mx + inv.e * my + inv.f - 0.5

    def subgrid(self, col_off: int, row_off: int, width: int, height: int) -> "MosaicGrid":
        """The grid of a window (whole-pixel offsets) of this grid."""
        return MosaicGrid(self.crs, self.transform @ Affine.translation(col_off, row_off), width, height)

    def decimated(self, factor: float) -> "MosaicGrid":
        """The same extent at ``factor`` times coarser pixels."""
        return MosaicGrid(self.crs, self.transform @ Affine.scale(factor),
                          max(int(math.ceil(self.width / factor)), 1), max(int(math.ceil(self.height / factor)), 1))


@dataclass(frozen=True)
class Footprint:
    """Axis-aligned bounds of a frame in grid pixel coordinates (pixel edges, x0 < x1, y0 < y1)."""

    x0: float
    y0: float
    x1: float
    y1: float

    def grown(self, margin_px: float) -> "Footprint":
        return Footprint(self.x0 - margin_px, self.y0 - margin_px, self.x1 + margin_px, self.y1 + margin_px)

    def intersection(self, other: "Footprint") -> "Footprint | None":
        x0, y0 = max(self.x0, other.x0), max(self.y0, other.y0)
        x1, y1 = min(self.x1, other.x1), min(self.y1, other.y1)
        return Footprint(x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None

    @property
    def area(self) -> float:
        return (self.x1 - self.x0) * (self.y1 - self.y0)


@dataclass(frozen=True)
class Pair:
    """Two frames (indices, i < j) whose grown footprints intersect; ``window`` is the
    intersection of their footprints grown by the search margin, in grid pixels."""

    i: int
    j: int
    window: Footprint


def frame_edge_points(frame: Frame, n: int = 9) -> np.ndarray:
    """(x, y) pixel-centre coordinates of points along the frame's outer pixel edges, (4 n, 2)."""
    xs = np.linspace(-0.5, frame.width - 0.5, n)
    ys = np.linspace(-0.5, frame.height - 0.5, n)
    top = np.stack([xs, np.full(n, -0.5)], 1)
    bottom = np.stack([xs, np.full(n, frame.height - 0.5)], 1)
    left = np.stack([np.full(n, -0.5), ys], 1)
    right = np.stack([np.full(n, frame.width - 0.5), ys], 1)
    return np.concatenate([top, right, bottom, left])


def frame_to_map(frame: Frame, points_xy: np.ndarray, crs: CRS | None) -> np.ndarray:
    """Frame pixel-centre points -> map metres in ``crs``, (N, 2)."""
    from nacbase.geo import pixel_centre_to_map

    m = pixel_centre_to_map(frame.transform, points_xy)
    if crs is not None and frame.crs is not None and not _same_crs(crs, frame.crs):
        from pyproj import Transformer

        tr = Transformer.from_crs(frame.crs.to_wkt(), crs.to_wkt(), always_xy=True)
        mx, my = tr.transform(m[:, 0], m[:, 1])
        m = np.stack([np.asarray(mx), np.asarray(my)], axis=1)
    return m


def mosaic_grid(frames: Sequence[Frame], crs: CRS | None = None, res: float | None = None,
                margin_m: float = 0.0) -> MosaicGrid:
    """A north-up grid covering every frame's footprint grown by ``margin_m`` metres.

    ``crs`` defaults to the first frame's CRS, ``res`` (metres per pixel) to the finest input.
    The grid's pixel edges fall on the first frame's lattice when resolutions agree, so that
    frame is not resampled.
    """
    if not frames:
        raise InputError("no frames to mosaic")
    first = frames[0]
    crs = crs if crs is not None else first.crs
    if res is None:
        res = min(_pixel_size_in(f, crs) for f in frames)
    if not (res > 0 and math.isfinite(res)):
        raise InputError(f"--res {res}: must be a positive number of metres per pixel")
    pts = np.concatenate([frame_to_map(f, frame_edge_points(f), crs) for f in frames])
    minx, miny = pts.min(axis=0) - margin_m
    maxx, maxy = pts.max(axis=0) + margin_m
    ox, oy = first.transform.c, first.transform.f
    if first.transform.e > 0:  # a plain pixel frame (y grows down in map units too)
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
    # Tolerate round-off from reprojection: an edge 1e-9 px past a pixel boundary is on it.
    return int(math.floor(v + 1e-6))


def _ceil(v: float) -> int:
    return int(math.ceil(v - 1e-6))


def _pixel_size_in(frame: Frame, crs: CRS | None) -> float:
    if crs is None or frame.crs is None or _same_crs(crs, frame.crs):
        return frame.pixel_size
    cx, cy = (frame.width - 1) / 2, (frame.height - 1) / 2
    m = frame_to_map(frame, np.array([[cx, cy], [cx + 1, cy], [cx, cy + 1]]), crs)
    (ax, ay), (bx, by) = m[1] - m[0], m[2] - m[0]
    # one input pixel's area in map units (2D cross product), as a square's side
    return float(math.sqrt(abs(ax * by - ay * bx)))


def footprint(frame: Frame, grid: MosaicGrid) -> Footprint:
    """The frame's bounds in grid pixels (from its input georeferencing)."""
    m = frame_to_map(frame, frame_edge_points(frame), grid.crs)
    gx, gy = grid.map_to_pixel(m[:, 0], m[:, 1])
    return Footprint(float(gx.min() + 0.5), float(gy.min() + 0.5), float(gx.max() + 0.5), float(gy.max() + 0.5))


def overlap_pairs(footprints: Sequence[Footprint], margin_px: float, min_side_px: float = 16.0) -> list[Pair]:
    """Pairs whose footprints grown by ``margin_px`` (the georeferencing uncertainty) intersect,
    each with its overlap window (intersection of the grown footprints).

    Pairs whose window is thinner than ``min_side_px`` are dropped: too little to match.
    """
    pairs = []
    grown = [f.grown(margin_px) for f in footprints]
    for i in range(len(footprints)):
        for j in range(i + 1, len(footprints)):
            win = grown[i].intersection(grown[j])
            if win is None:
                continue
            if min(win.x1 - win.x0, win.y1 - win.y0) < min_side_px:
                continue
            pairs.append(Pair(i, j, win))
    return pairs


def isolated_frames(n_frames: int, pairs: Sequence[Pair]) -> list[int]:
    """Indices of frames that appear in no pair."""
    seen = {p.i for p in pairs} | {p.j for p in pairs}
    return [k for k in range(n_frames) if k not in seen]


def connected_groups(n_frames: int, edges: Sequence[tuple[int, int]]) -> list[list[int]]:
    """Connected components (lists of frame indices, largest first) of the graph ``edges``."""
    parent = list(range(n_frames))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in edges:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
    groups: dict[int, list[int]] = {}
    for k in range(n_frames):
        groups.setdefault(find(k), []).append(k)
    return sorted(groups.values(), key=lambda g: (-len(g), g[0]))
