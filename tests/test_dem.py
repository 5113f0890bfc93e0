"""Procedural DEM generator: determinism, grid, relief statistics, crater SFD and morphology."""

import dataclasses

import numpy as np
import pyproj
import pytest

from nacbase.errors import InputError
from synth.craters import (Craters, crater_shape, cumulative_density, sample_craters, stamp_crater,
                           stamp_craters)
from synth.dem import Dem, generate_dem
from synth.dem_config import PRESETS, DemConfig
from synth.relief import fractal_relief

FLAT = DemConfig(relief_rms_m=0.0, basin_count=0, massif_count=0, crater_density=0.0)


def _radial(heights, x, y):
    rows, cols = np.indices(heights.shape)
    return np.hypot(cols - x, rows - y)


def _rms_slope_deg(h, px):
    s = np.diff(h, axis=1) / px
    return np.degrees(np.arctan(np.sqrt(np.mean(s * s))))


def test_same_seed_same_bytes_different_seed_differs():
    a = generate_dem((128, 96), 10.0, seed=7)
    b = generate_dem((128, 96), 10.0, seed=7)
    c = generate_dem((128, 96), 10.0, seed=8)
    assert a.heights.tobytes() == b.heights.tobytes()
    assert a.heights.tobytes() != c.heights.tobytes()
    assert np.abs(a.heights - c.heights).mean() > 1.0


def test_grid_dtype_transform_and_crs():
    dem = generate_dem((96, 160), pixel_size=2.0, seed=1, config="nac")
    assert isinstance(dem, Dem)
    assert dem.heights.shape == (96, 160) and dem.heights.dtype == np.float32
    assert dem.pixel_size == 2.0 and dem.valid is None
    assert np.isfinite(dem.heights).all()
    # Pixel-corner transform centred on the CRS origin, north up.
    t = dem.transform
    assert (t.a, t.e, t.b, t.d) == (2.0, -2.0, 0.0, 0.0)
    assert t @ (80, 48) == pytest.approx((0.0, 0.0))
    crs = pyproj.CRS.from_wkt(dem.crs)
    assert crs.equals(pyproj.CRS.from_user_input("IAU_2015:30135"))
    moved = generate_dem((96, 160), 2.0, seed=1, config="nac", crs=None, centre=(1000.0, -500.0))
    assert moved.crs is None and moved.transform @ (80, 48) == pytest.approx((1000.0, -500.0))
    assert moved.heights.tobytes() == dem.heights.tobytes()


def test_presets_exist_and_mare_is_smoother():
    assert {"highlands", "mare", "nac"} <= set(PRESETS)
    high = generate_dem((256, 256), 10.0, seed=3, config="highlands").heights
    mare = generate_dem((256, 256), 10.0, seed=3, config="mare").heights
    assert _rms_slope_deg(mare, 10.0) < 0.8 * _rms_slope_deg(high, 10.0)
    # Lunar-like roughness: a few to ~20 degrees RMS slope at 10 m baselines, not spiky noise.
    assert 3.0 < _rms_slope_deg(mare, 10.0) < _rms_slope_deg(high, 10.0) < 25.0


def test_bad_inputs_raise_input_error():
    with pytest.raises(InputError, match="preset"):
        generate_dem((32, 32), config="jupiter")
    with pytest.raises(InputError, match="shape"):
        generate_dem((0, 32))
    with pytest.raises(InputError, match="pixel size"):
        generate_dem((32, 32), pixel_size=-1.0)
    with pytest.raises(InputError, match="hurst"):
        DemConfig(hurst=1.2)
    with pytest.raises(InputError, match="degradation_range"):
        DemConfig(degradation_range=(0.5, 0.2))
    with pytest.raises(InputError, match="crs"):
        generate_dem((32, 32), crs="NOT_A_CRS:1")


