"""An unbounded procedural DEM, generated window by window without seams: :class:`TiledDem`.

Any window of the global grid can be asked for, in any order, and the same pixel always gets
the same height (to float32 round-off), so a strip can be rendered block by block without ever
holding the whole DEM, and several strips at different offsets see the same ground.

Conventions (docs/conventions.md): heights are float32 metres, ``heights[row, col]`` with row 0
the north edge; global grid pixel ``(col, row)`` has its centre at map
``((col + 0.5) * pixel_size, -(row + 0.5) * pixel_size)`` (the grid's (0, 0) corner is the map
origin, north up); rows and cols may be negative.

How it stays seamless:
- Fractal relief (the preset's spectrum, :func:`synth.relief.fractal_relief`) is a sum of
  independent tiles of ``2 T`` pixels laid every ``T`` pixels, each seeded by the global seed and
  its tile index and weighted by ``sin`` windows whose squares sum to one, so the variance (and
  the spectrum, smoothed by the window) is that of the preset everywhere. Wavelengths longer
  than ``T`` pixels come from a second such level on a grid ``coarse_factor`` times coarser,
  interpolated (bicubic) onto the fine grid.
- Craters (:mod:`synth.tiled_craters`) are drawn per cell of a global grid from the preset's
  size-frequency distribution, seeded by cell, and stamped largest first onto the window grown
  by a margin; a small crater's pre-impact level comes from the surface within the margin, a
  large one's from the crater's own neighbourhood alone, so no pixel depends on the window.
The preset's massifs and basins (sized as a fraction of a finite map) have no meaning on an
unbounded map and are left out; the largest craters of the preset give the large features.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from affine import Affine

from nacbase.errors import ParameterError
from synth.dem_config import DemConfig, get_config
from synth.relief import fractal_relief

# Seed-sequence tags that keep the random streams of the levels and of the craters apart.
FINE_TAG, COARSE_TAG, CRATER_TAG = 1, 2, 3
# Added to tile and cell indices before seeding (seed sequences take non-negative integers).
INDEX_OFFSET = 1 << 40
# Coarse tiles kept in memory (each 2T x 2T float32): a strip's block reuses the same few.
_COARSE_CACHE_TILES = 256


@dataclass(frozen=True)
class TiledDem:
    """Unbounded procedural DEM of preset ``preset`` at ``pixel_size`` metres per pixel, seeded by
    ``seed``. ``tile_px``: fine fractal tile stride ``T`` (pixels; wavelengths above it come from
    the coarse level), ``coarse_factor``: coarse grid spacing in fine pixels, ``margin_px``: extra
    surface computed around a window; the crater octaves whose chain of dependencies it holds
    (:func:`synth.tiled_craters.small_octaves`) take their pre-impact level from the surface as
    it is, larger ones from a plane of the coarse relief and the craters larger than them.
    """

    seed: int = 0
    pixel_size: float = 0.5
    preset: str = "nac"
    tile_px: int = 256
    coarse_factor: int = 16
    margin_px: int = 256

    def __post_init__(self) -> None:
        if not (isinstance(self.pixel_size, (int, float)) and math.isfinite(self.pixel_size) and self.pixel_size > 0):
            raise ParameterError("pixel_size", f"must be a positive number of metres (got {self.pixel_size!r})")
        for name in ("tile_px", "coarse_factor", "margin_px"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ParameterError(name, f"must be a positive integer (got {getattr(self, name)!r})")
        get_config(self.preset)

    @property
    def config(self) -> DemConfig:
        return get_config(self.preset)

    @property
    def transform(self) -> Affine:
        """Pixel-corner geotransform of the global grid (its (0, 0) corner at the map origin)."""
        return Affine(self.pixel_size, 0.0, 0.0, 0.0, -self.pixel_size, 0.0)

    def heights(self, row0: int, col0: int, rows: int, cols: int) -> np.ndarray:
        """Heights of the window ``rows x cols`` whose top-left pixel is global ``(col0, row0)``,
        float32 (rows, cols) metres."""
        from synth.tiled_craters import stamp_window

        m = self.margin_px
        ext, texture = self.relief(row0 - m, col0 - m, rows + 2 * m, cols + 2 * m)
        # Small craters read the surface up to the margin away; only the inner window is final.
        stamp_window(self, ext, (row0 - m, col0 - m))
        heights = ext[m:m + rows, m:m + cols] + texture[m:m + rows, m:m + cols]
        return np.ascontiguousarray(heights, dtype=np.float32)

    def relief(self, row0: int, col0: int, rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
        """Fractal relief of a window before craters: ``(base, texture)``, float32 (rows, cols)
        metres; ``base`` holds both levels, ``texture`` the short wavelengths added after craters."""
        base, texture = _level_window(self, FINE_TAG, row0, col0, rows, cols)
        base += self.coarse_relief(row0, col0, rows, cols)
        return base, texture

    def coarse_relief(self, row0: int, col0: int, rows: int, cols: int) -> np.ndarray:
        """The coarse level's relief interpolated (bicubic) onto fine pixels of a window, float32
        metres. Coarse sample ``(i, j)`` sits at fine pixel centre ``(j F, i F)``."""
        f = self.coarse_factor
        ci0 = math.floor(row0 / f) - 2
        cj0 = math.floor(col0 / f) - 2
        ci1 = math.floor((row0 + rows - 1) / f) + 3
        cj1 = math.floor((col0 + cols - 1) / f) + 3
        grid = _coarse_window(self, ci0, cj0, ci1 - ci0, cj1 - cj0)
        # F divides the fine offsets exactly, so remap's 1/32-pixel coordinate tables are exact
        # for F in 1, 2, 4, 8, 16, 32 and the value at a pixel does not depend on the window.
        xs = ((np.arange(cols) + col0) / f - cj0).astype(np.float32)
        ys = ((np.arange(rows) + row0) / f - ci0).astype(np.float32)
        map_x = np.broadcast_to(xs[None, :], (rows, cols)).copy()
        map_y = np.broadcast_to(ys[:, None], (rows, cols)).copy()
        return cv2.remap(grid, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)

    def coarse_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Coarse relief at global fine image points ``(x, y)`` (pixels, pixel-centre origin),
        bilinear between coarse samples, float64 metres. Depends on the points only."""
        f = self.coarse_factor
        gx, gy = np.asarray(x, np.float64) / f, np.asarray(y, np.float64) / f
        j0, i0 = int(math.floor(gx.min())), int(math.floor(gy.min()))
        j1, i1 = int(math.floor(gx.max())) + 2, int(math.floor(gy.max())) + 2
        grid = _coarse_window(self, i0, j0, i1 - i0, j1 - j0).astype(np.float64)
        jj, ii = np.floor(gx).astype(np.int64), np.floor(gy).astype(np.int64)
        fx, fy = gx - jj, gy - ii
        jj -= j0
        ii -= i0
        top = grid[ii, jj] * (1 - fx) + grid[ii, jj + 1] * fx
        bottom = grid[ii + 1, jj] * (1 - fx) + grid[ii + 1, jj + 1] * fx
        return top * (1 - fy) + bottom * fy


