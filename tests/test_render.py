"""Orthographic renderer: photometry formulas, cast shadows, sensor model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nacbase.errors import InputError, NacMosaicError
from synth.render import (PHOTOMETRY, OrthoRender, Sun, cast_shadow_mask, default_exposure,
                          lunar_lambert_weight, reflectance, render_ortho, surface_normals)

PS = 10.0


def _flat(n=16):
    return np.full((n, n), 123.0, np.float32)


def _bumps(n=96, seed=3):
    """Smooth random terrain: a sum of gaussian bumps and pits, metres."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
    h = np.zeros((n, n), np.float32)
    for _ in range(25):
        cx, cy = rng.uniform(0, n, 2)
        s = rng.uniform(3, 12)
        h += rng.uniform(-60, 60) * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
    return h


def test_sun_validation_and_vector():
    s = Sun(-90, 30)
    assert s.azimuth_deg == 270.0
    assert Sun(720.0, 0).azimuth_deg == 0.0
    for bad in (-0.1, 90.5, float("nan")):
        with pytest.raises(InputError, match="elevation"):
            Sun(0, bad)
    v = Sun(90, 0).vector_image()  # sun in the east: +x
    np.testing.assert_allclose(v, [1, 0, 0], atol=1e-12)
    v = Sun(0, 30).vector_image()  # sun in the north: image up, -y
    np.testing.assert_allclose(v, [0, -math.cos(math.radians(30)), 0.5], atol=1e-12)
    assert issubclass(InputError, NacMosaicError)


def test_normals_of_tilted_plane():
    yy, xx = np.mgrid[0:8, 0:8].astype(np.float32)
    h = 0.5 * xx * PS  # rises to the east with slope 0.5
    n = surface_normals(h, PS)
    expect = np.array([-0.5, 0.0, 1.0]) / math.sqrt(1.25)
    np.testing.assert_allclose(n[4, 4], expect, atol=1e-6)
    h2 = 0.5 * yy * PS  # rises to the south (row grows down) so the normal tilts north (-y)
    np.testing.assert_allclose(surface_normals(h2, PS)[4, 4], [0, -0.5 / math.sqrt(1.25),
                                                                  1 / math.sqrt(1.25)], atol=1e-6)


@pytest.mark.parametrize("model", PHOTOMETRY)
def test_flat_plane_follows_model_formula(model):
    for el in (1.0, 5.0, 20.0, 45.0, 80.0):
        r = render_ortho(_flat(), PS, Sun(30, el), photometry=model, exposure=1.0, dtype="uint16")
        mu0 = math.sin(math.radians(el))
        ls = 2 * mu0 / (mu0 + 1)
        g = 90.0 - el
        L = min(1.0, max(0.0, 1 - 0.019 * g + 2.42e-4 * g * g - 1.46e-6 * g ** 3))
        expect = {"lambert": mu0, "lommel_seeliger": ls, "lunar_lambert": L * ls + (1 - L) * mu0}
        np.testing.assert_allclose(r.radiance, expect[model], rtol=1e-5)
        np.testing.assert_array_equal(r.image, np.uint16(round(expect[model] * 65535)))
        assert not r.shadow.any()


def test_reflectance_zero_when_unlit_and_mcewen_weight():
    assert float(reflectance(-0.2, 1.0, 30.0)) == 0.0
    assert float(reflectance(0.0, 1.0, 30.0, "lommel_seeliger")) == 0.0
    assert float(lunar_lambert_weight(0.0)) == 1.0
    assert 0.35 < float(lunar_lambert_weight(60.0)) < 0.45  # McEwen's curve near 0.4 at 60 deg
    with pytest.raises(InputError, match="photometry"):
        reflectance(0.5, 1.0, 30.0, "phong")


@pytest.mark.parametrize("model", PHOTOMETRY)
def test_slope_facing_sun_is_brighter(model):
    # A ridge running north-south: west flank faces a western sun.
    xx = np.arange(32, dtype=np.float32)
    h = np.tile(-np.abs(xx - 16) * 3.0, (32, 1))
    r = render_ortho(h, PS, Sun(270, 20), photometry=model, exposure=1.0, shadows=False)
    west, east = r.radiance[16, 8], r.radiance[16, 24]
    assert west > 1.2 * east > 0


