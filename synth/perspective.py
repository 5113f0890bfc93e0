"""Perspective lunar renderer: pinhole camera, height-field ray casting, view-to-view mapping.

World frame of a DEM (metres): X east = ``col * pixel_size``, Y north = ``-row * pixel_size``,
Z up = height; pixel ``(col, row)``'s centre is the grid node. Camera frame (OpenCV): x right,
y down, z forward along the optical axis; ``depth`` is camera z in metres. Image points are
``(x, y)`` pixels with (0, 0) the centre of the top-left pixel.

Rays are cast through every pixel centre and marched over the bilinear height surface with
empty-space skipping (a pyramid of block maxima), then refined by bisection; photometry, cast
shadows (computed on the DEM grid and sampled where each ray lands) and the sensor model are
those of :mod:`synth.render`, with the emission angle taken from the actual view ray.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nacbase.errors import InputError
from synth.render import (Sun, _check_heights, bounce_field, cast_shadow_mask, check_render_inputs,
                          cos_incidence, default_exposure, quantise, reflectance, surface_normals)

#: Block sizes (DEM pixels) of the max-height pyramid used to skip empty space along rays.
_BLOCKS = (4, 16, 64, 256)
#: Longest fine step near the surface, in DEM pixels (horizontal) or pixel sizes (vertical).
_FINE_STEP_PX = 0.5
_BISECTIONS = 6
_MAX_ITER = 20000

# World ENU -> NED (north, east, down) and body (forward, right, down) -> camera (x, y, z).
_ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_BODY_TO_CAM = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """Pinhole camera. ``K`` 3x3 intrinsics (pixel-centre convention, principal point
    ``((W-1)/2, (H-1)/2)`` for :meth:`from_pose`), ``R`` 3x3 rotation world -> camera,
    ``position`` (3,) camera centre in world metres; a world point X maps to camera
    ``R @ (X - position)``."""

    K: np.ndarray
    R: np.ndarray
    position: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        K, R, c = (np.asarray(v, dtype=np.float64) for v in (self.K, self.R, self.position))
        if K.shape != (3, 3) or R.shape != (3, 3) or c.shape != (3,):
            raise InputError(f"camera: K and R must be 3x3 and position (3,), got {K.shape}, "
                             f"{R.shape}, {c.shape}")
        if not (np.all(np.isfinite(K)) and np.all(np.isfinite(R)) and np.all(np.isfinite(c))):
            raise InputError("camera: K, R and position must be finite")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise InputError("camera: R must be a proper rotation matrix")
        if int(self.width) < 1 or int(self.height) < 1:
            raise InputError(f"camera: image size {self.width}x{self.height} must be positive")
        object.__setattr__(self, "K", _readonly(K))
        object.__setattr__(self, "R", _readonly(R))
        object.__setattr__(self, "position", _readonly(c))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @classmethod
    def from_pose(cls, position, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, hfov_deg=100.0,
                  width=640, height=480) -> "PinholeCamera":
        """Camera from a position (world metres) and attitude in degrees.

        Zero attitude is nadir: looking straight down, image up = north, image right = east.
        The attitude is the aerospace Z-Y-X sequence on a body frame (forward = image up,
        right = image right, down = optical axis): first ``yaw`` about the vertical, clockwise
        seen from above (yaw 90: image up = east), then ``pitch`` about the body right axis
        (positive tilts the optical axis forward, towards image up), then ``roll`` about the
        body forward axis (positive tilts the optical axis towards image left). Square pixels,
        ``fx = fy = (width / 2) / tan(hfov / 2)``.
        """
        hfov = float(hfov_deg)
        if not 0.0 < hfov < 180.0:
            raise InputError(f"hfov_deg {hfov_deg!r}: must be between 0 and 180 degrees")
        w, h = int(width), int(height)
        if w < 1 or h < 1:
            raise InputError(f"camera image size {width}x{height}: must be positive")
        f = (w / 2.0) / math.tan(math.radians(hfov) / 2.0)
        K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
        y, p, r = (math.radians(float(a)) for a in (yaw_deg, pitch_deg, roll_deg))
        rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
        ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
        rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
        body_to_ned = rz @ ry @ rx
        R = _BODY_TO_CAM @ body_to_ned.T @ _ENU_TO_NED
        pos = np.asarray(position, dtype=np.float64)
        if pos.shape != (3,):
            raise InputError(f"camera position: expected (x, y, z) metres, got shape {pos.shape}")
        return cls(K, R, pos, w, h)

    def project(self, points_world) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) metres -> (xy (N, 2) pixels, depth (N,) camera z metres).
        Points behind the camera (depth <= 0) get NaN pixels."""
        p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3) - self.position
        R, K = self.R, self.K
        pc = [R[i, 0] * p[:, 0] + R[i, 1] * p[:, 1] + R[i, 2] * p[:, 2] for i in range(3)]
        z = pc[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = [K[i, 0] * pc[0] + K[i, 1] * pc[1] + K[i, 2] * pc[2] for i in range(3)]
            xy = np.stack([uv[0] / uv[2], uv[1] / uv[2]], axis=1)
        xy[~(z > 0)] = np.nan
        return xy, z

    def unproject(self, xy, depth) -> np.ndarray:
        """Pixels (N, 2) with camera-z depths (N,) metres -> world points (N, 3) metres."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        d = np.asarray(depth, dtype=np.float64).reshape(-1)
        rays = self.ray_directions(xy)
        return self.position + rays * d[:, None]

    def ray_directions(self, xy=None) -> np.ndarray:
        """World vectors (N, 3) per unit camera depth through pixels ``xy`` (N, 2); all pixel
        centres in row-major order when ``xy`` is None. ``position + depth * ray`` is the point
        at that depth."""
        if xy is None:
            yy, xx = np.mgrid[0:self.height, 0:self.width]
            xy = np.stack([xx.ravel(), yy.ravel()], axis=1)
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        kinv = np.linalg.inv(self.K)
        # Explicit 3x3 products: BLAS matmul on (N, 3) arrays is slow under thread contention.
        cam = [kinv[i, 0] * xy[:, 0] + kinv[i, 1] * xy[:, 1] + kinv[i, 2] for i in range(3)]
        cam = [c / cam[2] for c in cam]
        rt = self.R.T
        return np.stack([rt[i, 0] * cam[0] + rt[i, 1] * cam[1] + rt[i, 2] * cam[2]
                         for i in range(3)], axis=1)

    def as_dict(self) -> dict:
        """Plain JSON-ready dict (K, R, position as nested lists, width, height)."""
        return {"K": self.K.tolist(), "R": self.R.tolist(), "position": self.position.tolist(),
                "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict) -> "PinholeCamera":
        """Inverse of :meth:`as_dict`."""
        try:
            return cls(np.asarray(d["K"]), np.asarray(d["R"]), np.asarray(d["position"]),
                       int(d["width"]), int(d["height"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"camera record: missing or malformed field ({exc})") from None


def _bilinear(field: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Sample ``field`` (H, W) or (H, W, C) at fractional ``(col, row)``, clamped to the grid.
    NaNs in the four neighbours propagate."""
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


def raycast(heights, pixel_size, camera: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
    """Cast one ray per pixel centre onto the bilinear height surface.

    Returns ``depth`` float32 (H, W) camera-z metres (NaN where the ray leaves the DEM or enters
    it below the surface at its edge) and ``points`` float64 (H, W, 3) world metres (NaN alike).
    """
    h, ps = _check_heights(heights, pixel_size)
    if not isinstance(camera, PinholeCamera):
        raise InputError(f"camera: expected a PinholeCamera, got {type(camera).__name__}")
    rows, cols = h.shape
    rays = camera.ray_directions()
    o = camera.position
    hmin, hmax = float(h.min()), float(h.max())
    lo = np.array([0.0, -(rows - 1) * ps, hmin - 1e-3])
    hi = np.array([(cols - 1) * ps, 0.0, hmax + 1e-3])
    t_start, t_end = _box_interval(o, rays, lo, hi)
    depth = np.full(len(rays), np.nan)
    pyramid = _max_pyramid(h)
    # Per-ray constants, in DEM pixels per metre of depth so lookups need no division.
    cx, cy = o[0] / ps, -o[1] / ps
    vx, vy, vz = rays[:, 0] / ps, -rays[:, 1] / ps, rays[:, 2]
    speed_h = np.hypot(vx, vy)
    fine = _FINE_STEP_PX / np.maximum(speed_h, np.abs(vz) / ps)

    def gap_at(sel, t):
        col, row = cx + vx[sel] * t, cy + vy[sel] * t
        return o[2] + vz[sel] * t - _bilinear(h, col, row), col, row

    with np.errstate(divide="ignore"):
        inv_drop = np.where(vz < 0, -1.0 / vz, np.inf)  # depth per metre of descent
        inv_speed = 1.0 / speed_h  # depth per DEM pixel of horizontal travel
    levels = [(int(b).bit_length() - 1, m.shape[1], m.ravel(), (b - 1)) for b, m in pyramid]
    act = np.nonzero(t_start <= t_end)[0]
    t = t_start[act]
    gap, col, row = gap_at(act, t)
    # Rays that enter the DEM box through its side below the surface see no data.
    keep = gap > 0
    act, t, col, row, gap = act[keep], t[keep], col[keep], row[keep], gap[keep]
    found = []  # (ray index, depth above surface, gap there, depth below, gap there)
    for _ in range(_MAX_ITER):
        if act.size == 0:
            break
        z = o[2] + vz[act] * t
        step = fine[act]
        idr = inv_drop[act]
        reach = inv_speed[act]
        ri = np.clip(row, 0, rows - 1).astype(np.int64)
        ci = np.clip(col, 0, cols - 1).astype(np.int64)
        with np.errstate(invalid="ignore"):
            for shift, width, top_flat, move in levels:
                top = top_flat[(ri >> shift) * width + (ci >> shift)]
                safe = np.minimum((z - top) * idr, move * reach)
                step = np.where(z > top, np.maximum(step, safe), step)
        te = t_end[act]
        t_new = np.minimum(t + step, te)
        gap_new, col_n, row_n = gap_at(act, t_new)
        hit = gap_new <= 0
        if hit.any():
            found.append((act[hit], t[hit], gap[hit], t_new[hit], gap_new[hit]))
        keep = ~hit & (t_new < te)
        act, t, col, row, gap = (act[keep], t_new[keep], col_n[keep], row_n[keep],
                                 gap_new[keep])
    if found:
        idx, a, ga, b, gb = (np.concatenate(x) for x in zip(*found))
        for _ in range(_BISECTIONS):
            mid = 0.5 * (a + b)
            gm = gap_at(idx, mid)[0]
            below = gm <= 0
            b, gb = np.where(below, mid, b), np.where(below, gm, gb)
            a, ga = np.where(below, a, mid), np.where(below, ga, gm)
        # The bracket is tiny now: the surface is linear across it.
        frac = np.clip(ga / np.where(ga - gb > 0, ga - gb, 1.0), 0.0, 1.0)
        depth[idx] = a + frac * (b - a)
    points = o + rays * depth[:, None]
    shape = (camera.height, camera.width)
    return depth.reshape(shape).astype(np.float32), points.reshape(shape + (3,))


def nadir_position(heights, pixel_size, x, y, altitude=3000.0) -> np.ndarray:
    """Camera centre (3,) world metres at map point ``(x, y)`` (metres, X east, Y north) and
    ``altitude`` metres above the terrain directly below (bilinear height at that point)."""
    h, ps = _check_heights(heights, pixel_size)
    col, row = float(x) / ps, -float(y) / ps
    if not (0 <= col <= h.shape[1] - 1 and 0 <= row <= h.shape[0] - 1):
        raise InputError(f"camera position ({x}, {y}) m: outside the DEM extent "
                         f"(0..{(h.shape[1] - 1) * ps} east, {-(h.shape[0] - 1) * ps}..0 north)")
    ground = float(_bilinear(h, np.array([col]), np.array([row]))[0])
    return np.array([float(x), float(y), ground + float(altitude)])


@dataclass
class PerspectiveRender:
    """Result of :func:`render_perspective`, all (H, W) of the camera image.

    ``image`` uint8/uint16; ``radiance`` float32 relative I/F before the sensor model (0 where
    invalid); ``depth`` float32 camera-z metres, NaN = no terrain; ``shadow`` bool, True = no
    direct sunlight (cast or self shadow) on valid pixels; ``valid`` bool, the ray hit terrain;
    ``camera`` the camera; ``exposure`` the radiance mapped to full scale.
    """

    image: np.ndarray
    radiance: np.ndarray
    depth: np.ndarray
    shadow: np.ndarray
    valid: np.ndarray
    camera: PinholeCamera
    exposure: float = 1.0


def render_perspective(heights, pixel_size, camera, sun, photometry="lunar_lambert",
                       shadows=True, bounce=0.0, gain=1.0, noise_std=0.0, dtype="uint8",
                       exposure=None, seed=None, albedo=None, photons_full_scale=None,
                       hits: tuple[np.ndarray, np.ndarray] | None = None) -> PerspectiveRender:
    """Render a DEM through a pinhole camera.

    Photometry, shadows, bounce light and sensor model as :func:`synth.render.render_ortho`;
    the emission and phase angles come from each pixel's view ray, the normal, albedo, cast
    shadow (bilinear mask >= 0.5) and bounce light are sampled on the DEM grid where the ray
    lands. ``exposure=None`` uses :func:`synth.render.default_exposure` of the whole DEM, so all
    poses over one DEM under one sun share it. ``hits``: the ``(depth, points)`` that
    :func:`raycast` returned for this DEM and camera, to skip casting the rays again when one
    pose is rendered under several suns.
    """
    h, ps, alb = check_render_inputs(heights, pixel_size, sun, photometry, bounce, gain, noise_std, dtype,
                                     exposure, photons_full_scale, albedo)
    if hits is None:
        depth, points = raycast(h, ps, camera)
    else:
        depth, points = (np.asarray(a) for a in hits)
        shape = (camera.height, camera.width)
        if depth.shape != shape or points.shape != shape + (3,):
            raise InputError(f"hits: expected depth {shape} and points {shape + (3,)} from "
                             f"raycast, got {depth.shape} and {points.shape}")
    valid = np.isfinite(depth)
    pts = points[valid]
    col, row = pts[:, 0] / ps, -pts[:, 1] / ps
    normals = surface_normals(h, ps)
    n = _bilinear(normals, col, row).astype(np.float64)
    n[:, 1] *= -1.0  # image axes (y down) -> world (y north)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    s = sun.vector_world()
    view = camera.position - pts
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    cos_i = n[:, 0] * s[0] + n[:, 1] * s[1] + n[:, 2] * s[2]
    cos_e = np.einsum("ij,ij->i", n, view)
    phase = np.degrees(np.arccos(np.clip(view[:, 0] * s[0] + view[:, 1] * s[1]
                                         + view[:, 2] * s[2], -1.0, 1.0)))
    rad = reflectance(cos_i, cos_e, phase, photometry)
    if alb is not None:
        rad = rad * _bilinear(alb, col, row)
    shade = cos_i <= 0
    if shadows or bounce > 0:
        cast = cast_shadow_mask(h, ps, sun) if shadows else np.zeros(h.shape, bool)
        if shadows:
            shade |= _bilinear(cast.astype(np.float32), col, row) >= 0.5
    rad = np.where(shade, np.float32(0.0), rad).astype(np.float32)
    if bounce > 0:
        grid_direct = _grid_direct(normals, sun, photometry, alb, cast)
        extra = _bilinear(bounce_field(grid_direct, bounce), col, row)
        if alb is not None:
            extra = extra * _bilinear(alb, col, row)
        rad = rad + extra.astype(np.float32)
    if exposure is None:
        exposure = default_exposure(h, ps, sun, photometry, alb, normals=normals)
    shape = (camera.height, camera.width)
    radiance = np.zeros(shape, np.float32)
    radiance[valid] = rad
    shadow = np.zeros(shape, bool)
    shadow[valid] = shade
    image = quantise(radiance, exposure, gain, noise_std, dtype, seed, photons_full_scale)
    image[~valid] = 0
    return PerspectiveRender(image, radiance, depth, shadow, valid, camera, float(exposure))


def _grid_direct(normals, sun: Sun, photometry: str, albedo, cast) -> np.ndarray:
    """Direct nadir radiance on the DEM grid with shadows, the source of bounce light."""
    cos_i = cos_incidence(normals, sun)
    rad = reflectance(cos_i, normals[..., 2], 90.0 - sun.elevation_deg, photometry)
    if albedo is not None:
        rad = rad * albedo
    rad[(cos_i <= 0) | cast] = 0.0
    return rad


def correspondences(depth0, cam0: PinholeCamera, cam1: PinholeCamera, depth1=None, xy0=None,
                    depth_tol=0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Map pixels of view 0 into view 1 through depth and pose.

    ``depth0`` float (H0, W0) camera-z metres of view 0 (NaN = no terrain); ``xy0`` (N, 2)
    pixels of view 0 (default: every pixel centre with finite depth, row-major), sampled
    bilinearly in ``depth0``. Returns ``(xy0, xy1, visible)``: ``xy1`` (N, 2) pixels in view 1
    (NaN where undefined) and ``visible`` (N,) bool: finite depth, in front of camera 1, inside
    its image, and when ``depth1`` is given not occluded: the depth of view 1 at ``xy1`` agrees
    with the point's camera-1 depth within ``depth_tol`` (relative).
    """
    d0 = np.asarray(depth0, dtype=np.float64)
    if d0.shape != (cam0.height, cam0.width):
        raise InputError(f"depth0: shape {d0.shape} does not match camera 0 "
                         f"({cam0.height}, {cam0.width})")
    if depth1 is not None:
        depth1 = np.asarray(depth1, dtype=np.float64)
        if depth1.shape != (cam1.height, cam1.width):
            raise InputError(f"depth1: shape {depth1.shape} does not match camera 1 "
                             f"({cam1.height}, {cam1.width})")
    if not math.isfinite(depth_tol) or depth_tol <= 0:
        raise InputError(f"depth_tol {depth_tol!r}: must be a positive fraction")
    if xy0 is None:
        rr, cc = np.nonzero(np.isfinite(d0))
        xy0 = np.stack([cc, rr], axis=1).astype(np.float64)
        z0 = d0[rr, cc]
    else:
        xy0 = np.asarray(xy0, dtype=np.float64).reshape(-1, 2)
        inside0 = ((xy0[:, 0] >= 0) & (xy0[:, 0] <= cam0.width - 1)
                   & (xy0[:, 1] >= 0) & (xy0[:, 1] <= cam0.height - 1))
        z0 = np.where(inside0, _bilinear(d0, xy0[:, 0], xy0[:, 1]), np.nan)
    good = np.isfinite(z0)
    xy1 = np.full_like(xy0, np.nan)
    visible = np.zeros(len(xy0), bool)
    if good.any():
        pts = cam0.unproject(xy0[good], z0[good])
        p1, z1 = cam1.project(pts)
        tol = 1e-6  # pixels: round-off must not drop the border pixels
        vis = ((z1 > 0) & (p1[:, 0] >= -tol) & (p1[:, 0] <= cam1.width - 1 + tol)
               & (p1[:, 1] >= -tol) & (p1[:, 1] <= cam1.height - 1 + tol))
        if depth1 is not None:
            d1 = np.full(len(z1), np.nan)
            d1[vis] = _bilinear(depth1, p1[vis, 0], p1[vis, 1])
            with np.errstate(invalid="ignore"):
                vis &= np.abs(d1 - z1) <= depth_tol * z1
        xy1[good] = p1
        visible[good] = vis
    return xy0, xy1, visible
