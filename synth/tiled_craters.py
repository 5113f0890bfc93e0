"""Craters of an unbounded DEM (:class:`synth.dem_tiles.TiledDem`): drawn per cell of a global
grid from the preset's size-frequency distribution and stamped onto any window in one global
order, so overlapping windows agree pixel for pixel.

Conventions: crater centres are global image points ``(x, y)`` pixels (pixel-centre origin),
diameters are rim diameters in metres, radial distances ``rr`` are in rim radii.

Each octave of diameter has its own cell grid, cells at least twice the octave's ejecta reach,
each cell seeded by (seed, octave, cell index). A crater's morphology is
:func:`synth.craters.crater_profile`; like :func:`synth.craters.stamp_crater` it replaces the
surface inside its cavity by the profile over a pre-impact level and adds its rim and ejecta
outside. Where that level comes from keeps windows consistent (see :func:`stamp_window`):
small craters read it from the window's surface as the larger octaves left it (the window's
margin holds their chain of dependencies), large ones from a plane that depends on the crater
alone (coarse relief plus every larger crater, evaluated on a ring of points). Craters are
stamped from the largest to the smallest: smaller craters, statistically younger, lie on
larger ones.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from synth.craters import crater_profile, crater_window, cumulative_density, inherit_weight

# Pre-impact level: mean relief within this many rim radii of the centre.
_REFERENCE_RADIUS = 1.6
# Pre-impact plane of a large crater: fitted over this ring (rim radii), as synth.craters does.
_REFERENCE_RING = (0.9, 1.6)
# Pixels a small octave's dependency grows by beyond (reach + reference radius): window rounding.
_ROUNDING_PX = 3.0
# Fewer pixels than this in a small crater's reference disc: a level, not a plane.
_MIN_PLANE_PIXELS = 12
# Large craters whose pre-impact planes and profiles are kept (a strip's blocks share them).
_PLANE_CACHE = 65536
# Minimum cell side (pixels): small craters are many, so cells of this size keep each draw small.
_MIN_CELL_PX = 256
# Degradation of a crater: lo + (hi - lo) * u^skew, u uniform (most small craters are worn).
_WEAR_SKEW = 0.6
# Elements per vectorised batch (bounds temporary memory to a few hundred MB).
_CHUNK_ELEMENTS = 2_000_000
# Degradation classes shared by batched craters.
_BULK_LEVELS = 8
# Points on the reference ring of a large crater, evaluated on the coarse level.
_REFERENCE_POINTS = 64


def octaves(dem) -> list[tuple[float, float]]:
    """Diameter ranges (metres) ``[d, 2d)`` of the crater octaves, smallest first."""
    cfg = dem.config
    d_min = cfg.min_crater_px * dem.pixel_size
    d_max = cfg.max_crater_diameter_m
    if cfg.crater_density == 0 or d_max <= d_min:
        return []
    n = int(math.ceil(math.log2(d_max / d_min)))
    edges = [min(d_min * 2 ** k, d_max) for k in range(n + 1)]
    return list(zip(edges[:-1], edges[1:]))


def craters_near(dem, row0: int, col0: int, rows: int, cols: int, min_diameter_m: float = 0.0):
    """Craters whose ejecta may reach the window: ``(x, y, diameter_m, degradation)`` arrays in
    stamping order (largest first; ties by y then x). Octaves wholly below ``min_diameter_m``
    are skipped (their craters may still be returned from a straddling octave)."""
    cfg = dem.config
    ps = dem.pixel_size
    lo, hi = cfg.degradation_range
    parts = []
    for k, (d1, d2) in enumerate(octaves(dem)):
        if d2 <= min_diameter_m:
            continue
        reach = cfg.ejecta_extent * 0.5 * d2 / ps
        cell = max(_MIN_CELL_PX, int(math.ceil(2 * reach)))
        lam = (cumulative_density(d1, cfg) - cumulative_density(d2, cfg)) * (cell * ps) ** 2
        for ci in range(math.floor((row0 - reach) / cell), math.floor((row0 + rows + reach) / cell) + 1):
            for cj in range(math.floor((col0 - reach) / cell), math.floor((col0 + cols + reach) / cell) + 1):
                parts.append(_cell_craters(dem, k, ci, cj, cell, lam, (d1, d2), (lo, hi)))
    if not parts:
        return tuple(np.zeros(0) for _ in range(4))
    x, y, d, deg = (np.concatenate([p[i] for p in parts]) for i in range(4))
    reach = cfg.ejecta_extent * 0.5 * d / ps
    keep = ((x + reach >= col0 - 0.5) & (x - reach <= col0 + cols - 0.5)
            & (y + reach >= row0 - 0.5) & (y - reach <= row0 + rows - 0.5))
    x, y, d, deg = x[keep], y[keep], d[keep], deg[keep]
    order = np.lexsort((x, y, -d))
    return x[order], y[order], d[order], deg[order]


def _cell_craters(dem, octave: int, ci: int, cj: int, cell: int, lam: float, drange, wear):
    """The craters of one octave centred in one cell, from the cell's own seed."""
    from synth.dem_tiles import CRATER_TAG, INDEX_OFFSET

    seq = np.random.SeedSequence([int(dem.seed), CRATER_TAG, octave, ci + INDEX_OFFSET, cj + INDEX_OFFSET])
    rng = np.random.default_rng(seq)
    n = int(rng.poisson(lam))
    b = dem.config.sfd_slope
    d1, d2 = drange
    u = rng.random(n)
    # Inverse CDF of the truncated power law N(>D) ~ D^-b on [d1, d2).
    d = (d1 ** -b - u * (d1 ** -b - d2 ** -b)) ** (-1.0 / b)
    x = (cj + rng.random(n)) * cell - 0.5
    y = (ci + rng.random(n)) * cell - 0.5
    lo, hi = wear
    deg = lo + (hi - lo) * rng.random(n) ** _WEAR_SKEW
    return x, y, d, deg