@pytest.mark.parametrize("az", [0.0, 90.0, 180.0, 270.0, 45.0, 135.0])
@pytest.mark.parametrize("el", [10.0, 25.0, 45.0, 70.0])
def test_step_shadow_length(az, el):
    """A wall of height h, normal to the sun, shadows exactly the pixels within h / tan(el)."""
    height, n = 40.0, 80
    expect = height / math.tan(math.radians(el))  # metres
    sun = Sun(az, el)
    v = sun.vector_image()
    # For cardinal and diagonal suns the sun line from a pixel centre meets other pixel centres
    # every `step` pixels (1 or sqrt 2), so the exact shadow of the sampled DEM is known.
    cell = np.rint(np.array([v[0], v[1]]) / max(abs(v[0]), abs(v[1])))
    step = float(np.hypot(*cell))
    d = cell / step
    yy, xx = np.mgrid[0:n, 0:n]
    along = (xx - n // 2) * d[0] + (yy - n // 2) * d[1]  # pixels towards the sun
    h = np.where(along >= 0, height, 0.0).astype(np.float32)
    m = cast_shadow_mask(h, PS, sun)
    assert not m[along >= 0].any()
    across = np.abs(-(xx - n // 2) * d[1] + (yy - n // 2) * d[0])
    low = (along < 0) & (across < n / 4)
    dist = np.ceil(-along / step - 1e-9) * step * PS  # metres to the first raised pixel
    assert m[low].any()
    length = dist[low & m].max()
    assert expect - step * PS - 1e-6 <= length <= expect + 1e-6, (length, expect)
    sure = low & (np.abs(dist - expect) > 1e-3)
    np.testing.assert_array_equal(m[sure], dist[sure] < expect)


@pytest.mark.parametrize("az", [12.0, 33.0, 100.0, 200.0, 250.0, 300.0])
@pytest.mark.parametrize("el", [10.0, 25.0, 45.0])
def test_step_shadow_length_any_azimuth(az, el):
    """Off-axis suns: digital lines lie within half a pixel of the true sun line."""
    n, height = 100, 40.0
    sun = Sun(az, el)
    v = sun.vector_image()
    d = np.array([v[0], v[1]]) / math.hypot(v[0], v[1])
    yy, xx = np.mgrid[0:n, 0:n]
    along = (xx - n // 2) * d[0] + (yy - n // 2) * d[1]
    h = np.where(along >= 0, height, 0.0).astype(np.float32)
    m = cast_shadow_mask(h, PS, sun)
    low = (along < 0) & (np.abs(-(xx - n // 2) * d[1] + (yy - n // 2) * d[0]) < n / 4)
    expect = height / math.tan(math.radians(el)) / PS  # pixels
    length = -along[low & m].min()
    assert abs(length - expect) <= 1.0, (length, expect)
    assert m[low & (-along < expect - 2.0)].all()
    assert not m[low & (-along > expect + 1.0)].any()


def test_shadow_rotates_with_azimuth():
    # A tall pillar in the middle: its shadow points away from the sun.
    n = 61
    h = np.zeros((n, n), np.float32)
    h[28:33, 28:33] = 200.0
    for az, (dx, dy) in {0: (0, 1), 90: (-1, 0), 180: (0, -1), 270: (1, 0)}.items():
        m = cast_shadow_mask(h, PS, Sun(az, 30))
        ys, xs = np.nonzero(m)
        assert len(xs) > 20
        cx, cy = xs.mean() - 30, ys.mean() - 30
        assert cx * dx + cy * dy > 8 and abs(cx * dy - cy * dx) < 1.0
    m0 = cast_shadow_mask(h, PS, Sun(0, 30))
    m90 = cast_shadow_mask(h, PS, Sun(90, 30))
    # Turning the map by 90 deg clockwise turns the shadow with it.
    np.testing.assert_array_equal(np.rot90(m0, -1), m90)


def test_elevation_0_flat_plane_is_dark_but_not_cast_shadowed():
    assert not cast_shadow_mask(_flat(), PS, Sun(45, 0)).any()
    r = render_ortho(_flat(), PS, Sun(45, 0), exposure=1.0)
    assert r.shadow.all() and (r.image == 0).all()


def test_elevation_90_no_cast_shadows():
    h = _bumps()
    assert not cast_shadow_mask(h, PS, Sun(0, 90)).any()
    assert cast_shadow_mask(h, PS, Sun(0, 5)).any()
    r = render_ortho(h, PS, Sun(0, 90), exposure=1.0)
    assert not r.shadow.any()


def test_shadow_flag_bounce_and_mask():
    h = _bumps()
    sun = Sun(200, 8)
    r = render_ortho(h, PS, sun, exposure=1.0)
    assert isinstance(r, OrthoRender) and r.image.dtype == np.uint8
    assert r.shadow.any() and (r.radiance[r.shadow] == 0).all()
    assert (r.radiance[~r.shadow] > 0).all()
    no_cast = render_ortho(h, PS, sun, shadows=False, exposure=1.0)
    assert no_cast.shadow.sum() < r.shadow.sum()
    lit_mean = r.radiance[~r.shadow].mean()
    b = render_ortho(h, PS, sun, bounce=0.05, exposure=1.0)
    assert (b.radiance[r.shadow] > 0).all()
    assert b.radiance[r.shadow].max() < 0.2 * lit_mean
    np.testing.assert_array_equal(b.shadow, r.shadow)


def test_default_exposure_is_shared_and_saturates_few_pixels():
    h = _bumps()
    sun = Sun(100, 3)
    e = default_exposure(h, PS, sun)
    a = render_ortho(h, PS, sun)
    b = render_ortho(h, PS, sun, shadows=False)
    assert a.exposure == pytest.approx(e) and b.exposure == pytest.approx(e)
    lit = ~a.shadow
    assert 0 < np.mean(a.image[lit] == 255) < 0.02


def test_noise_is_deterministic_by_seed():
    h = _bumps(48)
    kw = dict(noise_std=0.02, photons_full_scale=5000.0, exposure=0.5)
    a = render_ortho(h, PS, Sun(10, 20), seed=7, **kw)
    b = render_ortho(h, PS, Sun(10, 20), seed=7, **kw)
    c = render_ortho(h, PS, Sun(10, 20), seed=8, **kw)
    clean = render_ortho(h, PS, Sun(10, 20), exposure=0.5)
    assert a.image.tobytes() == b.image.tobytes()
    assert a.image.tobytes() != c.image.tobytes()
    diff = a.image.astype(float) - clean.image
    assert 2.0 < diff[~a.shadow].std() < 12.0  # ~0.02 * 255 read noise plus shot noise


def test_gain_and_dtype():
    h = _flat()
    a = render_ortho(h, PS, Sun(0, 30), photometry="lambert", exposure=1.0, gain=1.5,
                     dtype="uint16")
    assert a.image.dtype == np.uint16 and int(a.image[0, 0]) == round(0.75 * 65535)


@pytest.mark.parametrize("kwargs, word", [
    (dict(photometry="hapke"), "photometry"), (dict(dtype="float32"), "dtype"),
    (dict(gain=0.0), "gain"), (dict(noise_std=-1.0), "noise_std"),
    (dict(exposure=-2.0), "exposure"), (dict(bounce=2.0), "bounce"),
    (dict(albedo=np.ones((3, 3))), "albedo")])
def test_bad_options_raise_input_error(kwargs, word):
    with pytest.raises(InputError, match=word):
        render_ortho(_flat(), PS, Sun(0, 10), **kwargs)


def test_bad_heights_raise_input_error():
    with pytest.raises(InputError, match="heights"):
        render_ortho(np.zeros(5), PS, Sun(0, 10))
    bad = _flat()
    bad[2, 2] = np.nan
    with pytest.raises(InputError, match="NaN"):
        cast_shadow_mask(bad, PS, Sun(0, 10))
    with pytest.raises(InputError, match="pixel_size"):
        render_ortho(_flat(), 0.0, Sun(0, 10))