def test_fractal_relief_scaling_law_and_amplitude():
    cfg = dataclasses.replace(FLAT, relief_rms_m=5.0, relief_scale_m=64.0, hurst=0.8,
                              max_wavelength_m=1e6)
    base, tex = fractal_relief((512, 512), 1.0, np.random.default_rng(0), cfg)
    h = base.astype(np.float64) + tex

    def nu(lag):
        return np.sqrt(0.5 * (np.mean((h[:, lag:] - h[:, :-lag]) ** 2) + np.mean((h[lag:] - h[:-lag]) ** 2)))

    # RMS height difference grows as lag^H (self-affine) and is of the configured size.
    assert nu(32) / nu(8) == pytest.approx(4 ** 0.8, rel=0.12)
    assert 0.5 * 5.0 < nu(64) < 1.2 * 5.0
    double = dataclasses.replace(cfg, relief_rms_m=10.0)
    b2, t2 = fractal_relief((512, 512), 1.0, np.random.default_rng(0), double)
    np.testing.assert_allclose(b2 + t2, 2 * h, rtol=1e-4, atol=1e-4)
    # The texture part holds only short wavelengths: it is rougher per unit height than the base.
    assert np.std(np.diff(tex, axis=1)) / tex.std() > 3 * np.std(np.diff(base, axis=1)) / base.std()


def test_crater_counts_follow_power_law():
    cfg = dataclasses.replace(FLAT, crater_density=0.5, sfd_slope=2.5, min_crater_px=3.0,
                              max_crater_diameter_m=2000.0)
    shape, px = (512, 512), 5.0
    cat = sample_craters(shape, px, np.random.default_rng(11), cfg)
    inside = cat.diameter[cat.inside(shape)]
    area = shape[0] * shape[1] * px * px
    for d in (15.0, 30.0, 60.0, 120.0):
        expected = (cumulative_density(d, cfg) - cumulative_density(2000.0, cfg)) * area
        count = int((inside >= d).sum())
        assert abs(count - expected) < 4 * np.sqrt(expected) + 2, (d, count, expected)
    # Maximum-likelihood slope of the cumulative power law (above the smallest diameter).
    d_min = 15.0
    sel = inside[inside >= d_min]
    b_hat = sel.size / np.log(sel / d_min).sum()
    assert b_hat == pytest.approx(2.5, rel=0.08)
    assert cat.diameter.min() >= 3.0 * px and cat.diameter.max() <= 0.5 * 512 * px
    assert ((cat.degradation >= 0) & (cat.degradation <= 0.9)).all()


def test_isolated_simple_crater_depth_rim_and_ejecta():
    px, d = 1.0, 80.0
    h = np.zeros((241, 241), np.float32)
    stamp_crater(h, 120.0, 120.0, d, px, degradation=0.0, config=FLAT)
    r = _radial(h, 120.0, 120.0) / (0.5 * d / px)
    rim = h[(r > 0.85) & (r < 1.15)].max()
    floor = h.min()
    assert (rim - floor) / d == pytest.approx(0.2, abs=0.02)
    assert rim == pytest.approx(0.04 * d, rel=0.25) and rim > 0
    assert floor < 0 and np.unravel_index(np.argmin(h), h.shape) == pytest.approx((120, 120), abs=2)
    # Ejecta: positive outside the rim, falling with distance, nothing beyond the ejecta extent.
    ring = [h[(r > a) & (r < a + 0.1)].mean() for a in (1.2, 1.5, 1.9)]
    assert ring[0] > ring[1] > ring[2] > 0
    assert np.all(h[r > 2.55] == 0)


def test_complex_crater_has_flat_floor_and_central_peak():
    d, px = 30000.0, 200.0
    shape = crater_shape(d, FLAT)
    assert shape["floor_frac"] > 0.2 and shape["peak"] > 0
    assert shape["depth"] / d < 0.15  # complex craters are shallower than simple bowls
    h = np.zeros((301, 301), np.float32)
    stamp_crater(h, 150.0, 150.0, d, px, config=FLAT)
    r = _radial(h, 150.0, 150.0) / (0.5 * d / px)
    floor_zone = h[(r > 0.2) & (r < 0.8 * shape["floor_frac"])]
    wall_zone = h[(r > shape["floor_frac"] + 0.1) & (r < 0.95)]
    assert floor_zone.std() < 0.1 * wall_zone.std()  # flat floor vs. rising walls
    assert h[150, 150] > floor_zone.mean() + 0.5 * shape["peak"]


