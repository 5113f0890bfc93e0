"""Perspective lunar renderer: a DEM seen through a :class:`synth.camera.PinholeCamera`.

Rays come from :func:`synth.raycast.raycast`; photometry, cast shadows (computed on the DEM grid
and sampled where each ray lands) and the sensor model are those of :mod:`synth.render`, with the
emission angle taken from the actual view ray. World frame (metres): X east, Y north, Z up; image
points are ``(x, y)`` pixels with (0, 0) the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nacbase.errors import InputError
from synth.camera import PinholeCamera
from synth.raycast import bilinear_clamped, raycast
from synth.render import (Sun, bounce_field, cast_shadow_mask, check_render_inputs, cos_incidence,
                          default_exposure, quantise, reflectance, surface_normals)

# A ray's landing point is in cast shadow when the bilinear cast-shadow mask there is at least
# this (the mask's own edge, half way between a shadowed and a lit grid node).
_SHADOW_COVER = 0.5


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
    :func:`synth.raycast.raycast` returned for this DEM and camera, to skip casting the rays
    again when one pose is rendered under several suns.
    """
    h, ps, alb = check_render_inputs(heights, pixel_size, sun, photometry, bounce, gain, noise_std, dtype,
                                     exposure, photons_full_scale, albedo)
    depth, points = _ray_hits(h, ps, camera, hits)
    valid = np.isfinite(depth)
    pts = points[valid]
    col, row = pts[:, 0] / ps, -pts[:, 1] / ps
    normals = surface_normals(h, ps)
    cos_i, cos_e, phase = _view_angles(normals, pts, col, row, camera, sun)
    rad = reflectance(cos_i, cos_e, phase, photometry)
    if alb is not None:
        rad = rad * bilinear_clamped(alb, col, row)
    shade, cast = _shade(h, ps, sun, cos_i, col, row, shadows, bounce)
    rad = np.where(shade, np.float32(0.0), rad).astype(np.float32)
    if bounce > 0:
        rad = rad + _bounce_at(normals, sun, photometry, alb, cast, bounce, col, row)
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


def _ray_hits(h: np.ndarray, ps: float, camera: PinholeCamera,
              hits: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
    """``(depth (H, W), points (H, W, 3))`` of the camera's rays: cast now, or the given ``hits``."""
    if hits is None:
        return raycast(h, ps, camera)
    depth, points = (np.asarray(a) for a in hits)
    shape = (camera.height, camera.width)
    if depth.shape != shape or points.shape != shape + (3,):
        raise InputError(f"hits: expected depth {shape} and points {shape + (3,)} from "
                         f"raycast, got {depth.shape} and {points.shape}")
    return depth, points


def _view_angles(normals: np.ndarray, pts: np.ndarray, col: np.ndarray, row: np.ndarray,
                 camera: PinholeCamera, sun: Sun) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per landing point (N,): cosine of incidence, cosine of emission towards the camera, and
    phase angle (deg); the normal is sampled bilinearly on the grid at (col, row)."""
    n = bilinear_clamped(normals, col, row).astype(np.float64)
    n[:, 1] *= -1.0  # image axes (y down) -> world (y north)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    s = sun.vector_world()
    view = camera.position - pts
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    cos_i = n[:, 0] * s[0] + n[:, 1] * s[1] + n[:, 2] * s[2]
    cos_e = np.einsum("ij,ij->i", n, view)
    phase = np.degrees(np.arccos(np.clip(view[:, 0] * s[0] + view[:, 1] * s[1]
                                         + view[:, 2] * s[2], -1.0, 1.0)))
    return cos_i, cos_e, phase


def _shade(h: np.ndarray, ps: float, sun: Sun, cos_i: np.ndarray, col: np.ndarray, row: np.ndarray,
           shadows: bool, bounce: float) -> tuple[np.ndarray, np.ndarray | None]:
    """``(shade (N,), cast)``: landing points without direct sun (self shadow, and cast shadow
    when ``shadows``), and the grid's cast-shadow mask (all False without ``shadows``) where
    bounce light needs it, else None."""
    shade = cos_i <= 0
    cast = None
    if shadows or bounce > 0:
        cast = cast_shadow_mask(h, ps, sun) if shadows else np.zeros(h.shape, bool)
        if shadows:
            shade |= bilinear_clamped(cast.astype(np.float32), col, row) >= _SHADOW_COVER
    return shade, cast


def _bounce_at(normals: np.ndarray, sun: Sun, photometry: str, albedo, cast: np.ndarray,
               bounce: float, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Bounce light (float32 (N,)) at the landing points, from the lit grid around them."""
    grid_direct = _grid_direct(normals, sun, photometry, albedo, cast)
    extra = bilinear_clamped(bounce_field(grid_direct, bounce), col, row)
    if albedo is not None:
        extra = extra * bilinear_clamped(albedo, col, row)
    return extra.astype(np.float32)


def _grid_direct(normals, sun: Sun, photometry: str, albedo, cast) -> np.ndarray:
    """Direct nadir radiance on the DEM grid with shadows, the source of bounce light."""
    cos_i = cos_incidence(normals, sun)
    rad = reflectance(cos_i, normals[..., 2], 90.0 - sun.elevation_deg, photometry)
    if albedo is not None:
        rad = rad * albedo
    rad[(cos_i <= 0) | cast] = 0.0
    return rad
