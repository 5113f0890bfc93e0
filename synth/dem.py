"""Procedural lunar DEMs: band-limited fractal relief, massifs and basins, and a crater population
drawn from a power-law size-frequency distribution with simple/complex morphology and degradation.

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
import scipy.fft
from affine import Affine
from scipy.ndimage import gaussian_filter1d

from nacbase.errors import InputError
from nacbase.progress import track

log = logging.getLogger(__name__)

# Radial profile tables: samples over r / R in [0, ejecta_extent].
_TABLE_SAMPLES = 512
# Craters up to this diameter (pixels) are stamped in vectorised batches, larger ones one by one.
_BULK_MAX_DIAMETER_PX = 24.0
# Number of degradation classes shared by batched craters.
_BULK_LEVELS = 8
# Elements per vectorised batch (bounds temporary memory to a few hundred MB).
_BULK_CHUNK_ELEMENTS = 4_000_000


@dataclass(frozen=True)
class DemConfig:
    """Parameters of a procedural lunar DEM. Lengths in metres unless the name ends in ``_px``.

    Base relief: isotropic fractal (power spectral density ~ k^-(2H+2), H = ``hurst``) whose RMS
    height difference between points ``relief_scale_m`` apart is ``relief_rms_m`` (for an unbounded
    surface; a finite map lacks the longest wavelengths, so it shows somewhat less); the spectrum
    is flat beyond ``max_wavelength_m`` and tapered below ``min_wavelength_px`` (band-limited).
    Wavelengths under ``texture_wavelength_px`` are added after the craters (regolith roughness).

    Craters: cumulative density N(>D) = ``crater_density`` * (D / 1 km)^-``sfd_slope`` per km^2,
    for ``min_crater_px`` * pixel size <= D <= ``max_crater_diameter_m`` (and at most
    ``max_crater_fraction`` of the map extent). Simple craters have rim-to-floor depth
    ``simple_depth_ratio`` * D and rim height ``rim_height_ratio`` * D; craters wider than
    ``complex_transition_m`` get flat floors, terraces and central peaks (Pike 1977 scalings).
    Each crater gets a degradation in ``degradation_range`` (0 fresh, 1 nearly erased); among
    large craters the older (stamped earlier) are the more degraded.
    """

    relief_rms_m: float = 60.0
    relief_scale_m: float = 1000.0
    hurst: float = 0.9
    max_wavelength_m: float = 20000.0
    min_wavelength_px: float = 2.5
    texture_wavelength_px: float = 12.0
    crater_density: float = 0.1
    sfd_slope: float = 2.0
    min_crater_px: float = 3.0
    max_crater_diameter_m: float = 20000.0
    max_crater_fraction: float = 0.5
    simple_depth_ratio: float = 0.2
    rim_height_ratio: float = 0.04
    ejecta_extent: float = 2.5
    complex_transition_m: float = 15000.0
    degradation_range: tuple[float, float] = (0.0, 0.9)
    basin_count: int = 2
    basin_fraction: tuple[float, float] = (0.25, 0.6)
    basin_degradation: tuple[float, float] = (0.4, 0.8)
    massif_count: int = 2
    massif_fraction: tuple[float, float] = (0.15, 0.4)
    massif_slope: float = 0.12
    max_massif_height_m: float = 3000.0

    def __post_init__(self) -> None:
        if not 0.0 < self.hurst < 1.0:
            raise InputError(f"DemConfig.hurst: must be in (0, 1), got {self.hurst!r}")
        positive = ("relief_scale_m", "texture_wavelength_px", "max_wavelength_m", "min_wavelength_px",
                    "sfd_slope", "min_crater_px", "max_crater_diameter_m", "max_crater_fraction",
                    "simple_depth_ratio", "complex_transition_m", "massif_slope")
        for name in positive:
            if not getattr(self, name) > 0:
                raise InputError(f"DemConfig.{name}: must be > 0, got {getattr(self, name)!r}")
        for name in ("relief_rms_m", "crater_density", "rim_height_ratio",
                     "max_massif_height_m", "basin_count", "massif_count"):
            if getattr(self, name) < 0:
                raise InputError(f"DemConfig.{name}: must be >= 0, got {getattr(self, name)!r}")
        if self.ejecta_extent <= 1.0:
            raise InputError(f"DemConfig.ejecta_extent: must be > 1 crater radius, got {self.ejecta_extent}")
        for name in ("degradation_range", "basin_degradation"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi <= 1.0:
                raise InputError(f"DemConfig.{name}: need 0 <= low <= high <= 1, got {(lo, hi)}")
        for name in ("basin_fraction", "massif_fraction"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi:
                raise InputError(f"DemConfig.{name}: need 0 < low <= high, got {(lo, hi)}")


PRESETS: dict[str, DemConfig] = {
    # South-polar highlands: rough, saturated with craters, large massifs and degraded basins.
    "highlands": DemConfig(),
    # Mare: low relief, fewer craters, no massifs, one ghost basin.
    "mare": DemConfig(relief_rms_m=15.0, hurst=0.75, crater_density=0.03,
                      degradation_range=(0.2, 1.0), basin_count=1,
                      basin_degradation=(0.75, 0.95), massif_count=0, max_crater_diameter_m=10000.0),
    # NAC scale (1-2 m/px): metre-to-decametre craters in equilibrium, one massif flank and basin.
    "nac": DemConfig(relief_rms_m=40.0, crater_density=0.1, sfd_slope=2.0, min_crater_px=3.0,
                     max_crater_diameter_m=3000.0, degradation_range=(0.0, 0.95),
                     basin_count=1, massif_count=1, massif_fraction=(0.3, 0.6), massif_slope=0.1),
}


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


@dataclass(frozen=True)
class Craters:
    """A crater catalogue. ``x``, ``y``: centres as image points (pixels, pixel-centre origin;
    may lie outside the map when their ejecta reaches it); ``diameter``: rim diameter, metres;
    ``degradation``: 0 (fresh) to 1. Arrays are in stamping (time) order, oldest first.
    """

    x: np.ndarray
    y: np.ndarray
    diameter: np.ndarray
    degradation: np.ndarray

    def __len__(self) -> int:
        return int(self.diameter.size)

    def inside(self, shape: tuple[int, int]) -> np.ndarray:
        """Bool mask of craters whose centre lies on the map of ``shape`` (rows, cols)."""
        h, w = shape
        return (self.x >= -0.5) & (self.x < w - 0.5) & (self.y >= -0.5) & (self.y < h - 0.5)


def get_config(config: DemConfig | str) -> DemConfig:
    """Resolve a preset name or pass a :class:`DemConfig` through."""
    if isinstance(config, DemConfig):
        return config
    if isinstance(config, str) and config in PRESETS:
        return PRESETS[config]
    raise InputError(f"DEM preset {config!r}: unknown (choose from {', '.join(sorted(PRESETS))})")


@functools.lru_cache(maxsize=8)
def crs_wkt(crs: str) -> str:
    """WKT2 of a CRS given as an authority code ("IAU_2015:30135"), PROJ string or WKT."""
    import pyproj

    try:
        return pyproj.CRS.from_user_input(crs).to_wkt()
    except pyproj.exceptions.CRSError as exc:
        raise InputError(f"crs {crs!r}: not a known CRS ({exc})") from None


# --------------------------------------------------------------------------- base relief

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
    hurst = config.hurst
    # fBm with PSD P(k) = C k^-(2H+2) has structure function
    # nu(L)^2 = 4 pi C (2 pi L)^(2H) I(H), I(H) = Gamma(1-H) / (2^(2H+1) H Gamma(1+H)).
    i_h = math.gamma(1.0 - hurst) / (2.0 ** (2.0 * hurst + 1.0) * hurst * math.gamma(1.0 + hurst))
    c = config.relief_rms_m ** 2 / (4.0 * math.pi * (2.0 * math.pi * config.relief_scale_m) ** (2.0 * hurst) * i_h)
    k0 = 1.0 / config.max_wavelength_m
    k_hi = 1.0 / (config.min_wavelength_px * pixel_size)
    psd = c * (k2 + k0 * k0) ** (-(hurst + 1.0))
    psd /= 1.0 + (k2 / (k_hi * k_hi)) ** 4  # smooth anti-alias taper near Nyquist
    # White noise of unit variance: var(ifft(F * f)) = mean(f^2), so f^2 = N P dkx dky.
    dk2 = 1.0 / (h * pixel_size * w * pixel_size)
    gain = np.sqrt(psd * (h * w * dk2)).astype(np.float32)
    gain[0, 0] = 0.0
    spec *= gain
    k_split = 1.0 / (config.texture_wavelength_px * pixel_size)
    low = (1.0 / (1.0 + (k2 / (k_split * k_split)) ** 2)).astype(np.float32)
    base = scipy.fft.irfft2(spec * low, s=shape, workers=-1).astype(np.float32)
    spec *= 1.0 - low
    texture = scipy.fft.irfft2(spec, s=shape, workers=-1).astype(np.float32)
    return base, texture


def add_massifs(heights: np.ndarray, pixel_size: float, rng: np.random.Generator,
                config: DemConfig) -> None:
    """Add ``config.massif_count`` irregular, lobed mountains in place (heights metres)."""
    h, w = heights.shape
    extent = min(h, w)
    for _ in range(config.massif_count):
        frac = rng.uniform(*config.massif_fraction)
        radius_px = 0.5 * frac * extent
        height = min(config.massif_slope * 2.0 * radius_px * pixel_size * rng.uniform(0.6, 1.2),
                     config.max_massif_height_m)
        cx, cy = rng.uniform(-0.1, 1.1) * (w - 1), rng.uniform(-0.1, 1.1) * (h - 1)
        aspect = rng.uniform(0.6, 1.0)
        theta0 = rng.uniform(0, 2 * math.pi)
        harmonics = [(k, rng.uniform(0, 0.25) / k, rng.uniform(0, 2 * math.pi)) for k in range(2, 7)]
        reach = radius_px * 1.6
        r0, r1 = max(0, int(cy - reach)), min(h, int(cy + reach) + 1)
        c0, c1 = max(0, int(cx - reach)), min(w, int(cx + reach) + 1)
        if r0 >= r1 or c0 >= c1:
            continue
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
        profile = np.clip(1.0 - rho * rho, 0.0, None) ** 1.5
        heights[r0:r1, c0:c1] += (height * profile).astype(np.float32)


# --------------------------------------------------------------------------- crater morphology

def crater_shape(diameter_m: float, config: DemConfig | str = "highlands") -> dict[str, float]:
    """Fresh-crater dimensions in metres: ``depth`` (rim crest to floor), ``rim`` (rim height above
    the surroundings), ``floor_frac`` (flat-floor radius / rim radius), ``peak`` (central peak
    height above the floor) and ``peak_frac`` (peak radius / rim radius). Simple craters are
    bowls of depth ``simple_depth_ratio`` * D; complex ones follow Pike's (1977) lunar fits.
    """
    config = get_config(config)
    d = float(diameter_m)
    if d < config.complex_transition_m:
        return {"depth": config.simple_depth_ratio * d, "rim": config.rim_height_ratio * d,
                "floor_frac": 0.0, "peak": 0.0, "peak_frac": 0.0}
    d_km = d / 1000.0
    floor_frac = min(0.187 * d_km ** 1.249 / d_km, 0.65)
    return {"depth": 1044.0 * d_km ** 0.301, "rim": 236.0 * d_km ** 0.399,
            "floor_frac": floor_frac, "peak": 4.9 * d_km ** 1.297, "peak_frac": 0.11}


def _radial_grid(config: DemConfig) -> np.ndarray:
    return (np.arange(_TABLE_SAMPLES) + 0.5) * (config.ejecta_extent / _TABLE_SAMPLES)


def crater_profile(diameter_m: float, degradation: float = 0.0,
                   config: DemConfig | str = "highlands", radius_px: float | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Radial height profile of a crater relative to the pre-impact surface.

    Returns ``(r, dh)``: ``r`` is distance from the centre in rim radii (0 to ``ejecta_extent``),
    ``dh`` the height change in metres. Degradation lowers rim and depth and diffuses the shape
    (a Gaussian blur of the radial profile); ``radius_px`` adds at least half a pixel of blur so
    tiny craters are anti-aliased.
    """
    config = get_config(config)
    s = _crater_shape_unit(diameter_m, config)
    r = _radial_grid(config)
    dh = _unit_profile(r, s, degradation, config, radius_px)
    return r, dh * float(diameter_m)


