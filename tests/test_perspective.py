"""Perspective renderer: camera model (synth.camera), ray casting (synth.raycast), agreement with
ortho, view-to-view mapping (synth.view_mapping)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.ndimage import binary_dilation, gaussian_filter

from nacbase.errors import InputError
from synth.camera import PinholeCamera
from synth.perspective import PerspectiveRender, render_perspective
from synth.raycast import bilinear_clamped, nadir_position, raycast
from synth.render import Sun, render_ortho
from synth.view_mapping import correspondences

PS = 10.0
SMALL = dict(hfov_deg=60.0, width=160, height=120)


def _smooth_terrain(n=256, seed=5, relief=120.0):
    rng = np.random.default_rng(seed)
    h = gaussian_filter(rng.normal(size=(n, n)), 10.0, mode="wrap")
    return (h / h.std() * relief / 4).astype(np.float32)


def _centre(n):
    return (n - 1) / 2 * PS, -(n - 1) / 2 * PS


def test_nadir_pose_axes():
    cam = PinholeCamera.from_pose([1000.0, -1000.0, 3000.0])
    np.testing.assert_allclose(cam.R, [[1, 0, 0], [0, -1, 0], [0, 0, -1]], atol=1e-12)
    f = 320 / math.tan(math.radians(50))
    np.testing.assert_allclose(cam.K, [[f, 0, 319.5], [0, f, 239.5], [0, 0, 1]])
    pts = np.array([[1000.0, -1000.0, 0.0], [1100.0, -1000.0, 0.0], [1000.0, -900.0, 0.0]])
    xy, z = cam.project(pts)
    np.testing.assert_allclose(xy[0], [319.5, 239.5])
    np.testing.assert_allclose(z, 3000.0)
    assert xy[1, 0] > 319.5 and xy[2, 1] < 239.5  # east is right, north is up
    # yaw 90: image up is east; positive pitch looks forward (north at yaw 0)
    xy, _ = PinholeCamera.from_pose([1000.0, -1000.0, 3000.0], yaw_deg=90).project(pts[1:2])
    assert xy[0, 1] < 239.5 and abs(xy[0, 0] - 319.5) < 1e-9
    axis = PinholeCamera.from_pose([0, 0, 0], pitch_deg=30).R[2]  # optical axis in world
    np.testing.assert_allclose(axis, [0, math.sin(math.radians(30)), -math.cos(math.radians(30))],
                               atol=1e-12)
    axis = PinholeCamera.from_pose([0, 0, 0], roll_deg=30).R[2]
    assert axis[0] < -0.49  # positive roll looks towards image left (west)


def test_project_unproject_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(5):
        yaw, pitch, roll = rng.uniform(-60, 60, 3)
        cam = PinholeCamera.from_pose(rng.uniform(-500, 500, 3) + [0, 0, 3000], yaw, pitch, roll)
        xy = rng.uniform([0, 0], [639, 479], (50, 2))
        depth = rng.uniform(100, 5000, 50)
        pts = cam.unproject(xy, depth)
        xy2, d2 = cam.project(pts)
        np.testing.assert_allclose(xy2, xy, atol=1e-7)
        np.testing.assert_allclose(d2, depth, rtol=1e-12)
        back = PinholeCamera.from_dict(cam.as_dict())
        np.testing.assert_array_equal(back.R, cam.R)


def test_camera_validation():
    with pytest.raises(InputError, match="hfov"):
        PinholeCamera.from_pose([0, 0, 0], hfov_deg=180)
    with pytest.raises(InputError, match="rotation"):
        PinholeCamera(np.eye(3), 2 * np.eye(3), np.zeros(3), 10, 10)
    with pytest.raises(InputError, match="outside"):
        nadir_position(np.zeros((8, 8), np.float32), PS, 500.0, 0.0)


def test_nadir_over_flat_plane_matches_ortho_footprint():
    """Nadir camera over a flat textured plane sees the ortho render scaled by altitude / f."""
    n = 200
    rng = np.random.default_rng(1)
    albedo = (1.0 + 0.5 * gaussian_filter(rng.normal(size=(n, n)), 3.0) * 8).astype(np.float32)
    albedo = np.clip(albedo, 0.1, None)
    h = np.full((n, n), 50.0, np.float32)
    sun = Sun(40, 25)
    x0, y0 = _centre(n)
    pos = nadir_position(h, PS, x0, y0, altitude=1200.0)
    assert pos[2] == pytest.approx(1250.0)
    cam = PinholeCamera.from_pose(pos, **SMALL)
    pr = render_perspective(h, PS, cam, sun, photometry="lambert", albedo=albedo, exposure=1.0)
    assert isinstance(pr, PerspectiveRender) and pr.valid.all()
    np.testing.assert_allclose(pr.depth, 1200.0, rtol=1e-5)
    ortho = render_ortho(h, PS, sun, photometry="lambert", albedo=albedo, exposure=1.0)
    # Ground footprint of the camera: metres per image pixel = altitude / f.
    f = cam.K[0, 0]
    assert 2 * 1200.0 * math.tan(math.radians(30)) == pytest.approx(160 * 1200.0 / f)
    yy, xx = np.mgrid[0:120, 0:160].astype(np.float64)
    gx = pos[0] + (xx - cam.K[0, 2]) * 1200.0 / f
    gy = pos[1] - (yy - cam.K[1, 2]) * 1200.0 / f
    expect = bilinear_clamped(ortho.radiance, (gx / PS).ravel(), (-gy / PS).ravel()).reshape(120, 160)
    np.testing.assert_allclose(pr.radiance, expect, rtol=1e-4, atol=1e-6)
    assert pr.radiance.std() > 0.05 * pr.radiance.mean()  # the texture is really there


def test_emission_angle_from_view_ray():
    """Lommel-Seeliger on a flat plane: 2 mu0 / (mu0 + mu), mu = cosine of each ray's nadir angle."""
    n = 200
    h = np.zeros((n, n), np.float32)
    sun = Sun(0, 30)
    cam = PinholeCamera.from_pose(nadir_position(h, PS, *_centre(n), altitude=1000.0), **SMALL)
    pr = render_perspective(h, PS, cam, sun, photometry="lommel_seeliger", exposure=1.0)
    rays = cam.ray_directions().reshape(120, 160, 3)
    mu = -rays[..., 2] / np.linalg.norm(rays, axis=-1)
    mu0 = 0.5
    np.testing.assert_allclose(pr.radiance, 2 * mu0 / (mu0 + mu), rtol=1e-5)
    assert pr.radiance[0, 0] > pr.radiance[60, 80]  # oblique view: brighter limb


