"""Orthographic renderer: photometry, cast shadows on exact sun lines, solar disk, sensor model."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.ndimage import label, map_coordinates

from nacbase.errors import InputError, NacMosaicError
from synth.render import (PHOTOMETRY, OrthoRender, Sun, cast_shadow_mask, default_exposure,
                          lunar_lambert_weight, reflectance, render_ortho, sunlit_fraction,
                          surface_normals)
from synth.shadows import SUN_RADIUS_DEG, disk_fraction_above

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


# --- Cast shadows at sub-pixel precision, and the solar disk -----------------------------------

AZIMUTHS = np.arange(0.0, 360.0, 15.0) + 1.3  # off the cardinal and diagonal lines


def _sun_axes(sun):
    """Unit (dx, dy) towards the sun and the unit across it, image axes."""
    v = sun.vector_image()
    d = np.array([v[0], v[1]]) / math.hypot(v[0], v[1])
    return d, np.array([-d[1], d[0]])


def _ray_march_margin(h, sun, step=0.2, rim=1):
    """Reference horizon margin (metres) of every pixel: the highest rise of the terrain above
    the sun line through the pixel centre, marched in ``step`` px along the exact sun direction
    over the bilinear surface of the grid, continued ``rim`` pixels by linear extrapolation as
    the renderer does (0: the grid alone). -inf where the ray leaves that at once."""
    n0, n1 = h.shape
    hp = np.pad(h.astype(np.float64), 1, mode="reflect", reflect_type="odd")
    d, _ = _sun_axes(sun)
    tan = math.tan(math.radians(sun.elevation_deg))
    yy, xx = np.mgrid[0:n0, 0:n1].astype(np.float64)
    best = np.full(h.shape, -np.inf)
    for s in np.arange(step, math.hypot(n0, n1) + 2, step):
        x, y = xx + s * d[0], yy + s * d[1]
        ok = (x >= -rim) & (x <= n1 - 1 + rim) & (y >= -rim) & (y <= n0 - 1 + rim)
        if not ok.any():
            break
        z = map_coordinates(hp, [y[ok] + 1, x[ok] + 1], order=1)
        best[ok] = np.maximum(best[ok], z - h[ok] - s * PS * tan)
    return best


def test_tilted_plane_near_grazing_has_no_shadow_rows_at_any_azimuth():
    """The sliver bug: a pixel tested on a line up to half a pixel off its own, by an offset
    that is the same along a whole row, reads a plane sloping across the sun as higher or lower
    by up to ``lateral slope x pixel``; near grazing that flipped whole rows into shadow."""
    n, el = 48, 3.0
    tan = math.tan(math.radians(el))
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
    for az in np.arange(0.0, 360.0, 7.5) + 0.7:
        d, p = _sun_axes(Sun(az, el))
        along, across = xx * d[0] + yy * d[1], xx * p[0] + yy * p[1]
        lit = ((0.9 * tan * along + 0.4 * across) * PS).astype(np.float32)  # faces the sun
        assert not cast_shadow_mask(lit, PS, Sun(az, el)).any(), az
        dark = ((1.1 * tan * along + 0.4 * across) * PS).astype(np.float32)  # rises past grazing
        # (border pixels on the sun side have only the one-pixel continuation to shade them)
        assert cast_shadow_mask(dark, PS, Sun(az, el))[1:-1, 1:-1].all(), az


def _smooth_terrain(n, seed=5):
    """Smooth relief (gaussian hills and pits of 6-14 px) on a plane tilted across suns, metres."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
    h = 3.0 * xx - 2.0 * yy
    for _ in range(12):
        cx, cy = rng.uniform(0, n, 2)
        s = rng.uniform(6, 14)
        h += rng.uniform(-40, 40) * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
    return h.astype(np.float32)