def _crater_shape_unit(diameter_m: float, config: DemConfig) -> dict[str, float]:
    s = crater_shape(diameter_m, config)
    return {k: (v / diameter_m if k in ("depth", "rim", "peak") else v) for k, v in s.items()}


def _unit_profile(r: np.ndarray, s: dict[str, float], degradation: float, config: DemConfig,
                  radius_px: float | None) -> np.ndarray:
    """Profile in units of the diameter on the grid ``r`` (rim radii)."""
    deg = float(np.clip(degradation, 0.0, 1.0))
    depth = s["depth"] * (1.0 - 0.6 * deg)
    rim = s["rim"] * (1.0 - 0.75 * deg)
    floor_level = rim - depth
    inner = r < 1.0
    out = np.empty_like(r)
    ff = s["floor_frac"]
    if ff <= 0.0:
        out[inner] = floor_level + depth * r[inner] ** 2  # paraboloid bowl
    else:
        t = np.clip((r[inner] - ff) / (1.0 - ff), 0.0, 1.0)
        terraces = 0.03 * np.sin(2 * math.pi * 3.0 * t) * (1.0 - deg)
        wall = np.clip(t + terraces, 0.0, 1.0) ** 1.6
        bowl = floor_level + depth * wall
        pk = s["peak_frac"]
        peak = s["peak"] * (1.0 - 0.5 * deg) * np.clip(1.0 - r[inner] / pk, 0.0, None) ** 1.5
        out[inner] = bowl + peak
    # Ejecta thickness falls off as r^-3 (McGetchin et al. 1973), tapered to zero at the extent.
    ro = r[~inner]
    taper = np.clip(1.0 - ((ro - 1.0) / (config.ejecta_extent - 1.0)) ** 2, 0.0, None) ** 2
    out[~inner] = rim * ro ** -3.0 * taper
    sigma = 0.015 + 0.3 * deg
    if radius_px is not None and radius_px > 0:
        sigma = math.hypot(sigma, 0.5 / radius_px)
    dr = r[1] - r[0]
    # Reflect about r = 0 (the profile is symmetric) and pad zeros beyond the ejecta extent.
    pad = np.zeros(r.size)
    full = np.concatenate([out[::-1], out, pad])
    full = gaussian_filter1d(full, sigma / dr, mode="nearest", truncate=3.0)
    out = full[r.size:2 * r.size]
    # The blur spreads ejecta past the extent; fade it out so the stamp window leaves no seam.
    t = np.clip((config.ejecta_extent - r) / (0.2 * config.ejecta_extent), 0.0, 1.0)
    return out * (t * t * (3.0 - 2.0 * t))


