"""Craters of a procedural lunar DEM: fresh and degraded morphology (radial profiles), stamping
into a height map, and a population drawn from a power-law size-frequency distribution.

Heights are float32 metres, ``heights[row, col]``; crater centres are image points ``(x, y)``
pixels with (0, 0) the centre of the top-left pixel; diameters are rim diameters in metres;
radial distances ``r`` are in rim radii.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from nacbase.errors import InputError
from nacbase.progress import track
from synth.dem_config import DemConfig, get_config

# Radial profile tables: samples over r / R in [0, ejecta_extent].
_TABLE_SAMPLES = 512
# Craters up to this diameter (pixels) are stamped in vectorised batches, larger ones one by one.
BULK_MAX_DIAMETER_PX = 24.0
# Number of degradation classes shared by batched craters.
_BULK_LEVELS = 8
# Elements per vectorised batch (bounds temporary memory to a few hundred MB).
_BULK_CHUNK_ELEMENTS = 4_000_000

# Pike (1977) fits for fresh complex lunar craters, (coefficient, exponent) of D in km:
# rim-to-floor depth and rim height in metres, floor diameter and central peak height.
_PIKE_DEPTH_M = (1044.0, 0.301)
_PIKE_RIM_M = (236.0, 0.399)
_PIKE_FLOOR_KM = (0.187, 1.249)
_PIKE_PEAK_M = (4.9, 1.297)
_MAX_FLOOR_FRACTION = 0.65  # of the rim radius: a flat floor stays inside the walls
_PEAK_FRACTION = 0.11  # central peak base radius / rim radius

# Share of depth, rim height and central peak height that full degradation (1) erases.
_DEPTH_LOSS = 0.6
_RIM_LOSS = 0.75
_PEAK_LOSS = 0.5
# Wall terraces of complex craters: count across the wall and amplitude (fraction of the wall).
_TERRACES = 3.0
_TERRACE_AMPLITUDE = 0.03
_WALL_EXPONENT = 1.6  # complex-crater wall rise t^p: steepest near the rim
_PEAK_EXPONENT = 1.5  # central peak (1 - r / r_peak)^p: a sharp summit, a broad base
# Ejecta thickness falls off as r^-3 (McGetchin et al. 1973).
_EJECTA_EXPONENT = -3.0
# Radial blur (rim radii) of a fresh crater and the extra blur of full degradation (diffusion).
_FRESH_BLUR = 0.015
_DEGRADATION_BLUR = 0.3
_MIN_BLUR_PX = 0.5  # anti-aliasing: at least this much blur, in pixels, whatever the crater size
_BLUR_TRUNCATE = 3.0  # Gaussian kernel half-width, in sigmas
# Fraction of the ejecta extent over which the blurred profile fades to zero at the window edge.
_EDGE_FADE = 0.2

# A crater erases the pre-impact relief fully inside the cavity and not at all beyond
# _ERASE_OUTER rim radii (the rim flank), on a linear ramp _ERASE_RAMP rim radii wide.
_ERASE_OUTER = 1.5
_ERASE_RAMP = 0.6
# The pre-impact surface is a plane fitted over this ring (rim radii) ...
_REFERENCE_RING = (0.9, 1.6)
# ... when it holds at least this many pixels (fewer: their mean height).
_MIN_REFERENCE_PIXELS = 12

# Size-frequency bins per factor of two in diameter.
_BINS_PER_OCTAVE = 4
# Degradation of large craters: weights of their age (older = more worn) and of a random draw.
_AGE_WEIGHT = 0.7
_RANDOM_WEAR_WEIGHT = 0.3
# Small craters degrade fast, so most of an equilibrium population is worn: degradation is
# lo + (hi - lo) * u^_SMALL_WEAR_SKEW with u uniform, skewed towards hi.
_SMALL_WEAR_SKEW = 0.6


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
    floor_frac = min(_PIKE_FLOOR_KM[0] * d_km ** _PIKE_FLOOR_KM[1] / d_km, _MAX_FLOOR_FRACTION)
    return {"depth": _PIKE_DEPTH_M[0] * d_km ** _PIKE_DEPTH_M[1],
            "rim": _PIKE_RIM_M[0] * d_km ** _PIKE_RIM_M[1], "floor_frac": floor_frac,
            "peak": _PIKE_PEAK_M[0] * d_km ** _PIKE_PEAK_M[1], "peak_frac": _PEAK_FRACTION}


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
    depth = s["depth"] * (1.0 - _DEPTH_LOSS * deg)
    rim = s["rim"] * (1.0 - _RIM_LOSS * deg)
    floor_level = rim - depth
    inner = r < 1.0
    out = np.empty_like(r)
    ff = s["floor_frac"]
    if ff <= 0.0:
        out[inner] = floor_level + depth * r[inner] ** 2  # paraboloid bowl
    else:
        t = np.clip((r[inner] - ff) / (1.0 - ff), 0.0, 1.0)
        terraces = _TERRACE_AMPLITUDE * np.sin(2 * math.pi * _TERRACES * t) * (1.0 - deg)
        wall = np.clip(t + terraces, 0.0, 1.0) ** _WALL_EXPONENT
        bowl = floor_level + depth * wall
        pk = s["peak_frac"]
        peak = s["peak"] * (1.0 - _PEAK_LOSS * deg) * np.clip(1.0 - r[inner] / pk, 0.0, None) ** _PEAK_EXPONENT
        out[inner] = bowl + peak
    # Ejecta thickness falls off as a power of r, tapered to zero at the extent.
    ro = r[~inner]
    taper = np.clip(1.0 - ((ro - 1.0) / (config.ejecta_extent - 1.0)) ** 2, 0.0, None) ** 2
    out[~inner] = rim * ro ** _EJECTA_EXPONENT * taper
    return _blur_profile(out, r, deg, config, radius_px)


def _blur_profile(out: np.ndarray, r: np.ndarray, deg: float, config: DemConfig,
                  radius_px: float | None) -> np.ndarray:
    """Diffuse a radial profile (more when degraded) and fade it out at the ejecta extent."""
    sigma = _FRESH_BLUR + _DEGRADATION_BLUR * deg
    if radius_px is not None and radius_px > 0:
        sigma = math.hypot(sigma, _MIN_BLUR_PX / radius_px)
    dr = r[1] - r[0]
    # Reflect about r = 0 (the profile is symmetric) and pad zeros beyond the ejecta extent.
    pad = np.zeros(r.size)
    full = np.concatenate([out[::-1], out, pad])
    full = gaussian_filter1d(full, sigma / dr, mode="nearest", truncate=_BLUR_TRUNCATE)
    out = full[r.size:2 * r.size]
    # The blur spreads ejecta past the extent; fade it out so the stamp window leaves no seam.
    t = np.clip((config.ejecta_extent - r) / (_EDGE_FADE * config.ejecta_extent), 0.0, 1.0)
    return out * (t * t * (3.0 - 2.0 * t))


def inherit_weight(r: np.ndarray) -> np.ndarray:
    """How much of the pre-impact relief a crater erases (1 inside the cavity, 0 beyond the rim
    flank), as a function of distance in rim radii."""
    return np.clip((_ERASE_OUTER - r) / _ERASE_RAMP, 0.0, 1.0)


def crater_window(shape: tuple[int, int], x: float, y: float, reach: float) -> tuple[int, int, int, int] | None:
    """Rows ``r0:r1`` and columns ``c0:c1`` of a grid of ``shape`` (rows, cols) within ``reach`` px of
    the crater centre ``(x, y)`` (pixel-centre coordinates), clipped to the grid; None when the
    crater's reach misses the grid."""
    h, w = shape
    r0, r1 = max(0, int(math.floor(y - reach))), min(h, int(math.ceil(y + reach)) + 1)
    c0, c1 = max(0, int(math.floor(x - reach))), min(w, int(math.ceil(x + reach)) + 1)
    if r0 >= r1 or c0 >= c1:
        return None
    return r0, r1, c0, c1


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
    window = crater_window(heights.shape, x, y, cfg.ejecta_extent * radius_px)
    if window is None:
        return
    r0, r1, c0, c1 = window
    win = heights[r0:r1, c0:c1]
    dy = (np.arange(r0, r1, dtype=np.float32) - np.float32(y))[:, None]
    dx = (np.arange(c0, c1, dtype=np.float32) - np.float32(x))[None, :]
    rr = np.sqrt(dx * dx + dy * dy) / np.float32(radius_px)
    ref = _reference_surface(win, rr, dx, dy)
    wgt = inherit_weight(rr)
    prof = np.interp(rr, r_grid, dh, right=0.0)
    win += (wgt * (ref - win) + prof).astype(np.float32)