@pytest.mark.parametrize("el", [3.0, 10.0])
def test_cast_shadow_matches_exact_ray_march_at_any_azimuth(el):
    """Every pixel agrees with a fine ray march along its own exact sun line, except where the
    terrain clears the line by less than the two interpolations (bilinear surface, linear across
    one pixel) can disagree, bounded by the largest second difference (0.65 m here). The old
    digital lines got 2.5 % of these pixels wrong, by up to 11 m; the exact lines 0.1 %."""
    n = 48
    h = _smooth_terrain(n)
    hd = h.astype(np.float64)
    mixed = np.diff(np.diff(hd, axis=0), axis=1)
    tol = max(np.abs(np.diff(hd, 2, axis=0)).max(), np.abs(np.diff(hd, 2, axis=1)).max(), np.abs(mixed).max())
    wrong_total = 0
    for az in AZIMUTHS:
        sun = Sun(az, el)
        got = cast_shadow_mask(h, PS, sun)
        ref = _ray_march_margin(h, sun)
        # Pixels whose answer hangs on the one-pixel continuation at the grid's edge are only
        # approximate there (their bracketing lines leave the grid first): left out.
        edge = (ref > 0) != (_ray_march_margin(h, sun, rim=0) > 0)
        wrong = (got != (ref > 0)) & ~edge
        assert wrong.mean() < 0.01 and edge.mean() < 0.1, (az, wrong.sum(), edge.sum())
        assert not (wrong & (np.abs(ref) > tol)).any(), (az, np.abs(ref[wrong]).max(), tol)
        wrong_total += int(wrong.sum())
    assert wrong_total < 0.003 * h.size * len(AZIMUTHS)


def test_shadow_of_a_smooth_hill_is_one_clean_region_at_any_azimuth():
    """A round hill on flat ground: at every azimuth its cast shadow is one region without
    holes or stray rows, of the same area, and its far edge is where the sun line grazing the
    hill's profile meets the ground."""
    n, el, height, sigma = 96, 6.0, 30.0, 5.0
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
    c = n / 2 - 0.5 + np.array([0.3, -0.2])  # off the pixel grid
    h = (height * np.exp(-((xx - c[0]) ** 2 + (yy - c[1]) ** 2) / (2 * sigma ** 2))).astype(np.float32)
    # Tip of the shadow on the axis, pixels behind the centre: max_s h(s) - (s + x) tan(el) = 0.
    s = np.linspace(-4 * sigma, 4 * sigma, 40001)
    prof = height * np.exp(-s * s / (2 * sigma ** 2))
    tan = math.tan(math.radians(el))
    tip = float(np.max((prof - s * PS * tan) / (PS * tan)))
    areas = []
    for az in AZIMUTHS:
        sun = Sun(az, el)
        cast = cast_shadow_mask(h, PS, sun)
        assert label(cast)[1] == 1, az
        assert label(~cast)[1] == 1, az
        d, p = _sun_axes(sun)
        along, across = (xx - c[0]) * d[0] + (yy - c[1]) * d[1], (xx - c[0]) * p[0] + (yy - c[1]) * p[1]
        on_axis = cast & (np.abs(across) < 0.5)
        # (pixels of a one-pixel band along the axis sit up to 1.4 px apart along it)
        assert abs(-along[on_axis].min() - tip) < 1.5, (az, -along[on_axis].min(), tip)
        areas.append(float(np.sum(1.0 - sunlit_fraction(h, PS, sun))))
    assert np.ptp(areas) < 0.05 * np.mean(areas), areas  # old digital lines: 14 %, exact: 4 %


def test_disk_fraction_above():
    np.testing.assert_allclose(disk_fraction_above([-2.0, -1.0, 0.0, 1.0, 3.0]), [1, 1, 0.5, 0, 0])
    u = np.linspace(-1, 1, 11)
    np.testing.assert_allclose(disk_fraction_above(u) + disk_fraction_above(-u), 1.0)
    # A line at half a radius above the centre leaves the segment (pi/3 - sqrt(3)/4) / pi.
    assert float(disk_fraction_above(0.5)) == pytest.approx((math.pi / 3 - math.sqrt(3) / 4) / math.pi)