def _inherit_weight(r: np.ndarray) -> np.ndarray:
    """How much of the pre-impact relief a crater erases (1 inside the cavity, 0 beyond the rim
    flank), as a function of distance in rim radii."""
    return np.clip((1.5 - r) / 0.6, 0.0, 1.0)


def stamp_crater(heights: np.ndarray, x: float, y: float, diameter_m: float, pixel_size: float,
                 degradation: float = 0.0, config: DemConfig | str = "highlands") -> None:
    """Stamp one crater into ``heights`` (float32 (H, W) metres) in place.

    ``(x, y)`` is the centre as an image point (pixels, pixel-centre origin), ``diameter_m`` the
    rim diameter in metres. Inside the cavity the previous relief is replaced by the crater over
    a plane fitted to the pre-impact rim zone (later craters superpose on earlier ones); outside
    it the rim and ejecta add to it.
    """
    cfg = get_config(config)
    if not diameter_m > 0 or not pixel_size > 0:
        raise InputError(f"stamp_crater: diameter_m and pixel_size must be > 0, got {diameter_m}, {pixel_size}")
    radius_px = 0.5 * diameter_m / pixel_size
    r_grid, dh = crater_profile(diameter_m, degradation, cfg, radius_px)
    reach = cfg.ejecta_extent * radius_px
    h, w = heights.shape
    r0, r1 = max(0, int(math.floor(y - reach))), min(h, int(math.ceil(y + reach)) + 1)
    c0, c1 = max(0, int(math.floor(x - reach))), min(w, int(math.ceil(x + reach)) + 1)
    if r0 >= r1 or c0 >= c1:
        return
    win = heights[r0:r1, c0:c1]
    dy = (np.arange(r0, r1, dtype=np.float32) - np.float32(y))[:, None]
    dx = (np.arange(c0, c1, dtype=np.float32) - np.float32(x))[None, :]
    rr = np.sqrt(dx * dx + dy * dy) / np.float32(radius_px)
    ref = _reference_surface(win, rr, dx, dy)
    wgt = _inherit_weight(rr)
    prof = np.interp(rr, r_grid, dh, right=0.0)
    win += (wgt * (ref - win) + prof).astype(np.float32)


