"""NAC-like pushbroom strips with a time-varying pointing error: :func:`write_strip`.

A strip is ``width`` samples by ``lines`` lines at ``pixel_size`` metres, north up on the global
grid of a :class:`synth.dem_tiles.TiledDem` (map CRS ``crs``, default IAU_2015:30135 south polar
stereographic). Its **nominal** georeferencing (the GeoTIFF's transform) puts the top-left
corner at map ``(offset_x_m, -offset_y_m)``; it does not know the pointing error
(:mod:`synth.pointing`): image point ``(x, y)`` (pixels, pixel-centre origin) truly shows the
ground the nominal transform puts at ``(x + dx[y], y + dy[y])``. Strips of a set share the DEM
(``dem_seed``, ``preset``, ``pixel_size``) and differ in offset (LE/RE pairs, neighbouring
orbits), sun and error seed, so the same ground appears in several of them.

The strip is rendered in blocks of ``block_lines`` lines: each block renders the DEM window its
lines truly see (grown by a margin for bounce light and by ``shadow_reach_px`` towards the sun,
so shadows cast from up to that far away fall in), resamples it (bicubic) at the true positions
of its pixels, adds sensor noise and writes one window of a tiled GeoTIFF. Neither the DEM nor
the image is ever whole in memory. The exposure is fixed for the DEM and sun (the default
exposure of a reference window at the grid origin), so strips of a set are comparable.

Truth files beside the image (``STRIP.truth.json`` and ``STRIP.truth.npy``) are described in
:mod:`synth.strip_truth`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import rasterio
from affine import Affine

from nacbase.atomic import atomic_output, check_output_path
from nacbase.errors import ParameterError
from nacbase.progress import track
from synth.dem_tiles import TiledDem
from synth.pointing import PointingError, PointingErrorConfig, pointing_error
from synth.render import Sun, default_exposure, quantise, render_ortho

#: NAC line length, samples (full resolution) and lines of the longest frames.
NAC_WIDTH = 5064
NAC_MAX_LINES = 52224
#: Bits per pixel that the strip may be written with (8 -> uint8, 12 -> uint16 holding 0-4095).
BITS = (8, 12)
# Pixels around a block's true footprint: bounce light's blur (3 x 8 px sigma), the bicubic
# kernel (2 px) and surface normals (1 px).
_RENDER_PAD_PX = 28
# Side of the reference window whose default exposure every strip of a DEM and sun shares.
_EXPOSURE_WINDOW_PX = 1024
# GeoTIFF block side, pixels.
_TIFF_BLOCK_PX = 512
# Noise of block b draws from seed + this + b, a stream apart from the pointing error's.
_NOISE_SEED_OFFSET = 7919


@dataclass(frozen=True)
class StripConfig:
    """One strip. Sizes in pixels, lengths in metres, angles in degrees (sun azimuth clockwise
    from map north = image up). ``bits``: 8 or 12; ``noise_std``: read noise, fraction of full
    scale; ``bounce``: terrain-bounce fraction; ``exposure``: radiance mapped to full scale (None:
    the DEM's reference exposure under this sun)."""

    width: int = NAC_WIDTH
    lines: int = NAC_MAX_LINES
    pixel_size: float = 0.5
    offset_x_m: float = 0.0
    offset_y_m: float = 0.0
    sun_azimuth_deg: float = 0.0
    sun_elevation_deg: float = 3.0
    bits: int = 12
    noise_std: float = 0.005
    bounce: float = 0.05
    photometry: str = "lunar_lambert"
    dem_seed: int = 0
    preset: str = "nac"
    crs: str = "IAU_2015:30135"
    error: PointingErrorConfig = field(default_factory=PointingErrorConfig)
    block_lines: int = 1024
    shadow_reach_px: int = 1024
    exposure: float | None = None

    def __post_init__(self) -> None:
        for name in ("width", "lines", "block_lines"):
            v = getattr(self, name)
            if int(v) != v or v < 2:
                raise ParameterError(name, f"must be an integer >= 2 (got {v!r})")
        if int(self.shadow_reach_px) != self.shadow_reach_px or self.shadow_reach_px < 0:
            raise ParameterError("shadow_reach_px", f"must be an integer >= 0 (got {self.shadow_reach_px!r})")
        if self.bits not in BITS:
            raise ParameterError("bits", f"must be 8 or 12 (got {self.bits!r})")
        for name in ("offset_x_m", "offset_y_m"):
            if not math.isfinite(getattr(self, name)):
                raise ParameterError(name, "must be a finite number of metres")
        Sun(self.sun_azimuth_deg, self.sun_elevation_deg)  # validates the sun

    @property
    def sun(self) -> Sun:
        return Sun(self.sun_azimuth_deg, self.sun_elevation_deg)

    @property
    def dem(self) -> TiledDem:
        return TiledDem(seed=self.dem_seed, pixel_size=self.pixel_size, preset=self.preset)

    @property
    def nominal_transform(self) -> Affine:
        """Pixel-corner geotransform written to the GeoTIFF (it does not know the error)."""
        return Affine(self.pixel_size, 0.0, self.offset_x_m, 0.0, -self.pixel_size, -self.offset_y_m)

    @property
    def grid_offset_px(self) -> tuple[float, float]:
        """Nominal image point (0, 0) on the DEM's global grid, (col, row) pixel centres."""
        return self.offset_x_m / self.pixel_size, self.offset_y_m / self.pixel_size


def reference_exposure(config: StripConfig) -> float:
    """Exposure shared by all strips of one DEM and sun: :func:`synth.render.default_exposure` of
    the DEM window of :data:`_EXPOSURE_WINDOW_PX` pixels at the grid origin."""
    n = _EXPOSURE_WINDOW_PX
    heights = config.dem.heights(0, 0, n, n)
    return default_exposure(heights, config.pixel_size, config.sun, config.photometry)


def _window_for(config: StripConfig, u: np.ndarray, v: np.ndarray) -> tuple[int, int, int, int]:
    """DEM window ``(row0, col0, rows, cols)`` to render for true grid points ``u`` (cols) and
    ``v`` (rows): their bounds, the render pad, and the shadow reach towards the sun."""
    c0 = math.floor(float(u.min())) - _RENDER_PAD_PX
    c1 = math.ceil(float(u.max())) + _RENDER_PAD_PX + 1
    r0 = math.floor(float(v.min())) - _RENDER_PAD_PX
    r1 = math.ceil(float(v.max())) + _RENDER_PAD_PX + 1
    az = math.radians(config.sun_azimuth_deg)
    sx, sy = math.sin(az), -math.cos(az)  # towards the sun, image axes
    reach = config.shadow_reach_px
    c1 += math.ceil(reach * max(sx, 0.0))
    c0 -= math.ceil(reach * max(-sx, 0.0))
    r1 += math.ceil(reach * max(sy, 0.0))
    r0 -= math.ceil(reach * max(-sy, 0.0))
    return r0, c0, r1 - r0, c1 - c0


def render_lines(config: StripConfig, error: np.ndarray, y0: int, y1: int, exposure: float) -> np.ndarray:
    """Radiance of image lines ``y0 .. y1 - 1`` at their true positions, float32 (y1 - y0, width)
    relative I/F (before noise and quantisation). ``error``: (lines, 2) pixels, see module doc."""
    gx, gy = config.grid_offset_px
    ys = np.arange(y0, y1)
    u = np.arange(config.width)[None, :] + gx + error[y0:y1, 0][:, None]
    v = np.broadcast_to((ys + gy + error[y0:y1, 1])[:, None], u.shape)
    r0, c0, rows, cols = _window_for(config, u, v)
    heights = config.dem.heights(r0, c0, rows, cols)
    render = render_ortho(heights, config.pixel_size, config.sun, photometry=config.photometry,
                          bounce=config.bounce, exposure=exposure)
    map_x = (u - c0).astype(np.float32)
    map_y = (v - r0).astype(np.float32)
    return cv2.remap(render.radiance, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)


def to_counts(radiance: np.ndarray, exposure: float, config: StripConfig, seed: int | None) -> np.ndarray:
    """Sensor model of :func:`synth.render.quantise` at ``config.bits`` (12 bits: uint16 0-4095)."""
    if config.bits == 8:
        return quantise(radiance, exposure, noise_std=config.noise_std, dtype="uint8", seed=seed)
    full = quantise(radiance, exposure, noise_std=config.noise_std, dtype="uint16", seed=seed)
    return ((full.astype(np.uint32) * 4095 + 32767) // 65535).astype(np.uint16)


def write_strip(out: str | Path, config: StripConfig = StripConfig(), overwrite: bool = False) -> dict:
    """Render the strip into ``out`` (tiled GeoTIFF) and its truth beside it
    (:func:`synth.strip_truth.truth_paths`); returns the truth dictionary."""
    from synth.strip_truth import truth_paths, write_truth

    out = Path(out)
    json_path, npy_path = truth_paths(out)
    for p in (out, json_path, npy_path):
        check_output_path(p, overwrite=overwrite)
    err = pointing_error(config.lines, config.error)
    exposure = config.exposure if config.exposure is not None else reference_exposure(config)
    _write_image(out, config, err, exposure)
    return write_truth(out, config, err, exposure)


def _write_image(out: Path, config: StripConfig, err: PointingError, exposure: float) -> None:
    from synth.dem import crs_wkt

    dtype = "uint8" if config.bits == 8 else "uint16"
    block = _TIFF_BLOCK_PX if config.width >= _TIFF_BLOCK_PX and config.lines >= _TIFF_BLOCK_PX else 16
    profile = dict(driver="GTiff", width=config.width, height=config.lines, count=1, dtype=dtype,
                   crs=crs_wkt(config.crs), transform=config.nominal_transform, tiled=True,
                   blockxsize=block, blockysize=block, compress="deflate", predictor=2, BIGTIFF="IF_SAFER")
    total = err.total
    starts = list(range(0, config.lines, config.block_lines))
    with atomic_output(out) as tmp:
        with rasterio.open(tmp, "w", **profile) as ds:
            for b, y0 in track(list(enumerate(starts)), "strip blocks", len(starts)):
                y1 = min(y0 + config.block_lines, config.lines)
                radiance = render_lines(config, total, y0, y1, exposure)
                counts = to_counts(radiance, exposure, config, config.error.seed + _NOISE_SEED_OFFSET + b)
                ds.write(counts, 1, window=rasterio.windows.Window(0, y0, config.width, y1 - y0))
            # PDS convention (docs/conventions.md): SUB_SOLAR_AZIMUTH from the image's right edge.
            ds.update_tags(INCIDENCE_ANGLE=f"{90.0 - config.sun_elevation_deg:.3f}",
                           SUB_SOLAR_AZIMUTH=f"{(config.sun_azimuth_deg - 90.0) % 360.0:.3f}",
                           BITS_PER_PIXEL=str(config.bits))