def test_raycast_hits_surface_and_sky_is_invalid():
    h = _smooth_terrain(256)
    pos = nadir_position(h, PS, *_centre(256), altitude=800.0)
    # The view spans 52-98 deg from nadir: the top rows look above the horizon.
    cam = PinholeCamera.from_pose(pos, pitch_deg=75.0, **SMALL)
    depth, pts = raycast(h, PS, cam)
    valid = np.isfinite(depth)
    assert valid.any() and not valid[0].any()
    p = pts[valid]
    surf = bilinear_clamped(h, p[:, 0] / PS, -p[:, 1] / PS)
    assert np.abs(p[:, 2] - surf).max() < 0.05
    r = render_perspective(h, PS, cam, Sun(0, 10))
    assert (r.image[~r.valid] == 0).all() and not r.shadow[~r.valid].any()
    assert np.isnan(r.depth[~r.valid]).all()


def test_shadows_and_determinism():
    n = 160
    h = np.zeros((n, n), np.float32)
    h[:, 90:] = 60.0  # a wall facing west; the sun in the east puts its foot in shadow
    sun = Sun(90, 20)
    cam = PinholeCamera.from_pose(nadir_position(h, PS, 80 * PS, -80 * PS, 1000.0), **SMALL)
    a = render_perspective(h, PS, cam, sun, noise_std=0.02, seed=3)
    b = render_perspective(h, PS, cam, sun, noise_std=0.02, seed=3)
    assert a.image.tobytes() == b.image.tobytes()
    assert (a.radiance[a.shadow] == 0).all() and a.shadow.any()
    # Shadow strip west of the wall: 60 m / tan 20 deg = 165 m wide on the ground.
    _, pts = raycast(h, PS, cam)
    gx = pts[..., 0][a.shadow & (pts[..., 2] < 1.0)]
    width = 89 * PS - gx.min()
    assert abs(width - 60.0 / math.tan(math.radians(20))) < 2 * PS
    lit = render_perspective(h, PS, cam, sun, bounce=0.05)
    np.testing.assert_array_equal(lit.shadow, render_perspective(h, PS, cam, sun).shadow)
    assert (lit.radiance[lit.shadow & lit.valid] > 0).all()
    off = render_perspective(h, PS, cam, sun, shadows=False)
    assert off.shadow.sum() < a.shadow.sum()
    again = render_perspective(h, PS, cam, sun, noise_std=0.02, seed=3, hits=raycast(h, PS, cam))
    assert again.image.tobytes() == a.image.tobytes()
    with pytest.raises(InputError, match="hits"):
        render_perspective(h, PS, cam, sun, hits=(a.depth[:5], pts))


