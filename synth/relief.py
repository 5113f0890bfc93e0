"""Base relief of a procedural lunar DEM: band-limited fractal heights (spectral synthesis) and
lobed massifs. Heights are float32 metres, ``heights[row, col]`` with row 0 the north edge.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft

from synth.dem_config import DemConfig

# Order of the low-pass taper near Nyquist, in powers of k^2: steep enough to keep the slopes
# of the shortest resolved wavelengths, smooth enough not to ring.
_NYQUIST_TAPER_POWER = 4
# Order of the smooth split between base relief and texture, in powers of k^2.
_TEXTURE_SPLIT_POWER = 2

# Massif height = slope * diameter times a factor in this range, so massifs of one size differ.
_MASSIF_HEIGHT_SPREAD = (0.6, 1.2)
# Massif centres, in fractions of the map: a little beyond the edges, so a flank may enter alone.
_MASSIF_CENTRE_RANGE = (-0.1, 1.1)
# Minor / major axis ratio of a massif's footprint.
_MASSIF_ASPECT_RANGE = (0.6, 1.0)
# Outline lobes: harmonics 2..6 of the polar angle, harmonic k with amplitude up to this / k.
_MASSIF_LOBE_HARMONICS = range(2, 7)
_MASSIF_LOBE_AMPLITUDE = 0.25
# Window half-size in massif radii: the longest lobes reach 1 + sum(0.25 / k) = 1.36 radii.
_MASSIF_REACH = 1.6
# Exponent of the dome profile (1 - rho^2)^p: a broad foot and steep flanks mid-way.
_MASSIF_PROFILE_EXPONENT = 1.5


def fractal_relief(shape: tuple[int, int], pixel_size: float, rng: np.random.Generator,
                   config: DemConfig) -> tuple[np.ndarray, np.ndarray]:
    """Band-limited isotropic fractal heights by spectral synthesis, split by wavelength.

    Returns ``(base, texture)``, float32 (H, W) metres, zero mean, whose sum is one fractal
    surface with RMS height difference ``relief_rms_m`` at baseline ``relief_scale_m``;
    ``texture`` holds the wavelengths shorter than ``texture_wavelength_px`` (a smooth split).
    The amplitude is physical (per unit area of the spectrum), so map size and pixel size change
    only which wavelengths are present, not their amplitude.
    """
    h, w = shape
    if config.relief_rms_m == 0:
        return np.zeros(shape, np.float32), np.zeros(shape, np.float32)
    noise = rng.standard_normal(shape, dtype=np.float32)
    spec = scipy.fft.rfft2(noise, workers=-1)
    ky = scipy.fft.fftfreq(h, d=pixel_size).astype(np.float32)[:, None]
    kx = scipy.fft.rfftfreq(w, d=pixel_size).astype(np.float32)[None, :]
    k2 = ky * ky + kx * kx
    spec *= _spectral_gain(k2, shape, pixel_size, config)
    k_split = 1.0 / (config.texture_wavelength_px * pixel_size)
    low = (1.0 / (1.0 + (k2 / (k_split * k_split)) ** _TEXTURE_SPLIT_POWER)).astype(np.float32)
    base = scipy.fft.irfft2(spec * low, s=shape, workers=-1).astype(np.float32)
    spec *= 1.0 - low
    texture = scipy.fft.irfft2(spec, s=shape, workers=-1).astype(np.float32)
    return base, texture


def _spectral_gain(k2: np.ndarray, shape: tuple[int, int], pixel_size: float,
                   config: DemConfig) -> np.ndarray:
    """Amplitude per Fourier coefficient of unit white noise (float32, the rfft2 layout, DC = 0)
    that gives the configured fractal PSD; ``k2`` is squared spatial frequency, cycles^2 / m^2."""
    h, w = shape
    hurst = config.hurst
    # fBm with PSD P(k) = C k^-(2H+2) has structure function
    # nu(L)^2 = 4 pi C (2 pi L)^(2H) I(H), I(H) = Gamma(1-H) / (2^(2H+1) H Gamma(1+H)).
    i_h = math.gamma(1.0 - hurst) / (2.0 ** (2.0 * hurst + 1.0) * hurst * math.gamma(1.0 + hurst))
    c = config.relief_rms_m ** 2 / (4.0 * math.pi * (2.0 * math.pi * config.relief_scale_m) ** (2.0 * hurst) * i_h)
    k0 = 1.0 / config.max_wavelength_m
    k_hi = 1.0 / (config.min_wavelength_px * pixel_size)
    psd = c * (k2 + k0 * k0) ** (-(hurst + 1.0))
    psd /= 1.0 + (k2 / (k_hi * k_hi)) ** _NYQUIST_TAPER_POWER  # smooth anti-alias taper near Nyquist
    # White noise of unit variance: var(ifft(F * f)) = mean(f^2), so f^2 = N P dkx dky.
    dk2 = 1.0 / (h * pixel_size * w * pixel_size)
    gain = np.sqrt(psd * (h * w * dk2)).astype(np.float32)
    gain[0, 0] = 0.0
    return gain


def add_massifs(heights: np.ndarray, pixel_size: float, rng: np.random.Generator,
                config: DemConfig) -> None:
    """Add ``config.massif_count`` irregular, lobed mountains in place (heights metres)."""
    h, w = heights.shape
    extent = min(h, w)
    for _ in range(config.massif_count):
        frac = rng.uniform(*config.massif_fraction)
        radius_px = 0.5 * frac * extent
        height = min(config.massif_slope * 2.0 * radius_px * pixel_size * rng.uniform(*_MASSIF_HEIGHT_SPREAD),
                     config.max_massif_height_m)
        cx, cy = rng.uniform(*_MASSIF_CENTRE_RANGE) * (w - 1), rng.uniform(*_MASSIF_CENTRE_RANGE) * (h - 1)
        aspect = rng.uniform(*_MASSIF_ASPECT_RANGE)
        theta0 = rng.uniform(0, 2 * math.pi)
        harmonics = [(k, rng.uniform(0, _MASSIF_LOBE_AMPLITUDE) / k, rng.uniform(0, 2 * math.pi))
                     for k in _MASSIF_LOBE_HARMONICS]
        reach = radius_px * _MASSIF_REACH
        r0, r1 = max(0, int(cy - reach)), min(h, int(cy + reach) + 1)
        c0, c1 = max(0, int(cx - reach)), min(w, int(cx + reach) + 1)
        if r0 >= r1 or c0 >= c1:
            continue
        profile = _massif_profile(r0, r1, c0, c1, (cx, cy), radius_px, aspect, theta0, harmonics)
        heights[r0:r1, c0:c1] += (height * profile).astype(np.float32)


def _massif_profile(r0: int, r1: int, c0: int, c1: int, centre: tuple[float, float], radius_px: float,
                    aspect: float, theta0: float, harmonics: list) -> np.ndarray:
    """Unit-height dome of one massif on the window rows r0:r1, cols c0:c1 (pixels)."""
    cx, cy = centre
    dy = np.arange(r0, r1, dtype=np.float32)[:, None] - np.float32(cy)
    dx = np.arange(c0, c1, dtype=np.float32)[None, :] - np.float32(cx)
    ct, st = math.cos(theta0), math.sin(theta0)
    u = dx * ct + dy * st
    v = (-dx * st + dy * ct) / aspect
    ang = np.arctan2(v, u)
    lobes = np.ones_like(ang)
    for k, amp, phase in harmonics:
        lobes += amp * np.cos(k * ang + phase)
    rho = np.sqrt(u * u + v * v) / (radius_px * lobes)
    # Smooth dome with a broad foot: steep flanks mid-way, like south-polar massifs.
    return np.clip(1.0 - rho * rho, 0.0, None) ** _MASSIF_PROFILE_EXPONENT