def _reference_surface(win: np.ndarray, rr: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Plane fitted (least squares) to the heights in the ring 0.9-1.6 rim radii, or their mean
    when the ring is too small or clipped to one side."""
    ring = (rr >= 0.9) & (rr <= 1.6)
    n = int(ring.sum())
    if n == 0:
        return np.full(win.shape, float(win.mean()), np.float32)
    z = win[ring].astype(np.float64)
    if n < 12:
        return np.full(win.shape, float(z.mean()), np.float32)
    xx = np.broadcast_to(dx, rr.shape)[ring].astype(np.float64)
    yy = np.broadcast_to(dy, rr.shape)[ring].astype(np.float64)
    # Normal equations of z = c0 + c1 x + c2 y (3 x 3; cheaper than lstsq per crater).
    sx, sy = xx.sum(), yy.sum()
    a = np.array([[n, sx, sy], [sx, (xx * xx).sum(), (xx * yy).sum()], [sy, (xx * yy).sum(), (yy * yy).sum()]])
    rhs = np.array([z.sum(), (xx * z).sum(), (yy * z).sum()])
    try:
        coef = np.linalg.solve(a, rhs)
    except np.linalg.LinAlgError:
        return np.full(win.shape, float(z.mean()), np.float32)
    return (coef[0] + coef[1] * dx + coef[2] * dy).astype(np.float32)


# --------------------------------------------------------------------------- crater population

def cumulative_density(diameter_m: np.ndarray | float, config: DemConfig) -> np.ndarray | float:
    """Expected number of craters larger than ``diameter_m`` per square metre."""
    return config.crater_density * (np.asarray(diameter_m, np.float64) / 1000.0) ** -config.sfd_slope / 1e6


def crater_diameter_range(shape: tuple[int, int], pixel_size: float, config: DemConfig) -> tuple[float, float]:
    """(smallest, largest) crater diameter in metres drawn for a map of ``shape``."""
    d_min = config.min_crater_px * pixel_size
    d_max = min(config.max_crater_diameter_m, config.max_crater_fraction * min(shape) * pixel_size)
    return d_min, d_max


def sample_craters(shape: tuple[int, int], pixel_size: float, rng: np.random.Generator,
                   config: DemConfig) -> Craters:
    """Draw a crater catalogue from the power-law SFD (Poisson counts per diameter bin, centres
    uniform over the map extended by each bin's ejecta reach, so edges are cratered too).

    Large craters (wider than the batching limit) come first in random time order with
    degradation increasing with age; small ones follow, largest first, with random degradation.
    """
    h, w = shape
    d_min, d_max = crater_diameter_range(shape, pixel_size, config)
    empty = Craters(*(np.zeros(0) for _ in range(4)))
    if config.crater_density == 0 or d_max <= d_min:
        return empty
    edges = np.geomspace(d_min, d_max, max(2, int(math.ceil(4 * math.log2(d_max / d_min))) + 1))
    b = config.sfd_slope
    xs, ys, ds = [], [], []
    for d1, d2 in zip(edges[:-1], edges[1:]):
        pad = config.ejecta_extent * 0.5 * d2 / pixel_size
        area = (w + 2 * pad) * (h + 2 * pad) * pixel_size ** 2
        lam = (cumulative_density(d1, config) - cumulative_density(d2, config)) * area
        n = int(rng.poisson(lam))
        if n == 0:
            continue
        u = rng.random(n)
        # Inverse CDF of the truncated power law N(>D) ~ D^-b on [d1, d2).
        ds.append((d1 ** -b - u * (d1 ** -b - d2 ** -b)) ** (-1.0 / b))
        xs.append(rng.uniform(-0.5 - pad, w - 0.5 + pad, n))
        ys.append(rng.uniform(-0.5 - pad, h - 0.5 + pad, n))
    if not ds:
        return empty
    x, y, d = np.concatenate(xs), np.concatenate(ys), np.concatenate(ds)
    lo, hi = config.degradation_range
    big = d / pixel_size > _BULK_MAX_DIAMETER_PX
    order_big = rng.permutation(np.flatnonzero(big))
    n_big = order_big.size
    age = 1.0 - (np.arange(n_big) + 0.5) / max(n_big, 1)  # 1 = oldest
    deg_big = np.clip(lo + (hi - lo) * (0.7 * age + 0.3 * rng.random(n_big)), lo, hi)
    small = np.flatnonzero(~big)
    small = small[np.argsort(-d[small], kind="stable")]
    # Small craters degrade fast, so most of an equilibrium population is worn (skew to high).
    deg_small = lo + (hi - lo) * rng.random(small.size) ** 0.6
    order = np.concatenate([order_big, small])
    return Craters(x=x[order], y=y[order], diameter=d[order],
                   degradation=np.concatenate([deg_big, deg_small]))


def _basins(shape: tuple[int, int], pixel_size: float, rng: np.random.Generator,
            config: DemConfig) -> Craters:
    h, w = shape
    n = config.basin_count
    extent = min(h, w)
    d = rng.uniform(*config.basin_fraction, n) * extent * pixel_size
    x = rng.uniform(0.0, 1.0, n) * (w - 1)
    y = rng.uniform(0.0, 1.0, n) * (h - 1)
    deg = rng.uniform(*config.basin_degradation, n)
    return Craters(x=x, y=y, diameter=d, degradation=deg)


def stamp_craters(heights: np.ndarray, craters: Craters, pixel_size: float,
                  config: DemConfig | str = "highlands") -> None:
    """Stamp a catalogue into ``heights`` in place, in catalogue order. Craters up to
    24 px across are stamped in vectorised batches (one batch per window size); the rest one by
    one with :func:`stamp_crater`."""
    cfg = get_config(config)
    big = craters.diameter / pixel_size > _BULK_MAX_DIAMETER_PX
    idx_big = np.flatnonzero(big)
    for i in track(idx_big, "large craters", idx_big.size):
        stamp_crater(heights, craters.x[i], craters.y[i], craters.diameter[i], pixel_size,
                     craters.degradation[i], cfg)
    idx_small = np.flatnonzero(~big)
    if idx_small.size:
        _stamp_bulk(heights, craters, idx_small, pixel_size, cfg)


def _stamp_bulk(heights: np.ndarray, craters: Craters, idx: np.ndarray, pixel_size: float,
                cfg: DemConfig) -> None:
    """Vectorised stamping of small simple craters. Craters sharing a window half-size are done
    together from the same pre-batch heights; batches run from the largest craters down, so
    smaller (statistically younger) craters superpose on larger ones."""
    h, w = heights.shape
    flat = heights.reshape(-1)
    radius_px = 0.5 * craters.diameter[idx] / pixel_size
    half = np.ceil(cfg.ejecta_extent * radius_px).astype(np.int64) + 1
    r_grid = _radial_grid(cfg)
    dr = r_grid[1] - r_grid[0]
    levels = np.clip(np.round(craters.degradation[idx] * (_BULK_LEVELS - 1)), 0, _BULK_LEVELS - 1).astype(np.int64)
    groups = list(np.unique(half)[::-1])
    for m in track(groups, "small craters", len(groups)):
        sel = idx[half == m]
        lev = levels[half == m]
        rad = radius_px[half == m]
        rep_radius = float(np.exp(np.mean(np.log(rad))))
        shape_unit = _crater_shape_unit(float(np.median(craters.diameter[sel])), cfg)
        tables = np.stack([_unit_profile(r_grid, shape_unit, lv / (_BULK_LEVELS - 1), cfg, rep_radius)
                           for lv in range(_BULK_LEVELS)]).astype(np.float32)
        off = np.arange(-m, m + 1)
        k = off.size
        per_chunk = max(1, _BULK_CHUNK_ELEMENTS // (k * k))
        for start in range(0, sel.size, per_chunk):
            s = slice(start, start + per_chunk)
            cx = craters.x[sel[s]].astype(np.float32)
            cy = craters.y[sel[s]].astype(np.float32)
            rows = np.floor(cy + 0.5).astype(np.int64)[:, None, None] + off[None, :, None]
            cols = np.floor(cx + 0.5).astype(np.int64)[:, None, None] + off[None, None, :]
            inb = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
            lin = np.clip(rows, 0, h - 1) * w + np.clip(cols, 0, w - 1)
            cur = flat[lin]
            cnt = inb.sum(axis=(1, 2))
            ref = np.where(cnt > 0, (cur * inb).sum(axis=(1, 2)) / np.maximum(cnt, 1), 0.0)
            dy = rows.astype(np.float32) - cy[:, None, None]
            dx = cols.astype(np.float32) - cx[:, None, None]
            rr = np.sqrt(dx * dx + dy * dy) / rad[s].astype(np.float32)[:, None, None]
            pos = np.minimum(rr / np.float32(dr) - 0.5, np.float32(_TABLE_SAMPLES - 1))
            pos = np.maximum(pos, 0.0)
            i0 = np.minimum(pos.astype(np.int64), _TABLE_SAMPLES - 2)
            frac = pos - i0
            tab = tables[lev[s]]
            lv_idx = np.arange(tab.shape[0])[:, None, None]
            prof = tab[lv_idx, i0] * (1 - frac) + tab[lv_idx, i0 + 1] * frac
            prof = np.where(rr < cfg.ejecta_extent, prof, 0.0)
            prof *= craters.diameter[sel[s]].astype(np.float32)[:, None, None]
            delta = _inherit_weight(rr) * (ref.astype(np.float32)[:, None, None] - cur) + prof
            np.add.at(flat, lin[inb], delta[inb].astype(np.float32))


# --------------------------------------------------------------------------- generator

def generate_dem(shape: tuple[int, int], pixel_size: float = 10.0, seed: int = 0,
                 config: DemConfig | str = "highlands", crs: str | None = "IAU_2015:30135",
                 centre: tuple[float, float] = (0.0, 0.0)) -> Dem:
    """Generate a procedural lunar DEM of ``shape`` (rows, cols) at ``pixel_size`` metres/pixel.

    Deterministic by ``seed`` (same seed, same bytes). Heights are float32 metres with zero
    mean. The transform puts the map centre at ``centre`` (map metres; default the CRS origin,
    i.e. the south pole for IAU_2015:30135), north up; ``crs`` is stored as WKT (None: no CRS).
    """
    cfg = get_config(config)
    try:
        ok = len(shape) == 2 and all(int(s) == s and s >= 1 for s in shape)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(f"DEM shape {shape!r}: need two positive integers (rows, cols)")
    shape = (int(shape[0]), int(shape[1]))
    if not (isinstance(pixel_size, (int, float)) and math.isfinite(pixel_size) and pixel_size > 0):
        raise InputError(f"DEM pixel size {pixel_size!r}: must be a positive number of metres")
    pixel_size = float(pixel_size)
    wkt = crs_wkt(crs) if crs is not None else None
    seq = np.random.SeedSequence(int(seed))
    rng_relief, rng_massif, rng_basin, rng_crater = (np.random.default_rng(s) for s in seq.spawn(4))
    heights, texture = fractal_relief(shape, pixel_size, rng_relief, cfg)
    add_massifs(heights, pixel_size, rng_massif, cfg)
    basins = _basins(shape, pixel_size, rng_basin, cfg)
    for i in range(len(basins)):
        stamp_crater(heights, basins.x[i], basins.y[i], basins.diameter[i], pixel_size,
                     basins.degradation[i], dataclasses.replace(cfg, ejecta_extent=1.8))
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
