"""Perspective pair datasets: warping by depth + pose reproduces the other view, correspondences
avoid shadows and agree with synth.view_mapping, camera sampling, determinism and resume."""

import numpy as np
import pytest

from nacbase.errors import InputError, OutputError
from synth.camera import PinholeCamera
from synth.dataset import load_dataset
from synth.dem import generate_dem
from synth.ground_truth import bilinear, masked_shadow
from synth.persp_pairs import CAM0_SUN, FRAME_SUNS, PerspPairConfig, write_persp_pairs
from synth.view_mapping import correspondences

W, H = 96, 72


@pytest.fixture(scope="module")
def dem():
    return generate_dem((256, 256), pixel_size=10.0, seed=2)


def small_config(set_name="A", **kw):
    base = dict(width=W, height=H, altitude_m=500.0, max_translation_m=150.0, n_correspondences=48,
                frame_suns=((0.0, 4.0), (135.0, 6.0)))
    base.update(kw)
    return PerspPairConfig.for_set(set_name, **base)


def tree_bytes(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_protocol_constants():
    assert (CAM0_SUN.azimuth_deg, CAM0_SUN.elevation_deg) == (0.0, 4.0)
    assert len(FRAME_SUNS) == 24
    assert sorted({s.elevation_deg for s in FRAME_SUNS}) == [2, 4, 6]
    assert sorted({s.azimuth_deg for s in FRAME_SUNS}) == list(range(0, 360, 45))
    assert PerspPairConfig.for_set("b").max_angle_deg == 45 and PerspPairConfig.for_set("A").max_angle_deg == 15
    with pytest.raises(InputError, match="set_name"):
        PerspPairConfig.for_set("C")


def test_same_sun_views_warp_within_interpolation_error(dem, tmp_path):
    """Lambert photometry (view independent) and one sun: image1 sampled at the ground-truth
    location of each cam0 pixel reproduces image0 up to interpolation of a rough surface."""
    sun = (30.0, 30.0)
    cfg = small_config(photometry="lambert", cam0_sun=sun, frame_suns=(sun,), max_shadow_fraction=1.0)
    ds = load_dataset(write_persp_pairs(tmp_path / "same", dem, 3, cfg, seed=1))
    assert len(ds) == 3 and ds.kind == "perspective"
    ys, xs = np.mgrid[0:H, 0:W]
    xy0 = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    for s in ds:
        xy1, valid = s.map_points(xy0)
        assert valid.mean() > 0.3
        # Skip pixels next to shadow edges in either view, where interpolation mixes lit and 0.
        near1 = masked_shadow(s.shadow1, 0)
        near1 = near1 | np.roll(near1, 1, 0) | np.roll(near1, -1, 0) | np.roll(near1, 1, 1) | np.roll(near1, -1, 1)
        use = valid & ~s.shadow0.ravel()
        use[use] &= ~near1[np.rint(xy1[use, 1]).astype(int), np.rint(xy1[use, 0]).astype(int)]
        assert use.sum() > 200
        err = np.abs(bilinear(s.image1.astype(float), xy1[use]) - s.image0.ravel()[use])
        wrong = np.abs(bilinear(s.image1.astype(float), xy1[use] + [3.0, 0.0]) - s.image0.ravel()[use])
        assert np.median(err) < 4.0, np.median(err)
        assert np.nanmedian(wrong) > 3 * np.median(err)


def test_correspondences_avoid_shadow_and_match_perspective_module(dem, tmp_path):
    cfg = small_config(shadow_opening=1)
    ds = load_dataset(write_persp_pairs(tmp_path / "c", dem, 2, cfg, seed=3))
    assert len(ds) > 0
    for s in ds:
        c = s.correspondences
        assert 0 < len(c) <= 48
        x0, y0, x1, y1 = (np.rint(c[:, k]).astype(int) for k in range(4))
        assert not masked_shadow(s.shadow0, 1)[y0, x0].any()
        assert not masked_shadow(s.shadow1, 1)[y1, x1].any()
        cam0 = PinholeCamera.from_dict(s.entry["camera0"])
        cam1 = PinholeCamera.from_dict(s.entry["camera1"])
        depth0, depth1 = s.mapping.depth0, s.mapping.depth1
        assert np.isfinite(depth0[y0, x0]).all() and np.isfinite(depth1[y1, x1]).all()
        _, xy1, visible = correspondences(depth0, cam0, cam1, depth1, xy0=c[:, :2])
        assert visible.all()
        np.testing.assert_allclose(xy1, c[:, 2:], atol=2e-3)
        mine, valid = s.map_points(c[:, :2])
        assert valid.all()
        np.testing.assert_allclose(mine, c[:, 2:], atol=2e-3)
        assert s.sun0.elevation_deg == 4.0 and s.sun0.azimuth_deg == 0.0


@pytest.mark.parametrize("set_name", ["A", "B"])
def test_camera_sampling_follows_the_set(dem, tmp_path, set_name):
    cfg = small_config(set_name, frame_suns=((90.0, 6.0),), max_shadow_fraction=1.0)
    ds = load_dataset(write_persp_pairs(tmp_path / set_name, dem, 3, cfg, seed=5))
    limit = 15.0 if set_name == "A" else 45.0
    for e in ds.entries:
        assert 0 <= e["pitch_deg"] <= limit and 0 <= e["roll_deg"] <= limit
        assert e["covisibility"] >= cfg.min_covisibility
        p0, p1 = np.array(e["camera0"]["position"]), np.array(e["camera1"]["position"])
        assert np.hypot(*(p1 - p0)[:2]) <= 150.0 + 1e-6 and p1[2] == pytest.approx(p0[2])
        # yaw 0 and the recorded pitch/roll reproduce the stored rotation; cam0 is nadir.
        r1 = PinholeCamera.from_pose(p1, 0.0, e["pitch_deg"], e["roll_deg"], 100.0, W, H).R
        np.testing.assert_allclose(np.array(e["camera1"]["R"]), r1, atol=1e-5)
        np.testing.assert_allclose(np.array(e["camera0"]["R"]),
                                   PinholeCamera.from_pose(p0, 0, 0, 0, 100.0, W, H).R, atol=1e-9)


def test_shadow_dominated_frames_are_dropped(dem, tmp_path):
    cfg = small_config(frame_suns=((0.0, 2.0), (90.0, 2.0), (45.0, 40.0)), max_shadow_fraction=0.3)
    ds = load_dataset(write_persp_pairs(tmp_path / "drop", dem, 2, cfg, seed=0))
    assert 0 < len(ds) < 2 * 3
    for e in ds.entries:
        assert e["shadow_fraction1"] <= 0.3 and e["group_size"] == sum(
            1 for f in ds.entries if f["group"] == e["group"])


def test_determinism_and_resume(dem, tmp_path):
    cfg = small_config()
    a = write_persp_pairs(tmp_path / "a", dem, 2, cfg, seed=9)
    b = write_persp_pairs(tmp_path / "b", dem, 2, cfg, seed=9)
    reference = tree_bytes(a)
    assert reference == tree_bytes(b)
    lines = (a / "manifest.jsonl").read_text().splitlines(keepends=True)
    assert len(lines) >= 2
    # Lose the last line: its camera group is incomplete and must be redone identically.
    (a / "manifest.jsonl").write_text("".join(lines[:-1]))
    for f in (a / "cams").glob("00001/frame_*"):
        f.unlink()
    write_persp_pairs(a, dem, 2, cfg, seed=9)
    assert tree_bytes(a) == reference
    with pytest.raises(OutputError, match="another dataset"):
        write_persp_pairs(a, dem, 2, small_config("B"), seed=9)
    assert tree_bytes(a) == reference


def test_dem_smaller_than_footprint_writes_nothing(dem, tmp_path):
    out = tmp_path / "none"
    with pytest.raises(InputError, match="footprint"):
        write_persp_pairs(out, dem, 1, small_config(altitude_m=3000.0), seed=0)
    assert not out.exists()


def test_noisy_frames_are_seeded_per_view(dem, tmp_path):
    """With sensor noise, both views of a group carry noise that is a pure function of the seed."""
    cfg = small_config(noise_std=0.02)
    a = write_persp_pairs(tmp_path / "a", dem, 1, cfg, seed=4)
    b = write_persp_pairs(tmp_path / "b", dem, 1, cfg, seed=4)
    assert tree_bytes(a) == tree_bytes(b)
    quiet = write_persp_pairs(tmp_path / "quiet", dem, 1, small_config(), seed=4)
    assert tree_bytes(a) != tree_bytes(quiet)
