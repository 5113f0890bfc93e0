"""Height-field ray casting: where each pixel ray of a :class:`synth.camera.PinholeCamera` meets
the bilinear surface of a DEM.

World frame of a DEM (metres): X east = ``col * pixel_size``, Y north = ``-row * pixel_size``,
Z up = height; pixel ``(col, row)``'s centre is the grid node. Rays are marched with empty-space
skipping (a pyramid of block maxima), then refined by bisection.
"""

from __future__ import annotations

import numpy as np

from nacbase.errors import InputError
from synth.camera import PinholeCamera
from synth.render import check_heights

#: Block sizes (DEM pixels) of the max-height pyramid used to skip empty space along rays.
_BLOCKS = (4, 16, 64, 256)
#: Longest fine step near the surface, in DEM pixels (horizontal) or pixel sizes (vertical).
_FINE_STEP_PX = 0.5
#: Bisections of the last step before a hit: each halves the bracket of the surface crossing.
_BISECTIONS = 6
#: Upper bound on march steps, a guard: empty-space skipping ends real rays far sooner.
_MAX_ITER = 20000
#: Margin (m) of the ray box above and below the extreme heights, so grazing rays still enter it.
_BOX_PAD_M = 1e-3


def bilinear_clamped(field: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Sample ``field`` (H, W) or (H, W, C) at fractional ``(col, row)`` (grid nodes at whole
    numbers), clamped to the grid. NaNs in the four neighbours propagate."""
    rows, cols = field.shape[:2]
    c = np.clip(col, 0.0, cols - 1.0)
    r = np.clip(row, 0.0, rows - 1.0)
    c0 = np.minimum(c.astype(np.int64), cols - 2)
    r0 = np.minimum(r.astype(np.int64), rows - 2)
    fc = (c - c0).astype(np.float32)
    fr = (r - r0).astype(np.float32)
    flat = field.reshape(rows * cols, -1)
    i = r0 * cols + c0
    if flat.shape[1] == 1:
        flat = flat[:, 0]
    else:
        fc, fr = fc[:, None], fr[:, None]
    top = flat[i] * (1 - fc) + flat[i + 1] * fc
    bot = flat[i + cols] * (1 - fc) + flat[i + cols + 1] * fc
    return top * (1 - fr) + bot * fr


def _max_pyramid(h: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """Per block size B: the max height over each BxB block and its 8 neighbours, so every
    bilinear surface point within B - 1 pixels of a point in a block lies below it."""
    out = []
    rows, cols = h.shape
    for b in _BLOCKS:
        if b > max(rows, cols):
            break
        nr, nc = -(-rows // b), -(-cols // b)
        pad = np.full((nr * b, nc * b), -np.inf, np.float32)
        pad[:rows, :cols] = h
        m = pad.reshape(nr, b, nc, b).max(axis=(1, 3))
        p = np.pad(m, 1, constant_values=-np.inf)
        dil = np.max([p[i:i + nr, j:j + nc] for i in range(3) for j in range(3)], axis=0)
        out.append((b, dil))
    return out


def _box_interval(origin: np.ndarray, rays: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Depth interval [t0, t1] of each ray inside the axis-aligned box lo..hi (world)."""
    t0 = np.zeros(len(rays))
    t1 = np.full(len(rays), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for a in range(3):
            r = rays[:, a]
            ta = (lo[a] - origin[a]) / r
            tb = (hi[a] - origin[a]) / r
            near = np.where(r == 0, np.where((origin[a] >= lo[a]) & (origin[a] <= hi[a]),
                                             -np.inf, np.inf), np.minimum(ta, tb))
            far = np.where(r == 0, np.where((origin[a] >= lo[a]) & (origin[a] <= hi[a]),
                                            np.inf, -np.inf), np.maximum(ta, tb))
            t0 = np.maximum(t0, near)
            t1 = np.minimum(t1, far)
    return t0, t1


class _HeightFieldMarch:
    """Rays ``origin + t * rays`` (t = camera depth, m) over the bilinear surface ``h``; per-ray
    constants are kept in DEM pixels per metre of depth so lookups need no division."""

    def __init__(self, h: np.ndarray, ps: float, origin: np.ndarray, rays: np.ndarray):
        rows, cols = h.shape
        self.h, self.origin = h, origin
        hmin, hmax = float(h.min()), float(h.max())
        lo = np.array([0.0, -(rows - 1) * ps, hmin - _BOX_PAD_M])
        hi = np.array([(cols - 1) * ps, 0.0, hmax + _BOX_PAD_M])
        self.t_start, self.t_end = _box_interval(origin, rays, lo, hi)
        self.cx, self.cy = origin[0] / ps, -origin[1] / ps
        self.vx, self.vy, self.vz = rays[:, 0] / ps, -rays[:, 1] / ps, rays[:, 2]
        speed_h = np.hypot(self.vx, self.vy)
        self.fine = _FINE_STEP_PX / np.maximum(speed_h, np.abs(self.vz) / ps)
        with np.errstate(divide="ignore"):
            self.inv_drop = np.where(self.vz < 0, -1.0 / self.vz, np.inf)  # depth per metre of descent
            self.inv_speed = 1.0 / speed_h  # depth per DEM pixel of horizontal travel
        self.levels = [(int(b).bit_length() - 1, m.shape[1], m.ravel(), (b - 1)) for b, m in _max_pyramid(h)]

    def gap_at(self, sel: np.ndarray, t: np.ndarray):
        """Height of rays ``sel`` above the surface at depth ``t``, and their (col, row)."""
        col, row = self.cx + self.vx[sel] * t, self.cy + self.vy[sel] * t
        return self.origin[2] + self.vz[sel] * t - bilinear_clamped(self.h, col, row), col, row

    def step_length(self, act: np.ndarray, t: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
        """Depth step of rays ``act``: the fine step, or more where a pyramid level shows that
        all terrain within its reach lies below the ray."""
        rows, cols = self.h.shape
        z = self.origin[2] + self.vz[act] * t
        step = self.fine[act]
        idr = self.inv_drop[act]
        reach = self.inv_speed[act]
        ri = np.clip(row, 0, rows - 1).astype(np.int64)
        ci = np.clip(col, 0, cols - 1).astype(np.int64)
        with np.errstate(invalid="ignore"):
            for shift, width, top_flat, move in self.levels:
                top = top_flat[(ri >> shift) * width + (ci >> shift)]
                safe = np.minimum((z - top) * idr, move * reach)
                step = np.where(z > top, np.maximum(step, safe), step)
        return step

    def march(self) -> list[tuple[np.ndarray, ...]]:
        """Step every ray until it crosses the surface or leaves the box. Returns brackets
        ``(ray index, depth above, gap there, depth below, gap there)`` of the crossings."""
        act = np.nonzero(self.t_start <= self.t_end)[0]
        t = self.t_start[act]
        gap, col, row = self.gap_at(act, t)
        # Rays that enter the DEM box through its side below the surface see no data.
        keep = gap > 0
        act, t, col, row, gap = act[keep], t[keep], col[keep], row[keep], gap[keep]
        found = []
        for _ in range(_MAX_ITER):
            if act.size == 0:
                break
            te = self.t_end[act]
            t_new = np.minimum(t + self.step_length(act, t, col, row), te)
            gap_new, col_n, row_n = self.gap_at(act, t_new)
            hit = gap_new <= 0
            if hit.any():
                found.append((act[hit], t[hit], gap[hit], t_new[hit], gap_new[hit]))
            keep = ~hit & (t_new < te)
            act, t, col, row, gap = (act[keep], t_new[keep], col_n[keep], row_n[keep],
                                     gap_new[keep])
        return found

    def refine(self, found: list[tuple[np.ndarray, ...]]) -> tuple[np.ndarray, np.ndarray]:
        """Bisect each crossing bracket, then interpolate linearly: ``(ray index, depth)``."""
        idx, a, ga, b, gb = (np.concatenate(x) for x in zip(*found))
        for _ in range(_BISECTIONS):
            mid = 0.5 * (a + b)
            gm = self.gap_at(idx, mid)[0]
            below = gm <= 0
            b, gb = np.where(below, mid, b), np.where(below, gm, gb)
            a, ga = np.where(below, a, mid), np.where(below, ga, gm)
        # The bracket is tiny now: the surface is linear across it.
        frac = np.clip(ga / np.where(ga - gb > 0, ga - gb, 1.0), 0.0, 1.0)
        return idx, a + frac * (b - a)


def raycast(heights, pixel_size, camera: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
    """Cast one ray per pixel centre onto the bilinear height surface.

    Returns ``depth`` float32 (H, W) camera-z metres (NaN where the ray leaves the DEM or enters
    it below the surface at its edge) and ``points`` float64 (H, W, 3) world metres (NaN alike).
    """
    h, ps = check_heights(heights, pixel_size)
    if not isinstance(camera, PinholeCamera):
        raise InputError(f"camera: expected a PinholeCamera, got {type(camera).__name__}")
    rays = camera.ray_directions()
    march = _HeightFieldMarch(h, ps, camera.position, rays)
    depth = np.full(len(rays), np.nan)
    found = march.march()
    if found:
        idx, t = march.refine(found)
        depth[idx] = t
    points = camera.position + rays * depth[:, None]
    shape = (camera.height, camera.width)
    return depth.reshape(shape).astype(np.float32), points.reshape(shape + (3,))


def nadir_position(heights, pixel_size, x, y, altitude=3000.0) -> np.ndarray:
    """Camera centre (3,) world metres at map point ``(x, y)`` (metres, X east, Y north) and
    ``altitude`` metres above the terrain directly below (bilinear height at that point)."""
    h, ps = check_heights(heights, pixel_size)
    col, row = float(x) / ps, -float(y) / ps
    if not (0 <= col <= h.shape[1] - 1 and 0 <= row <= h.shape[0] - 1):
        raise InputError(f"camera position ({x}, {y}) m: outside the DEM extent "
                         f"(0..{(h.shape[1] - 1) * ps} east, {-(h.shape[0] - 1) * ps}..0 north)")
    ground = float(bilinear_clamped(h, np.array([col]), np.array([row]))[0])
    return np.array([float(x), float(y), ground + float(altitude)])