def small_octaves(dem) -> int:
    """How many of the smallest octaves are stamped on the window itself, each from the surface
    the larger ones left: as many as the margin holds the chain of their dependencies (each
    octave reads pixels up to its ejecta reach plus its reference radius, plus rounding, away)."""
    chain, n = 0.0, 0
    for _, d2 in octaves(dem):
        r2 = 0.5 * d2 / dem.pixel_size
        chain += (dem.config.ejecta_extent + _REFERENCE_RADIUS) * r2 + _ROUNDING_PX
        if chain > dem.margin_px:
            break
        n += 1
    return n


def stamp_window(dem, ext: np.ndarray, origin: tuple[int, int]) -> None:
    """Stamp craters into ``ext`` in place: the fractal relief (float32 metres) of a window grown
    by ``dem.margin_px`` on every side, global top-left pixel ``origin = (row0, col0)`` of the
    grown window. Only the inner window (the margin cut off) is final.

    Large craters (octaves above :func:`small_octaves`), largest first, replace the surface inside
    their cavity over a pre-impact plane that depends on the crater alone
    (:func:`_reference_plane`). Small ones follow octave by octave, largest first; each octave's
    pre-impact levels and erasure read the surface the octaves before it left, so a small crater
    on a large one's wall sits on the wall, as in :func:`synth.craters.stamp_craters`.
    """
    row0, col0 = origin
    rows, cols = ext.shape
    x, y, d, deg = craters_near(dem, row0, col0, rows, cols)
    if d.size == 0:
        return
    edges = octaves(dem)
    n_small = small_octaves(dem)
    d_split = edges[n_small][0] if n_small < len(edges) else math.inf
    local = (x - col0, y - row0)
    for i in np.flatnonzero(d >= d_split):
        plane = _reference_plane(dem, float(x[i]), float(y[i]), float(d[i]), float(deg[i]))
        _stamp_one(ext, local[0][i], local[1][i], d[i], deg[i], plane, dem)
    for k in range(n_small - 1, -1, -1):
        d1, d2 = edges[k]
        sel = np.flatnonzero((d >= d1) & (d < d2))
        if sel.size == 0:
            continue
        src = ext.copy()
        ref = np.zeros((d.size, 3))
        ref[sel] = _base_reference(src, local[0][sel], local[1][sel], 0.5 * d[sel] / dem.pixel_size)
        _stamp_bulk(src, ext, sel, local, d, deg, ref, dem)


@functools.lru_cache(maxsize=_PLANE_CACHE)
def _reference_plane(dem, x: float, y: float, d: float, deg: float) -> tuple[float, float, float]:
    """Pre-impact plane of a large crater: ``(level m, slope x, slope y m/px)`` about its centre,
    fitted to :data:`_REFERENCE_POINTS` points of the ring 0.9-1.6 rim radii, where the surface
    is the coarse relief with every larger crater stamped on it (:func:`_surface_at`). The fine
    level (0.5 m RMS for the nac preset) is left out; the result depends on the crater alone."""
    radius_px = 0.5 * d / dem.pixel_size
    k = np.arange(_REFERENCE_POINTS)
    lo, hi = _REFERENCE_RING
    rad = radius_px * np.sqrt(lo * lo + (hi * hi - lo * lo) * (k + 0.5) / _REFERENCE_POINTS)
    ang = k * math.pi * (3.0 - math.sqrt(5.0))
    dx, dy = rad * np.cos(ang), rad * np.sin(ang)
    z = _surface_at(dem, x + dx, y + dy, d)
    a = np.stack([np.ones_like(dx), dx, dy], axis=1)
    coef = np.linalg.lstsq(a, z, rcond=None)[0]
    return float(coef[0]), float(coef[1]), float(coef[2])