@pytest.mark.parametrize("az", [90.0, 33.0, 200.0])
def test_penumbra_behind_a_wall_is_the_visible_share_of_the_disk(az):
    """Behind a wall of height z at distance x the horizon stands at atan(z / x): the lit share
    is the disk above it, from 0 at x = z / tan(el + r) to 1 at x = z / tan(el - r)."""
    n, height, el = 200, 20.0, 2.0
    sun = Sun(az, el)
    d, p = _sun_axes(sun)
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
    along, across = (xx - n // 2) * d[0] + (yy - n // 2) * d[1], (xx - n // 2) * p[0] + (yy - n // 2) * p[1]
    h = np.where(along >= 0, height, 0.0).astype(np.float32)  # a plateau behind the line along = 0
    frac = sunlit_fraction(h, PS, sun)
    near = (along < -2) & (np.abs(across) < n / 6)
    x = -along[near]  # pixels to the plateau's edge along the exact sun line

    def share(dist_px):
        return disk_fraction_above((np.degrees(np.arctan(height / (dist_px * PS))) - el) / SUN_RADIUS_DEG)

    # The sampled step is a staircase of pixel centres with one-pixel ramps between them: along
    # the sun line its edge lies within 1.5 px of along = 0.
    lo, hi = share(x - 1.5), share(x + 1.5)
    assert np.all((frac[near] >= lo - 0.02) & (frac[near] <= hi + 0.02))
    assert np.mean(np.abs(frac[near] - share(x))) < 0.03
    inner, outer = (height / math.tan(math.radians(el + s * SUN_RADIUS_DEG)) / PS for s in (1, -1))
    assert inner == pytest.approx(50.5, abs=0.1) and outer == pytest.approx(66.1, abs=0.1)  # 16 px wide
    f = frac[near]
    assert np.all(f[x < inner - 1.5] == 0) and np.all(f[x > outer + 1.5] == 1)
    assert np.all((f[(x > inner + 1.5) & (x < outer - 1.5)] > 0) & (f[(x > inner + 1.5) & (x < outer - 1.5)] < 1))


def test_sun_disk_is_default_and_point_sun_keeps_a_hard_edge():
    h = _bumps()
    sun = Sun(150, 3)
    soft = render_ortho(h, PS, sun, exposure=1.0)
    hard = render_ortho(h, PS, sun, exposure=1.0, sun_disk=False)
    assert set(np.unique(hard.sunlit)) <= {0.0, 1.0}
    np.testing.assert_array_equal(hard.sunlit == 0, cast_shadow_mask(h, PS, sun))
    partial = (soft.sunlit > 0) & (soft.sunlit < 1)
    assert partial.mean() > 0.01  # at 3 deg the penumbra is wide
    # The penumbra is lit (a share of the sun): only the umbra and slopes facing away are
    # shadow. Direct light scales with the visible share.
    flat_n = render_ortho(h, PS, sun, exposure=1.0, shadows=False)
    np.testing.assert_array_equal(soft.shadow[partial], flat_n.shadow[partial])
    np.testing.assert_allclose(soft.radiance[partial], flat_n.radiance[partial] * soft.sunlit[partial], rtol=1e-5)
    # Penumbra only adds light at the edge of shadows (the disk's top shows before its centre
    # does) and takes some away where the point sun's centre just clears the horizon.
    assert (soft.sunlit[hard.shadow & ~soft.shadow] > 0).all()
    assert soft.sunlit[~hard.shadow].min() < 1.0
    np.testing.assert_array_equal(soft.shadow, (soft.sunlit == 0) | flat_n.shadow)


def test_sun_below_its_own_radius_on_flat_ground():
    """At elevation 0 a flat plain hides the lower half of the disk."""
    f = sunlit_fraction(_flat(32), PS, Sun(45, 0.0))
    np.testing.assert_allclose(f[4:-4, 4:-4], 0.5, atol=0.02)
    assert (sunlit_fraction(_flat(32), PS, Sun(45, 5.0)) == 1).all()
