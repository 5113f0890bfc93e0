"""Blending strategies and tiled compositing into a COG."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio
from affine import Affine
from scipy.ndimage import gaussian_filter, maximum_filter, minimum_filter

from nacmosaic.blend import BLENDERS, Multiband, collapse, fill_invalid, get_blender, laplacian_pyramid
from nacmosaic.compose import ComposeConfig, Placement, compose, to_dtype, write_cog
from nacbase.errors import InputError
from nacmosaic.frames import open_frame
from nacmosaic.grid import mosaic_grid


def _texture(shape, seed=0):
    rng = np.random.default_rng(seed)
    t = gaussian_filter(rng.normal(size=shape), 3.0)
    return ((t - t.min()) / (t.max() - t.min()) * 200 + 30).astype(np.float32)


def test_laplacian_pyramid_round_trip():
    img = _texture((100, 77))
    assert np.allclose(collapse(laplacian_pyramid(img, 4)), img, atol=1e-3)


def test_blenders_registry_and_errors():
    assert {"none", "feather", "multiband"} <= set(BLENDERS)
    with pytest.raises(InputError, match="^blend "):
        get_blender("median")


@pytest.mark.parametrize("name", ["none", "feather", "multiband"])
def test_identical_frames_blend_to_themselves(name):
    img = _texture((96, 128))
    w0 = np.ones_like(img)
    w0[:, 64:] = 0.2
    w1 = 1.2 - w0
    out, valid = get_blender(name)([img, img], [w0, w1])
    assert valid.all() and np.allclose(out, img, atol=1e-3)


def test_multiband_hides_a_brightness_step_but_keeps_detail():
    img = _texture((128, 192), seed=1)
    bright = img + 40.0
    # both frames cover the whole tile (as across an overlap); the seam runs down column 96
    w0 = np.full_like(img, 1e-6)
    w0[:, :96] = 1
    w1 = 1 - w0 + 2e-6
    hard, _ = get_blender("none")([img, bright], [w0, w1])
    soft, _ = get_blender("multiband", levels=5)([img, bright], [w0, w1])
    jump_hard = abs(hard[:, 96].mean() - hard[:, 95].mean())
    jump_soft = abs(soft[:, 96].mean() - soft[:, 95].mean())
    assert jump_hard > 35 and jump_soft < 5
    # Far from the seam each side keeps its own frame.
    assert np.allclose(soft[:, :20], img[:, :20], atol=2.0)
    assert np.allclose(soft[:, -20:], bright[:, -20:], atol=2.0)


def test_nodata_stays_nodata_and_fill_is_smooth():
    img = _texture((64, 64))
    valid = np.ones(img.shape, bool)
    valid[:, 40:] = False
    filled = fill_invalid(img, valid)
    assert np.array_equal(filled[valid], img[valid]) and np.isfinite(filled).all()
    w = valid.astype(np.float32)
    for name in BLENDERS:
        out, ok = get_blender(name)([img], [w])
        assert np.array_equal(ok, valid)
        assert np.allclose(out[valid], img[valid], atol=1e-2) and not out[~valid].any()


def test_to_dtype_keeps_nodata_distinct():
    vals = np.array([[0.2, 254.7, 300.0], [12.0, 5.0, 1.0]], np.float32)
    valid = np.array([[True, True, True], [False, True, True]])
    out = to_dtype(vals, valid, "uint8", 0)
    assert out.tolist() == [[1, 255, 255], [0, 5, 1]]


def _frame_file(path, data, x0):
    with rasterio.open(path, "w", driver="GTiff", width=data.shape[1], height=data.shape[0], count=1,
                       dtype="uint8", crs="EPSG:32610", transform=Affine(1.0, 0, x0, 0, -1.0, 0.0)) as ds:
        ds.write(data, 1)
    return open_frame(path)


@pytest.mark.parametrize("blend", ["multiband", "feather"])
def test_tiled_compose_equals_one_big_tile(tmp_path, blend):
    big = _texture((300, 500), seed=2).astype(np.uint8)
    a = _frame_file(tmp_path / "a.tif", big[:, :300], 0.0)
    b = _frame_file(tmp_path / "b.tif", np.clip(big[:, 200:].astype(int) + 20, 0, 255).astype(np.uint8), 200.0)
    g = mosaic_grid([a, b])
    pls = [Placement(f, np.eye(3), 1.0, 5.0, (x0, 0, x0 + 300, 300)) for f, x0 in ((a, 0), (b, 200))]
    outs = []
    for tile in (96, 1024):
        dst = tmp_path / f"m{tile}.tif"
        counts = compose(pls, g, dst, "uint8", 0, ComposeConfig(blend=blend, tile=tile))
        with rasterio.open(dst) as ds:
            outs.append(ds.read(1).astype(int))
        assert counts["tiles"] >= 1
    assert counts["tiles"] == 1
    assert np.abs(outs[0] - outs[1]).max() <= 1  # tiling is invisible
    # tiles composed on threads: the same bytes as one after another
    one, three = tmp_path / "t1.tif", tmp_path / "t3.tif"
    for dst, threads in ((one, 1), (three, 3)):
        compose(pls, g, dst, "uint8", 0, ComposeConfig(blend=blend, tile=96, threads=threads))
    with rasterio.open(one) as a_ds, rasterio.open(three) as b_ds:
        assert np.array_equal(a_ds.read(1), b_ds.read(1)) and np.array_equal(a_ds.read(1), outs[0])
    assert outs[1][:, :150].astype(float) == pytest.approx(big[:, :150].astype(float), abs=1.5)
    cog = tmp_path / "cog.tif"
    write_cog(tmp_path / "m96.tif", cog)
    with rasterio.open(cog) as ds:
        assert ds.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG" and ds.nodata == 0


@pytest.mark.parametrize("field,value", [("tile", 8), ("threads", 0), ("blend", "smudge")])
def test_compose_settings_name_the_bad_field(field, value):
    from nacbase.errors import ParameterError

    with pytest.raises(ParameterError) as err:
        ComposeConfig(**{field: value}).validate()
    assert err.value.parameter == field


def test_weights_keep_seams_off_shadows_and_edges():
    from nacmosaic.compose import _weights

    values = np.full((200, 200), 100.0, np.float32)
    values[:, 120:] = 0.0  # shadowed half
    valid = np.ones(values.shape, bool)
    valid[:, :10] = False
    w = _weights(values, valid, shadow_level=5.0, ramp=64.0, shadow_weight=0.05)
    assert not w[:, :10].any()
    assert w[100, 12] < 0.1 < w[100, 90]        # rises away from the nodata edge
    assert w[100, 170] < 0.1 * w[100, 90]       # shadow is avoided


def _if_frame_file(path, data, x0):
    """A float32 I/F frame (NaN = nodata) whose column 0 lies at map x = ``x0`` (1 m pixels)."""
    with rasterio.open(path, "w", driver="GTiff", width=data.shape[1], height=data.shape[0], count=1,
                       dtype="float32", nodata=float("nan"), crs="EPSG:32610",
                       transform=Affine(1.0, 0, x0, 0, -1.0, 0.0)) as ds:
        ds.write(data, 1)
    return open_frame(path)


def test_multiband_stays_within_the_contributing_inputs(tmp_path):
    # Polar I/F: black shadow (0.0) beside sharp bright rims (0.08); the right frame is 1.6x
    # brighter. A Laplacian pyramid rings at such edges: the mosaic went negative (issue 23).
    rng = np.random.default_rng(4)
    scene = np.zeros((256, 448), np.float32)
    for _ in range(60):
        r, c, s = rng.integers(0, 240), rng.integers(0, 430), rng.integers(3, 16)
        scene[r:r + s, c:c + s] = 0.08
    scene += 0.004 * _texture(scene.shape, seed=5) / 230.0
    left, right = scene[:, :288].copy(), scene[:, 160:] * np.float32(1.6)
    right[200:, :40] = np.nan  # a nodata corner inside the overlap
    a, b = _if_frame_file(tmp_path / "a.tif", left, 0.0), _if_frame_file(tmp_path / "b.tif", right, 160.0)
    g = mosaic_grid([a, b])
    pls = [Placement(f, np.eye(3), 1.0, 0.01, (x0, 0, x0 + w, 256))
           for f, x0, w in ((a, 0, 288), (b, 160, 288))]
    dst = tmp_path / "m.tif"
    compose(pls, g, dst, "float32", float("nan"), ComposeConfig(blend="multiband", tile=128))
    with rasterio.open(dst) as ds:
        out = ds.read(1)
    stack = np.full((2, *scene.shape), np.nan, np.float32)
    stack[0, :, :288], stack[1, :, 160:] = left, right
    # the bound: the inputs' range within the blend's reach (2**levels px) of each pixel
    reach = 2 * 2 ** Multiband().levels + 1
    lo = minimum_filter(np.nanmin(np.where(np.isnan(stack), np.inf, stack), axis=0), reach, mode="nearest")
    hi = maximum_filter(np.nanmax(np.where(np.isnan(stack), -np.inf, stack), axis=0), reach, mode="nearest")
    assert np.isfinite(out).all()
    assert (out >= lo).all() and (out <= hi).all(), (float((out - lo).min()), float((out - hi).max()))
    assert out.min() >= 0.0  # every input is >= 0: no negative I/F


@pytest.mark.parametrize("name", sorted(BLENDERS))
def test_a_frame_alone_blends_to_its_own_pixels(name):
    """What lets compositing skip weights and blending where one frame alone reaches a tile:
    every blender gives a lone frame's valid pixels back (to float32 round-off), whatever its
    holes, edges and shadows."""
    from nacmosaic.compose import _weights

    rng = np.random.default_rng(5)
    v = gaussian_filter(rng.normal(0, 1, (300, 260)), 3).astype(np.float32) * 400 + 1500
    valid = np.ones(v.shape, bool)
    valid[:, :70] = False
    valid[220:, :] = False
    valid[100:130, 150:190] = False
    v = np.where(valid, v, 0).astype(np.float32)
    w = _weights(v, valid, float(np.percentile(v[valid], 30)), 64.0, 0.05)
    out, ok = get_blender(name)([v], [w])
    assert (ok == valid).all()
    assert np.abs(out - v)[valid].max() < 0.01