def test_degraded_crater_is_shallower_and_softer():
    fresh = np.zeros((161, 161), np.float32)
    worn = np.zeros_like(fresh)
    stamp_crater(fresh, 80, 80, 60.0, 1.0, degradation=0.0, config=FLAT)
    stamp_crater(worn, 80, 80, 60.0, 1.0, degradation=0.9, config=FLAT)
    assert np.ptp(worn) < 0.6 * np.ptp(fresh)
    assert np.abs(np.diff(worn, axis=1)).max() < 0.6 * np.abs(np.diff(fresh, axis=1)).max()


def test_crater_superposes_on_slope_and_on_older_crater():
    rows, cols = np.indices((161, 161)).astype(np.float32)
    plane = 0.3 * cols - 0.1 * rows
    on_flat = np.zeros((161, 161), np.float32)
    on_plane = plane.copy()
    stamp_crater(on_flat, 80.0, 80.0, 40.0, 1.0, config=FLAT)
    stamp_crater(on_plane, 80.0, 80.0, 40.0, 1.0, config=FLAT)
    # The cavity is cut relative to the local (tilted) surface, not to a level plane.
    np.testing.assert_allclose(on_plane - plane, on_flat, atol=0.05 * 40 * 0.2)
    # A young crater on an old one's floor replaces the old floor inside its own rim.
    old = np.zeros((161, 161), np.float32)
    stamp_crater(old, 80.0, 80.0, 120.0, 1.0, config=FLAT)
    both = old.copy()
    stamp_crater(both, 80.0, 80.0, 30.0, 1.0, config=FLAT)
    young = np.zeros_like(old)
    stamp_crater(young, 80.0, 80.0, 30.0, 1.0, config=FLAT)
    r = _radial(old, 80.0, 80.0)
    inner = r < 10
    np.testing.assert_allclose(both[inner] - both[inner].mean(), young[inner] - young[inner].mean(),
                               atol=0.2)
    assert np.ptp(old[inner]) > 0.5  # the old floor was curved there


def test_batched_small_craters_match_single_stamping():
    px = 2.0
    x = np.array([20.3, 60.0, 101.7, 40.0])
    y = np.array([30.0, 90.5, 50.2, 120.0])
    d = np.array([8.0, 12.0, 30.0, 44.0])  # 4-22 px: the vectorised batch path
    deg = np.array([0.0, 0.3, 0.0, 0.6])
    cat = Craters(x=x, y=y, diameter=d, degradation=deg)
    bulk = np.zeros((150, 150), np.float32)
    stamp_craters(bulk, cat, px, FLAT)
    single = np.zeros_like(bulk)
    for i in range(4):
        stamp_crater(single, x[i], y[i], d[i], px, deg[i], FLAT)
    assert np.abs(bulk - single).max() < 0.08 * (0.2 * d.max())
    for i in range(4):
        assert bulk[int(round(y[i])), int(round(x[i]))] < -0.05 * d[i] * (1 - deg[i])


def test_generated_dem_contains_its_craters():
    cfg = dataclasses.replace(FLAT, crater_density=0.3, max_crater_diameter_m=400.0)
    dem = generate_dem((256, 256), 5.0, seed=4, config=cfg)
    h = dem.heights
    # Only craters shape this map: bowls below, rims above the mean, ejecta-free far field rare.
    assert h.min() < -0.1 * 400 * 0.2 and h.max() > 0
    assert _rms_slope_deg(h, 5.0) > 3.0
    fine = generate_dem((256, 256), 1.5, seed=4, config="nac").heights
    assert _rms_slope_deg(fine, 1.5) > 3.0