def _surface_at(dem, px: np.ndarray, py: np.ndarray, d_above: float) -> np.ndarray:
    """Height (m) at global points ``(px, py)`` of the coarse relief with every crater larger
    than ``d_above`` metres stamped on it, in stamping order."""
    h = dem.coarse_at(px, py)
    pad = 1.0
    x, y, d, deg = craters_near(dem, int(math.floor(py.min() - pad)), int(math.floor(px.min() - pad)),
                                int(math.ceil(py.max() - py.min() + 2 * pad)),
                                int(math.ceil(px.max() - px.min() + 2 * pad)), min_diameter_m=d_above)
    cfg = dem.config
    for i in np.flatnonzero(d > d_above):
        radius_px = 0.5 * d[i] / dem.pixel_size
        ddx, ddy = px - x[i], py - y[i]
        rr = np.hypot(ddx, ddy) / radius_px
        if rr.min() >= cfg.ejecta_extent:
            continue
        c0, gx, gy = _reference_plane(dem, float(x[i]), float(y[i]), float(d[i]), float(deg[i]))
        r_grid, dh = _profile(float(d[i]), float(deg[i]), cfg, radius_px)
        prof = np.interp(rr, r_grid, dh, right=0.0)
        h = h + inherit_weight(rr) * (c0 + gx * ddx + gy * ddy - h) + prof
    return h


@functools.lru_cache(maxsize=_PLANE_CACHE)
def _profile(d: float, deg: float, cfg, radius_px: float):
    return crater_profile(d, deg, cfg, radius_px)


