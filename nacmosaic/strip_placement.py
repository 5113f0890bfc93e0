"""A frame placed without map georeferencing: a pushbroom strip's pixels mapped line by line into
a map CRS, and back.

:class:`StripPlacement` holds the strip's forward mapping sampled on a node lattice (node rows
every :data:`NODE_LINES` lines, :data:`NODE_SAMPLES` nodes across): frame pixel -> map metres is
the bilinear interpolation of the lattice, map metres -> frame pixel its Newton inverse. A long
strip bends in any map projection (its ground track is a great circle), so no single homography
describes it; the lattice follows the bend while each cell stays nearly affine.

Conventions (docs/conventions.md): frame points are (x, y) pixel-centre coordinates, (0, 0) the
centre of the top-left pixel, x = sample, y = line; map coordinates are metres in ``crs``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from affine import Affine
from rasterio.crs import CRS

#: lines between node rows: the strip's bend over 64 lines (under 100 m of ground) is far below
#: 1e-3 px in any lunar map projection
NODE_LINES = 64
#: nodes across the strip: the cross-track direction is one great-circle arc of a few km
NODE_SAMPLES = 9
#: Newton steps of the inverse; each cell is nearly affine, so it converges in two or three
NEWTON_STEPS = 6
#: ...and stops early once every point moved less than this (node-index units)
NEWTON_TOLERANCE = 1e-9


@dataclass(frozen=True, eq=False)
class StripPlacement:
    """Frame pixel <-> map metres for a frame ``width`` x ``height`` pixels placed in ``crs``.

    ``node_x`` (M,), ``node_y`` (K,): frame pixel-centre coordinates of the lattice columns and
    rows (increasing); ``node_map`` (K, M, 2): map metres (x, y) of each node. ``source``: where
    the placement comes from (e.g. ``index footprint``); ``error_m``: its expected error and
    ``margin_m`` the search margin registration must cover, both metres. After re-seating on
    registered pairs (:mod:`nacmosaic.index_reseat`): ``reseat_grid_px``, the 3x3 grid-pixel move
    applied, and ``index_prior``, the placement before it.
    """

    crs: CRS
    width: int
    height: int
    node_x: np.ndarray
    node_y: np.ndarray
    node_map: np.ndarray
    source: str = "index footprint"
    error_m: float = 0.0
    margin_m: float = 0.0
    reseat_grid_px: np.ndarray | None = None
    index_prior: "StripPlacement | None" = None

    @classmethod
    def from_function(cls, crs: CRS, width: int, height: int,
                      forward: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
                      **kw) -> "StripPlacement":
        """Sample ``forward(x, y) -> (map_x, map_y)`` (frame pixel centres -> metres, arrays) on
        the lattice spanning the frame's outer pixel edges."""
        ky = max(2, int(math.ceil(height / NODE_LINES)) + 1)
        node_x = np.linspace(-0.5, width - 0.5, NODE_SAMPLES)
        node_y = np.linspace(-0.5, height - 0.5, ky)
        gx, gy = np.meshgrid(node_x, node_y)
        mx, my = forward(gx, gy)
        return cls(crs, width, height, node_x, node_y, np.stack([mx, my], axis=-1), **kw)

    # -- frame pixel -> map

    def pixel_to_map(self, points_xy: np.ndarray) -> np.ndarray:
        """Frame pixel-centre points (N, 2) -> map metres (N, 2); outside the frame the edge cells
        extend linearly."""
        pts = np.asarray(points_xy, np.float64).reshape(-1, 2)
        u, v = self._node_index(pts[:, 0], pts[:, 1])
        m, _, _ = self._bilinear(u, v)
        return m

    def affine(self) -> Affine:
        """The least-squares Affine (pixel corners -> metres) of the lattice: the frame's nominal
        transform, for pixel size and reports."""
        gx, gy = np.meshgrid(self.node_x, self.node_y)
        a = np.stack([gx.ravel() + 0.5, gy.ravel() + 0.5, np.ones(gx.size)], axis=1)
        sol, *_ = np.linalg.lstsq(a, self.node_map.reshape(-1, 2), rcond=None)
        return Affine(sol[0, 0], sol[1, 0], sol[2, 0], sol[0, 1], sol[1, 1], sol[2, 1])

    # -- map -> frame pixel

    def map_to_pixel(self, map_x: np.ndarray, map_y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map metres (arrays of any one shape) -> frame pixel-centre coordinates (x, y); non-finite
        input gives NaN."""
        mx, my = np.broadcast_arrays(np.asarray(map_x, np.float64), np.asarray(map_y, np.float64))
        shape = mx.shape
        target = np.stack([mx.ravel(), my.ravel()], axis=1)
        ok = np.all(np.isfinite(target), axis=1)
        x, y = np.full(len(target), np.nan), np.full(len(target), np.nan)
        if ok.any():
            x[ok], y[ok] = self._invert(target[ok])
        return x.reshape(shape), y.reshape(shape)

    def _invert(self, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        inv = ~self.affine()  # start from the nominal affine, then Newton on the lattice
        px = inv.a * target[:, 0] + inv.b * target[:, 1] + inv.c - 0.5
        py = inv.d * target[:, 0] + inv.e * target[:, 1] + inv.f - 0.5
        u, v = self._node_index(px, py)
        for _ in range(NEWTON_STEPS):
            m, du, dv = self._bilinear(u, v)
            r = m - target
            det = du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0]
            det = np.where(np.abs(det) > 0, det, np.nan)
            step_u = (r[:, 0] * dv[:, 1] - r[:, 1] * dv[:, 0]) / det
            step_v = (du[:, 0] * r[:, 1] - du[:, 1] * r[:, 0]) / det
            u, v = u - step_u, v - step_v
            if not np.nanmax(np.abs(np.concatenate([step_u, step_v])), initial=0.0) > NEWTON_TOLERANCE:
                break
        return self._pixel_of(u, v)

    # -- lattice arithmetic (node-index coordinates: u along node_x, v along node_y)

    def _node_index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sx = (self.node_x[-1] - self.node_x[0]) / (len(self.node_x) - 1)
        sy = (self.node_y[-1] - self.node_y[0]) / (len(self.node_y) - 1)
        return (x - self.node_x[0]) / sx, (y - self.node_y[0]) / sy

    def _pixel_of(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sx = (self.node_x[-1] - self.node_x[0]) / (len(self.node_x) - 1)
        sy = (self.node_y[-1] - self.node_y[0]) / (len(self.node_y) - 1)
        return self.node_x[0] + u * sx, self.node_y[0] + v * sy

    def _bilinear(self, u: np.ndarray, v: np.ndarray):
        """Map metres at node-index points (u, v) and the derivatives d/du, d/dv, each (N, 2)."""
        m_cols, k_rows = len(self.node_x), len(self.node_y)
        j = np.clip(np.floor(np.nan_to_num(u)), 0, m_cols - 2).astype(int)
        i = np.clip(np.floor(np.nan_to_num(v)), 0, k_rows - 2).astype(int)
        fu, fv = (u - j)[:, None], (v - i)[:, None]
        p00, p01 = self.node_map[i, j], self.node_map[i, j + 1]
        p10, p11 = self.node_map[i + 1, j], self.node_map[i + 1, j + 1]
        m = (1 - fu) * (1 - fv) * p00 + fu * (1 - fv) * p01 + (1 - fu) * fv * p10 + fu * fv * p11
        du = (1 - fv) * (p01 - p00) + fv * (p11 - p10)
        dv = (1 - fu) * (p10 - p00) + fu * (p11 - p01)
        return m, du, dv