def test_two_views_warp_into_each_other():
    """Same DEM, same sun, two poses: warping view 1 by depth + pose reproduces view 0."""
    n = 256
    h = _smooth_terrain(n)
    sun = Sun(120, 25)
    x0, y0 = _centre(n)
    cam0 = PinholeCamera.from_pose(nadir_position(h, PS, x0, y0, 1500.0), **SMALL)
    p1 = cam0.position + [150.0, -100.0, 0.0]
    cam1 = PinholeCamera.from_pose(p1, yaw_deg=15.0, pitch_deg=10.0, roll_deg=-8.0, **SMALL)
    # Lambert does not depend on the view, so a point is equally bright in both views.
    kw = dict(photometry="lambert", exposure=1.0)
    r0 = render_perspective(h, PS, cam0, sun, **kw)
    r1 = render_perspective(h, PS, cam1, sun, **kw)
    xy0, xy1, vis = correspondences(r0.depth, cam0, cam1, depth1=r1.depth)
    assert vis.mean() > 0.5
    shade1 = binary_dilation(r1.shadow | ~r1.valid, iterations=2)
    i0 = xy0.astype(int)
    keep = vis.copy()
    keep[vis] &= ~r0.shadow[i0[vis, 1], i0[vis, 0]]
    i1 = np.rint(xy1[keep]).astype(int)
    keep[keep] &= ~shade1[i1[:, 1], i1[:, 0]]
    assert keep.sum() > 5000
    warped = bilinear_clamped(r1.radiance, xy1[keep, 0], xy1[keep, 1])
    ref = r0.radiance[i0[keep, 1], i0[keep, 0]]
    err = np.abs(warped - ref)
    scale = np.percentile(ref, 95)
    assert np.median(err) < 0.005 * scale
    assert np.percentile(err, 99) < 0.05 * scale
    # A wrong pose breaks it: the check above can fail.
    _, bad, vb = correspondences(r0.depth, cam0, cam1, xy0=xy0[keep] + [0.0, 3.0])
    ok = vb & np.isfinite(bad).all(axis=1)
    wrong = np.abs(bilinear_clamped(r1.radiance, bad[ok, 0], bad[ok, 1]) - ref[ok])
    assert np.median(wrong) > 3 * np.median(err)


def test_correspondences_identity_and_occlusion():
    h = _smooth_terrain(128)
    cam = PinholeCamera.from_pose(nadir_position(h, PS, *_centre(128), 800.0), **SMALL)
    depth, _ = raycast(h, PS, cam)
    xy0, xy1, vis = correspondences(depth, cam, cam, depth1=depth)
    np.testing.assert_allclose(xy1, xy0, atol=1e-6)
    assert vis.all()
    # A depth map of view 1 that is much nearer everywhere means everything is occluded.
    _, _, vis2 = correspondences(depth, cam, cam, depth1=depth * 0.5)
    assert not vis2.any()
    with pytest.raises(InputError, match="depth0"):
        correspondences(depth[:10], cam, cam)