def crossover_m(dem: TiledDem) -> float:
    """Wavelength (metres) where the fine level hands over to the coarse one: the tile stride."""
    return dem.tile_px * dem.pixel_size


def _level_config(dem: TiledDem, tag: int) -> tuple[DemConfig, float]:
    """The preset's spectrum for one level and that level's pixel size (metres): the fine level
    flattens above the crossover wavelength, the coarse level tapers below it."""
    cfg = dem.config
    if tag == FINE_TAG:
        return dataclasses.replace(cfg, max_wavelength_m=crossover_m(dem)), dem.pixel_size
    coarse_ps = dem.pixel_size * dem.coarse_factor
    # The coarse grid carries everything longer than the crossover; its own short-wavelength
    # split is meaningless there, so push it below the grid's Nyquist limit.
    return dataclasses.replace(cfg, min_wavelength_px=crossover_m(dem) / coarse_ps,
                               texture_wavelength_px=1.0), coarse_ps


def _window_weight(t: int) -> np.ndarray:
    """sin window over 2T samples: w(u)^2 + w(u + T)^2 = 1, so overlapping tiles keep variance."""
    return np.sin(math.pi * (np.arange(2 * t) + 0.5) / (2 * t)).astype(np.float32)


@functools.lru_cache(maxsize=_COARSE_CACHE_TILES)
def _tile(dem: TiledDem, tag: int, ti: int, tj: int) -> tuple[np.ndarray, np.ndarray]:
    """Weighted fractal tile ``(ti, tj)`` of a level: ``(base, texture)`` float32 (2T, 2T)
    covering level-grid rows ``ti T .. ti T + 2T`` and the same for columns."""
    t = dem.tile_px
    cfg, ps = _level_config(dem, tag)
    seq = np.random.SeedSequence([int(dem.seed), tag, ti + INDEX_OFFSET, tj + INDEX_OFFSET])
    base, texture = fractal_relief((2 * t, 2 * t), ps, np.random.default_rng(seq), cfg)
    w = _window_weight(t)
    weight = w[:, None] * w[None, :]
    return base * weight, texture * weight


def _level_window(dem: TiledDem, tag: int, row0: int, col0: int, rows: int,
                  cols: int) -> tuple[np.ndarray, np.ndarray]:
    """Sum of a level's weighted tiles over a window of its grid: ``(base, texture)`` float32."""
    t = dem.tile_px
    base = np.zeros((rows, cols), np.float32)
    texture = np.zeros((rows, cols), np.float32)
    for ti in range(math.floor(row0 / t) - 1, math.floor((row0 + rows - 1) / t) + 1):
        for tj in range(math.floor(col0 / t) - 1, math.floor((col0 + cols - 1) / t) + 1):
            tb, tt = (_tile(dem, tag, ti, tj) if tag == COARSE_TAG else _tile.__wrapped__(dem, tag, ti, tj))
            r0, c0 = ti * t - row0, tj * t - col0
            ra, rb = max(r0, 0), min(r0 + 2 * t, rows)
            ca, cb = max(c0, 0), min(c0 + 2 * t, cols)
            if ra >= rb or ca >= cb:
                continue
            base[ra:rb, ca:cb] += tb[ra - r0:rb - r0, ca - c0:cb - c0]
            texture[ra:rb, ca:cb] += tt[ra - r0:rb - r0, ca - c0:cb - c0]
    return base, texture


def _coarse_window(dem: TiledDem, i0: int, j0: int, rows: int, cols: int) -> np.ndarray:
    """Coarse-level relief (base + texture) on coarse samples ``i0.., j0..``, float32."""
    base, texture = _level_window(dem, COARSE_TAG, i0, j0, rows, cols)
    return base + texture