def _reference_surface(win: np.ndarray, rr: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Plane fitted (least squares) to the heights in the ring 0.9-1.6 rim radii, or their mean
    when the ring is too small or clipped to one side."""
    ring = (rr >= _REFERENCE_RING[0]) & (rr <= _REFERENCE_RING[1])
    n = int(ring.sum())
    if n == 0:
        return np.full(win.shape, float(win.mean()), np.float32)
    z = win[ring].astype(np.float64)
    if n < _MIN_REFERENCE_PIXELS:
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
    d_min, d_max = crater_diameter_range(shape, pixel_size, config)
    empty = Craters(*(np.zeros(0) for _ in range(4)))
    if config.crater_density == 0 or d_max <= d_min:
        return empty
    drawn = _draw_crater_sizes(shape, pixel_size, rng, config, d_min, d_max)
    if drawn is None:
        return empty
    x, y, d = drawn
    lo, hi = config.degradation_range
    big = d / pixel_size > BULK_MAX_DIAMETER_PX
    order_big = rng.permutation(np.flatnonzero(big))
    n_big = order_big.size
    age = 1.0 - (np.arange(n_big) + 0.5) / max(n_big, 1)  # 1 = oldest
    deg_big = np.clip(lo + (hi - lo) * (_AGE_WEIGHT * age + _RANDOM_WEAR_WEIGHT * rng.random(n_big)), lo, hi)
    small = np.flatnonzero(~big)
    small = small[np.argsort(-d[small], kind="stable")]
    deg_small = lo + (hi - lo) * rng.random(small.size) ** _SMALL_WEAR_SKEW
    order = np.concatenate([order_big, small])
    return Craters(x=x[order], y=y[order], diameter=d[order],
                   degradation=np.concatenate([deg_big, deg_small]))


def _draw_crater_sizes(shape: tuple[int, int], pixel_size: float, rng: np.random.Generator,
                       config: DemConfig, d_min: float, d_max: float
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Centres ``x``, ``y`` (pixels) and diameters (m) per log-spaced diameter bin, or None when
    no crater was drawn."""
    h, w = shape
    n_edges = max(2, int(math.ceil(_BINS_PER_OCTAVE * math.log2(d_max / d_min))) + 1)
    edges = np.geomspace(d_min, d_max, n_edges)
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
        return None
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(ds)


def sample_basins(shape: tuple[int, int], pixel_size: float, rng: np.random.Generator,
                  config: DemConfig) -> Craters:
    """The ``basin_count`` basins of a map: centres uniform on the map, diameters a
    ``basin_fraction`` of its extent, degradation in ``basin_degradation``."""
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
    :data:`BULK_MAX_DIAMETER_PX` across are stamped in vectorised batches (one batch per window
    size); the rest one by one with :func:`stamp_crater`."""
    cfg = get_config(config)
    big = craters.diameter / pixel_size > BULK_MAX_DIAMETER_PX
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
    radius_px = 0.5 * craters.diameter[idx] / pixel_size
    half = np.ceil(cfg.ejecta_extent * radius_px).astype(np.int64) + 1
    r_grid = _radial_grid(cfg)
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
            _stamp_chunk(heights, craters, sel[s], rad[s], tables[lev[s]], off, r_grid[1] - r_grid[0], cfg)


def _stamp_chunk(heights: np.ndarray, craters: Craters, sel: np.ndarray, rad: np.ndarray,
                 tab: np.ndarray, off: np.ndarray, dr: float, cfg: DemConfig) -> None:
    """Stamp craters ``sel`` (radii ``rad`` px, profile tables ``tab`` (N, samples)) on square
    windows of offsets ``off`` around their nearest pixels, all from the current heights."""
    h, w = heights.shape
    flat = heights.reshape(-1)
    cx = craters.x[sel].astype(np.float32)
    cy = craters.y[sel].astype(np.float32)
    rows = np.floor(cy + 0.5).astype(np.int64)[:, None, None] + off[None, :, None]
    cols = np.floor(cx + 0.5).astype(np.int64)[:, None, None] + off[None, None, :]
    inb = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    lin = np.clip(rows, 0, h - 1) * w + np.clip(cols, 0, w - 1)
    cur = flat[lin]
    cnt = inb.sum(axis=(1, 2))
    ref = np.where(cnt > 0, (cur * inb).sum(axis=(1, 2)) / np.maximum(cnt, 1), 0.0)
    dy = rows.astype(np.float32) - cy[:, None, None]
    dx = cols.astype(np.float32) - cx[:, None, None]
    rr = np.sqrt(dx * dx + dy * dy) / rad.astype(np.float32)[:, None, None]
    pos = np.minimum(rr / np.float32(dr) - 0.5, np.float32(_TABLE_SAMPLES - 1))
    pos = np.maximum(pos, 0.0)
    i0 = np.minimum(pos.astype(np.int64), _TABLE_SAMPLES - 2)
    frac = pos - i0
    lv_idx = np.arange(tab.shape[0])[:, None, None]
    prof = tab[lv_idx, i0] * (1 - frac) + tab[lv_idx, i0 + 1] * frac
    prof = np.where(rr < cfg.ejecta_extent, prof, 0.0)
    prof *= craters.diameter[sel].astype(np.float32)[:, None, None]
    delta = inherit_weight(rr) * (ref.astype(np.float32)[:, None, None] - cur) + prof
    np.add.at(flat, lin[inb], delta[inb].astype(np.float32))
