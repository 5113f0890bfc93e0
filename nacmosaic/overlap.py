"""Frame footprints in the mosaic grid and the graph of overlapping pairs.

Footprints are axis-aligned boxes in grid pixel-edge coordinates (:mod:`nacmosaic.grid`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from nacmosaic.frames import Frame
from nacmosaic.grid import MosaicGrid, frame_edge_points, frame_to_grid

#: a pair whose overlap window is thinner than this (grid pixels) has too little to match
MIN_OVERLAP_SIDE_PX = 16.0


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


def footprint(frame: Frame, grid: MosaicGrid) -> Footprint:
    """The frame's bounds in grid pixels (from its input georeferencing)."""
    g = frame_to_grid(frame, grid, frame_edge_points(frame))
    gx, gy = g[:, 0], g[:, 1]
    return Footprint(float(gx.min() + 0.5), float(gy.min() + 0.5), float(gx.max() + 0.5), float(gy.max() + 0.5))


def overlap_pairs(footprints: Sequence[Footprint], margin_px: float,
                  min_side_px: float = MIN_OVERLAP_SIDE_PX) -> list[Pair]:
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