def _base_reference(base: np.ndarray, x: np.ndarray, y: np.ndarray, radius_px: np.ndarray) -> np.ndarray:
    """Pre-impact planes of small craters: ``(N, 3)`` rows ``(level m, slope x, slope y m/px)``
    about each centre, fitted (least squares) to ``base`` over the pixels within
    :data:`_REFERENCE_RADIUS` rim radii (``x``, ``y`` in ``base``'s pixels). A flat level on a
    slope would cut a step into the uphill wall, hence a plane; with fewer than
    :data:`_MIN_PLANE_PIXELS` pixels, their mean (the nearest pixel when there are none). Pixels
    off ``base`` are clamped to its edge: only craters whose result is discarded read them."""
    h, w = base.shape
    out = np.zeros((x.size, 3))
    half = np.ceil(_REFERENCE_RADIUS * radius_px).astype(np.int64)
    for m in np.unique(half):
        sel = np.flatnonzero(half == m)
        off = np.arange(-m, m + 1)
        per = max(1, _CHUNK_ELEMENTS // (off.size * off.size))
        for s in range(0, sel.size, per):
            idx = sel[s:s + per]
            out[idx] = _fit_planes(base, x[idx], y[idx], radius_px[idx], off)
    return out


def _fit_planes(base: np.ndarray, x: np.ndarray, y: np.ndarray, radius_px: np.ndarray, off: np.ndarray) -> np.ndarray:
    """Planes (see :func:`_base_reference`) of craters sharing one window of offsets ``off``."""
    h, w = base.shape
    cr = np.floor(y + 0.5).astype(np.int64)
    cc = np.floor(x + 0.5).astype(np.int64)
    rows = cr[:, None, None] + off[None, :, None]
    cols = cc[:, None, None] + off[None, None, :]
    dy = rows - y[:, None, None]
    dx = cols - x[:, None, None]
    inside = (np.hypot(dx, dy) / radius_px[:, None, None] <= _REFERENCE_RADIUS).astype(np.float64)
    z = base[np.clip(rows, 0, h - 1), np.clip(cols, 0, w - 1)].astype(np.float64)
    dx, dy = np.broadcast_to(dx, inside.shape), np.broadcast_to(dy, inside.shape)
    terms = (inside, dx * inside, dy * inside)
    a = np.stack([np.stack([(p * q).sum(axis=(1, 2)) for q in (np.ones(1), dx, dy)], -1) for p in terms], -2)
    rhs = np.stack([(p * z).sum(axis=(1, 2)) for p in terms], -1)
    cnt = a[:, 0, 0]
    out = np.zeros((x.size, 3))
    fit = cnt >= _MIN_PLANE_PIXELS
    if fit.any():
        out[fit] = np.linalg.solve(a[fit], rhs[fit][..., None])[..., 0]
    mean = rhs[:, 0] / np.maximum(cnt, 1)
    nearest = base[np.clip(cr, 0, h - 1), np.clip(cc, 0, w - 1)]
    out[~fit, 0] = np.where(cnt > 0, mean, nearest)[~fit]
    return out


def _stamp_one(heights: np.ndarray, x: float, y: float, d: float, deg: float, plane, dem) -> None:
    """Stamp one crater (centre ``(x, y)`` in window pixels) with its own profile table over its
    pre-impact ``plane`` ``(level m, slope x, slope y m/px)`` about the centre."""
    cfg = dem.config
    radius_px = 0.5 * d / dem.pixel_size
    r_grid, dh = _profile(float(d), float(deg), cfg, float(radius_px))
    window = crater_window(heights.shape, x, y, cfg.ejecta_extent * radius_px)
    if window is None:
        return
    r0, r1, c0, c1 = window
    win = heights[r0:r1, c0:c1]
    dy = (np.arange(r0, r1) - y)[:, None]
    dx = (np.arange(c0, c1) - x)[None, :]
    rr = np.sqrt(dx * dx + dy * dy) / radius_px
    prof = np.interp(rr, r_grid, dh, right=0.0)
    ref = plane[0] + plane[1] * dx + plane[2] * dy
    win += (inherit_weight(rr) * (ref - win) + prof).astype(np.float32)


def _stamp_bulk(src: np.ndarray, dst: np.ndarray, idx: np.ndarray, local, d, deg, ref, dem) -> None:
    """Vectorised stamping of small craters ``idx`` (one octave) into ``dst``: all of them see the
    surface ``src`` before the octave (order-free within it), batched by window half-size."""
    if idx.size == 0:
        return
    cfg = dem.config
    ps = dem.pixel_size
    radius_px = 0.5 * d[idx] / ps
    half = np.ceil(cfg.ejecta_extent * radius_px).astype(np.int64) + 1
    levels = np.clip(np.round(deg[idx] * (_BULK_LEVELS - 1)), 0, _BULK_LEVELS - 1).astype(np.int64)
    for m in np.unique(half)[::-1]:
        g = half == m
        sel, rad = idx[g], radius_px[g]
        # One profile table per degradation class, for the batch's median crater (unit diameter).
        d_med = float(np.median(d[sel]))
        rep = float(np.exp(np.mean(np.log(rad))))
        tables = []
        for lv in range(_BULK_LEVELS):
            r_grid, dh = crater_profile(d_med, lv / (_BULK_LEVELS - 1), cfg, rep)
            tables.append(dh / d_med)
        tables = np.stack(tables).astype(np.float32)
        off = np.arange(-m, m + 1)
        per = max(1, _CHUNK_ELEMENTS // (off.size * off.size))
        delta_total = []
        for s in range(0, sel.size, per):
            delta_total.append(_chunk_delta(src, sel[s:s + per], rad[s:s + per], tables[levels[g][s:s + per]],
                                            off, r_grid, local, d, ref, cfg))
        flat = dst.reshape(-1)
        for lin, delta in delta_total:
            np.add.at(flat, lin, delta)


def _chunk_delta(heights, sel, rad, tab, off, r_grid, local, d, ref, cfg):
    """Height changes of a chunk of batched craters: ``(flat indices, float32 deltas)``."""
    h, w = heights.shape
    cx, cy = local[0][sel], local[1][sel]
    rows = np.floor(cy + 0.5).astype(np.int64)[:, None, None] + off[None, :, None]
    cols = np.floor(cx + 0.5).astype(np.int64)[:, None, None] + off[None, None, :]
    inb = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    lin = np.clip(rows, 0, h - 1) * w + np.clip(cols, 0, w - 1)
    cur = heights.reshape(-1)[lin]
    rr = np.hypot(cols - cx[:, None, None], rows - cy[:, None, None]) / rad[:, None, None]
    dr = r_grid[1] - r_grid[0]
    pos = np.clip(rr / dr - 0.5, 0.0, r_grid.size - 1)
    i0 = np.minimum(pos.astype(np.int64), r_grid.size - 2)
    frac = pos - i0
    lv = np.arange(tab.shape[0])[:, None, None]
    prof = tab[lv, i0] * (1 - frac) + tab[lv, i0 + 1] * frac
    prof = np.where(rr < cfg.ejecta_extent, prof, 0.0) * d[sel][:, None, None]
    plane = ref[sel][:, :, None, None]
    level = plane[:, 0] + plane[:, 1] * (cols - cx[:, None, None]) + plane[:, 2] * (rows - cy[:, None, None])
    delta = inherit_weight(rr) * (level - cur) + prof
    return lin[inb], delta[inb].astype(np.float32)
