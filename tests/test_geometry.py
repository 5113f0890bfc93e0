"""Robust transform estimation (nacmosaic.transforms), warping into the grid (nacmosaic.warp), and
pairwise registration (nacmosaic.register)."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio
from affine import Affine
from scipy.ndimage import gaussian_filter

from nacbase.errors import InputError
from nacmosaic.frames import open_frame
from nacmosaic.grid import mosaic_grid
from nacmosaic.match.base import get_matcher
from nacmosaic.overlap import footprint, overlap_pairs
from nacmosaic.register import RegistrationConfig, register_pair
from nacmosaic.transforms import MODELS, apply, check_model, estimate, fit, residuals, spread_points
from nacmosaic.warp import warp_to_grid


def _true(model):
    h = np.eye(3)
    h[:2, 2] = (12.5, -7.25)
    if model in ("similarity", "affine", "homography"):
        a, s = np.deg2rad(2.0), 1.01
        h[:2, :2] = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    if model in ("affine", "homography"):
        h[0, 1] += 0.01
    if model == "homography":
        h[2, :2] = (2e-5, -1e-5)
    return h


@pytest.mark.parametrize("model", MODELS)
def test_estimate_recovers_each_model_despite_outliers(model):
    rng = np.random.default_rng(1)
    p0 = rng.uniform(0, 500, (300, 2))
    h = _true(model)
    p1 = apply(h, p0) + rng.normal(0, 0.2, p0.shape)
    out = rng.random(300) < 0.3
    p1[out] = rng.uniform(0, 500, (out.sum(), 2))
    est, inl = estimate(p0, p1, model, threshold=1.0)
    assert est is not None
    assert inl[~out].mean() > 0.95 and inl[out].mean() < 0.05
    grid = np.stack(np.meshgrid(np.linspace(0, 500, 6), np.linspace(0, 500, 6)), -1).reshape(-1, 2)
    assert np.abs(apply(est, grid) - apply(h, grid)).max() < 0.2


def test_estimate_gives_up_on_noise_and_too_few_points():
    rng = np.random.default_rng(2)
    h, inl = estimate(rng.uniform(0, 100, (3, 2)), rng.uniform(0, 100, (3, 2)), "homography")
    assert h is None and not inl.any()
    h, inl = estimate(rng.uniform(0, 500, (200, 2)), rng.uniform(0, 500, (200, 2)), "translation", 1.0)
    assert h is None or inl.sum() < 10
    with pytest.raises(InputError, match="^model 'spline'"):
        check_model("spline")


def test_fit_and_residuals_are_exact_on_clean_points():
    p0 = np.array([[0, 0], [10, 0], [0, 10], [10, 10], [5, 3.0]])
    for model in MODELS:
        h = _true(model)
        est = fit(p0, apply(h, p0), model)
        assert residuals(est, p0, apply(h, p0)).max() < 1e-6


def _texture(shape, seed=0):
    rng = np.random.default_rng(seed)
    t = gaussian_filter(rng.normal(size=shape), 2.0) + 0.5 * gaussian_filter(rng.normal(size=shape), 6.0)
    t = (t - t.min()) / (t.max() - t.min())
    return (t * 230 + 10).astype(np.uint8)


def _crop_tif(path, big, col, row, w, h, error_px=(0.0, 0.0)):
    """A crop of ``big`` at (col, row) written with its transform off by ``error_px``."""
    true = Affine(1.0, 0, 500000.0, 0, -1.0, 5000000.0) @ Affine.translation(col, row)
    with rasterio.open(path, "w", driver="GTiff", width=w, height=h, count=1, dtype="uint8",
                       crs="EPSG:32610", transform=true @ Affine.translation(*error_px)) as ds:
        ds.write(big[row:row + h, col:col + w], 1)
    return open_frame(path)


def test_spread_points_is_farthest_point_sampling():
    """The same picks, in any case (ties included), as the plain definition: start at the point
    nearest the mean, then always take the point farthest from all taken so far."""
    def plain(pts, n):
        chosen = [int(np.argmin(np.linalg.norm(pts - pts.mean(0), axis=1)))]
        dist = np.linalg.norm(pts - pts[chosen[0]], axis=1)
        for _ in range(n - 1):
            chosen.append(int(np.argmax(dist)))
            dist = np.minimum(dist, np.linalg.norm(pts - pts[chosen[-1]], axis=1))
        return sorted(chosen)

    rng = np.random.default_rng(0)
    for seed in range(5):
        pts = np.round(np.random.default_rng(seed).normal(size=(1500, 2)) * [40, 2000])  # a band, with ties
        assert spread_points(pts, 120).tolist() == plain(pts, 120)
    pts = rng.uniform(0, 100, (50, 2))
    assert spread_points(pts, 80).tolist() == list(range(50))  # fewer points than asked: all of them
    picked = pts[spread_points(pts, 4)]
    assert np.linalg.norm(picked[:, None] - picked[None], axis=2)[np.triu_indices(4, 1)].min() > 30


def test_warp_to_grid_pull_moves_content(tmp_path):
    big = _texture((200, 200))
    f = _crop_tif(tmp_path / "a.tif", big, 0, 0, 200, 200)
    g = mosaic_grid([f])
    pull = np.array([[1.0, 0, 3.0], [0, 1.0, -2.0], [0, 0, 1.0]])
    w = warp_to_grid(f, g, 20, 30, 50, 40, pull=pull)
    assert w.valid.all()
    assert np.array_equal(w.values, big[28:68, 23:73].astype(np.float32))
    dec = warp_to_grid(f, g, 0, 0, 50, 50, decimation=4.0)
    assert dec.values.shape == (50, 50)
    assert np.allclose(dec.values, big.reshape(50, 4, 50, 4).mean(axis=(1, 3)), atol=0.6)


def test_register_pair_recovers_a_known_shift(tmp_path):
    big = _texture((420, 520), seed=3)
    a = _crop_tif(tmp_path / "a.tif", big, 0, 0, 300, 400)
    b = _crop_tif(tmp_path / "b.tif", big, 200, 10, 300, 400, error_px=(6.4, -3.3))
    g = mosaic_grid([a, b], margin_m=20)
    (pair,) = overlap_pairs([footprint(a, g), footprint(b, g)], margin_px=20)
    cfg = RegistrationConfig(model="translation", working_size=200, min_short_side=32)  # coarse, then refine
    r = register_pair(a, b, g, pair.window, get_matcher("sift"), cfg)
    assert r.accepted, r.reason
    assert r.decimation > 1
    # b's content sits (6.4, -3.3) px off in its input placement: p_b = p_a + error.
    assert np.allclose(r.h[:2, 2], (6.4, -3.3), atol=0.1)
    assert np.allclose(np.median(r.points_j - r.points_i, axis=0), (6.4, -3.3), atol=0.1)
    assert r.rms < 0.5 and r.inliers >= 25


def test_refine_passes_remove_the_learned_matchers_pull_toward_its_cells(tmp_path):
    """LoFTR's fine stage pulls matches toward their 8 px coarse cell by a share of the offset, so
    a pair matched once at full resolution lands 0.3-0.8 px off (measured with the shipped
    weights); a second round on the pre-warped frame starts near zero offset and lands within
    0.1 px."""
    from nacbase.errors import NacMosaicError

    try:
        matcher = get_matcher("loftr")
    except NacMosaicError as err:
        pytest.skip(f"learned matcher not installed: {err}")
    big = _texture((420, 520), seed=3)
    a = _crop_tif(tmp_path / "a.tif", big, 0, 0, 300, 400)
    b = _crop_tif(tmp_path / "b.tif", big, 200, 10, 300, 400, error_px=(2.7, 3.6))
    g = mosaic_grid([a, b], margin_m=20)
    (pair,) = overlap_pairs([footprint(a, g), footprint(b, g)], margin_px=20)
    r = register_pair(a, b, g, pair.window, matcher, RegistrationConfig(model="translation"))
    assert r.accepted, r.reason
    assert r.decimation == 1.0  # matched at full resolution: round 2 is the only pre-warped one
    assert np.abs(r.h[:2, 2] - (2.7, 3.6)).max() < 0.15


def test_register_pair_rejects_unrelated_images(tmp_path):
    a = _crop_tif(tmp_path / "a.tif", _texture((200, 200), seed=4), 0, 0, 200, 200)
    b = _crop_tif(tmp_path / "b.tif", _texture((260, 300), seed=5), 100, 0, 200, 200)
    g = mosaic_grid([a, b])
    (pair,) = overlap_pairs([footprint(a, g), footprint(b, g)], margin_px=10)
    r = register_pair(a, b, g, pair.window, get_matcher("sift"), RegistrationConfig())
    assert not r.accepted and "inliers" in r.reason


def test_warp_reprojects_a_frame_from_another_crs(tmp_path):
    big = _texture((120, 160), seed=6)
    a = _crop_tif(tmp_path / "a.tif", big, 0, 0, 160, 120)
    # The same pixels in a CRS whose false easting is 1 km, and at half the resolution.
    shifted = "+proj=tmerc +lat_0=0 +lon_0=-123 +k=0.9996 +x_0=501000 +y_0=0 +datum=WGS84 +units=m +no_defs"
    with rasterio.open(tmp_path / "b.tif", "w", driver="GTiff", width=80, height=60, count=1, dtype="float32",
                       crs=shifted, transform=Affine(2.0, 0, 501000.0, 0, -2.0, 5000000.0)) as ds:
        ds.write(big.reshape(60, 2, 80, 2).mean(axis=(1, 3)).astype(np.float32), 1)
    b = open_frame(tmp_path / "b.tif")
    g = mosaic_grid([a, b])
    assert g.res == 1.0 and (g.width, g.height) == (160, 120)
    wa = warp_to_grid(a, g, 0, 0, 80, 60, decimation=2.0)
    wb = warp_to_grid(b, g, 0, 0, 80, 60, decimation=2.0)
    inner = (slice(2, -2), slice(2, -2))
    assert wb.valid[inner].all()
    assert np.allclose(wa.values[inner], wb.values[inner], atol=0.6)


def test_place_pair_recovers_a_shift_and_rejects_too_few_inliers():
    from nacmosaic.register import accept_pair, place_pair

    rng = np.random.default_rng(3)
    p0 = rng.uniform(0, 400, (200, 2))
    p1 = p0 + (7.5, -3.25) + rng.normal(0, 0.1, p0.shape)
    h1 = place_pair(p0, p1, (0, 0, 400, 400), (0, 0, 400, 400))
    assert h1 is not None
    # frame 1's correction maps its points back onto frame 0's
    assert np.abs(apply(h1, p1) - p0).mean() < 0.1
    config = RegistrationConfig()
    assert place_pair(p0[:20], p1[:20], (0, 0, 400, 400), (0, 0, 400, 400), config) is None
    verdict = accept_pair(np.eye(3), p0[:20], p0[:20], config)
    assert not verdict.accepted and verdict.short_of_inliers and "too few inliers (20 < 25)" in verdict.reason
    far = accept_pair(_true("translation"), p0, apply(_true("translation"), p0), config, max_shift_px=5,
                      shift_at=(200, 200))
    assert not far.accepted and "exceeds the search margin" in far.reason
