"""Procedural lunar DEMs: the :class:`Dem` grid and :func:`generate_dem`, which chains the stages
fractal relief and massifs (:mod:`synth.relief`), basins and a crater population
(:mod:`synth.craters`) and regolith texture, configured by :mod:`synth.dem_config`.

Conventions (docs/conventions.md): heights are float32 metres, ``heights[row, col]`` with row 0 the
north edge; image points are ``(x, y)`` pixels with ``(0, 0)`` the centre of the top-left pixel;
all lengths are metres unless a name ends in ``_px``. Generation is deterministic by seed.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from dataclasses import dataclass

import numpy as np
from affine import Affine

from nacbase.errors import InputError
from synth.craters import sample_basins, sample_craters, stamp_crater, stamp_craters
from synth.dem_config import DemConfig, get_config
from synth.relief import add_massifs, fractal_relief

log = logging.getLogger(__name__)

# Ejecta reach of basins, in rim radii: shorter than a crater's, as their blankets are long
# degraded and a 2.5-radius blanket of a map-sized basin would cover the whole map.
_BASIN_EJECTA_EXTENT = 1.8


@dataclass
class Dem:
    """A DEM on a square-pixel grid.

    ``heights``: float32 (H, W) metres, row 0 = north edge. ``pixel_size``: metres per pixel.
    ``transform``: rasterio pixel-corner geotransform (None if not georeferenced). ``crs``: WKT.
    ``valid``: bool (H, W), True where heights are real data (None = all valid).
    """

    heights: np.ndarray
    pixel_size: float
    transform: Affine | None = None
    crs: str | None = None
    valid: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols)."""
        return self.heights.shape  # type: ignore[return-value]


@functools.lru_cache(maxsize=8)
def crs_wkt(crs: str) -> str:
    """WKT2 of a CRS given as an authority code ("IAU_2015:30135"), PROJ string or WKT."""
    import pyproj

    try:
        return pyproj.CRS.from_user_input(crs).to_wkt()
    except pyproj.exceptions.CRSError as exc:
        raise InputError(f"crs {crs!r}: not a known CRS ({exc})") from None


def _check_grid(shape, pixel_size) -> tuple[tuple[int, int], float]:
    try:
        ok = len(shape) == 2 and all(int(s) == s and s >= 1 for s in shape)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(f"DEM shape {shape!r}: need two positive integers (rows, cols)")
    if not (isinstance(pixel_size, (int, float)) and math.isfinite(pixel_size) and pixel_size > 0):
        raise InputError(f"DEM pixel size {pixel_size!r}: must be a positive number of metres")
    return (int(shape[0]), int(shape[1])), float(pixel_size)


def generate_dem(shape: tuple[int, int], pixel_size: float = 10.0, seed: int = 0,
                 config: DemConfig | str = "highlands", crs: str | None = "IAU_2015:30135",
                 centre: tuple[float, float] = (0.0, 0.0)) -> Dem:
    """Generate a procedural lunar DEM of ``shape`` (rows, cols) at ``pixel_size`` metres/pixel.

    Deterministic by ``seed`` (same seed, same bytes). Heights are float32 metres with zero
    mean. The transform puts the map centre at ``centre`` (map metres; default the CRS origin,
    i.e. the south pole for IAU_2015:30135), north up; ``crs`` is stored as WKT (None: no CRS).
    """
    cfg = get_config(config)
    shape, pixel_size = _check_grid(shape, pixel_size)
    wkt = crs_wkt(crs) if crs is not None else None
    seq = np.random.SeedSequence(int(seed))
    rng_relief, rng_massif, rng_basin, rng_crater = (np.random.default_rng(s) for s in seq.spawn(4))
    heights, texture = fractal_relief(shape, pixel_size, rng_relief, cfg)
    add_massifs(heights, pixel_size, rng_massif, cfg)
    basins = sample_basins(shape, pixel_size, rng_basin, cfg)
    basin_cfg = dataclasses.replace(cfg, ejecta_extent=_BASIN_EJECTA_EXTENT)
    for i in range(len(basins)):
        stamp_crater(heights, basins.x[i], basins.y[i], basins.diameter[i], pixel_size,
                     basins.degradation[i], basin_cfg)
    craters = sample_craters(shape, pixel_size, rng_crater, cfg)
    log.debug("stamping %d craters on a %s map", len(craters), shape)
    stamp_craters(heights, craters, pixel_size, cfg)
    # Short-wavelength roughness overprints everything, crater floors included.
    heights += texture
    del texture
    heights -= np.float32(heights.mean(dtype=np.float64))
    rows, cols = shape
    transform = Affine(pixel_size, 0.0, centre[0] - 0.5 * cols * pixel_size,
                       0.0, -pixel_size, centre[1] + 0.5 * rows * pixel_size)
    return Dem(heights=np.ascontiguousarray(heights, dtype=np.float32), pixel_size=pixel_size,
               transform=transform, crs=wkt)
