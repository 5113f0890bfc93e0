"""Dataset format: manifest I/O, output-directory rules, shadow masks, correspondence sampling and
ground-truth mappings (ortho offset, perspective depth + pose with occlusion)."""

import json

import numpy as np
import pytest

from nacbase.errors import DatasetError, OutputError
from synth.dataset import PairSample, load_dataset
from synth.dataset_manifest import append_manifest, make_meta, read_dataset_manifest, write_meta
from synth.dataset_writer import check_output_dataset
from synth.ground_truth import (CameraModel, OrthoMapping, PerspectiveMapping, bilinear, masked_shadow,
                                sample_correspondences)
from synth.render import Sun


def test_manifest_drops_torn_last_line_and_rejects_bad_middle(tmp_path):
    path = tmp_path / "manifest.jsonl"
    append_manifest(path, [{"index": 0}, {"index": 1}])
    assert [e["index"] for e in read_dataset_manifest(path)] == [0, 1]
    with open(path, "a") as fh:
        fh.write('{"index": 2, "ima')
    assert [e["index"] for e in read_dataset_manifest(path)] == [0, 1]
    path.write_text('{"index": 0}\nnot json\n{"index": 2}\n')
    with pytest.raises(DatasetError, match="line 2"):
        read_dataset_manifest(path)


def test_output_dir_rules(tmp_path):
    meta = make_meta("ortho", {"window": [8, 8]}, 1, {"file": "d.tif"})
    assert check_output_dataset(tmp_path / "new", meta) == []
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x.txt").write_text("x")
    with pytest.raises(OutputError, match="not empty"):
        check_output_dataset(tmp_path / "busy", meta)
    write_meta(tmp_path / "ds", meta, {"pairs": 0})
    assert check_output_dataset(tmp_path / "ds", meta) == []
    other = make_meta("perspective", {"window": [8, 8]}, 1, {"file": "d.tif"})
    with pytest.raises(OutputError, match="different kind"):
        check_output_dataset(tmp_path / "ds", other)
    with pytest.raises(OutputError, match="different seed"):
        check_output_dataset(tmp_path / "ds", make_meta("ortho", {"window": [8, 8]}, 2, {"file": "d.tif"}))
    with pytest.raises(DatasetError, match="not a pair dataset"):
        load_dataset(tmp_path / "busy")


def test_masked_shadow_keeps_large_areas_only():
    shadow = np.zeros((40, 40), bool)
    shadow[5:25, 5:25] = True   # large shadow
    shadow[32, 32] = True       # speck
    shadow[5:25, 30] = True     # 1-px sliver
    m = masked_shadow(shadow, opening=2)
    assert m[5:25, 5:25].all() and not m[32, 32] and not m[:, 30].any()
    np.testing.assert_array_equal(masked_shadow(shadow, opening=0), shadow)


def test_sample_correspondences_respects_masks_and_mapping():
    rng = np.random.default_rng(0)
    ex0 = np.zeros((30, 40), bool)
    ex0[:, :20] = True
    ex1 = np.zeros((30, 40), bool)
    ex1[:10] = True
    mapping = OrthoMapping(dx=-5, dy=3, shape1=(30, 40))
    c = sample_correspondences(mapping, (30, 40), 50, rng, ex0, ex1, (30, 40))
    assert c.shape == (50, 4)
    np.testing.assert_array_equal(c[:, 2:], c[:, :2] + [-5, 3])
    assert (c[:, 0] >= 20).all()  # never in exclude0
    assert (c[:, 3] >= 10).all() and (c[:, 3] <= 29).all()  # never in exclude1, inside image1
    again = sample_correspondences(mapping, (30, 40), 50, np.random.default_rng(0), ex0, ex1, (30, 40))
    np.testing.assert_array_equal(c, again)


def test_ortho_mapping_bounds():
    m = OrthoMapping(10, -4, (20, 30))
    xy1, valid = m(np.array([[0, 4], [19.4, 23.4], [20, 4], [0, 3]]))
    np.testing.assert_array_equal(xy1[0], [10, 0])
    assert valid.tolist() == [True, True, False, False]


def test_bilinear_sampling():
    img = np.arange(12, dtype=float).reshape(3, 4)
    np.testing.assert_allclose(bilinear(img, [[1.5, 0.5], [3, 2]]), [3.5, 11])
    assert np.isnan(bilinear(img, [[-0.1, 0], [3.2, 0]])).all()


def _look_down(position, tilt_deg=0.0, w=64, h=48, f=40.0):
    """Camera looking down (-Z), image x = east, y = south; tilted about the x axis."""
    t = np.radians(tilt_deg)
    base = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
    rx = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    return CameraModel(K, rx @ base, np.asarray(position, float), w, h)


def _plane_depth(cam: CameraModel, z0: float = 0.0, box=None):
    """Camera-z depth of the plane Z = z0 (optionally with a raised box: x0, x1, y0, y1, top)."""
    ys, xs = np.mgrid[0:cam.height, 0:cam.width]
    xy = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    rays = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ np.linalg.inv(cam.K).T @ cam.R  # world dirs
    depth = np.full(len(xy), np.nan)
    s = (z0 - cam.position[2]) / rays[:, 2]
    depth[:] = s
    if box is not None:
        x0, x1, y0, y1, top = box
        st = (top - cam.position[2]) / rays[:, 2]
        p = cam.position + rays * st[:, None]
        hit = (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)
        depth[hit] = st[hit]
    return depth.reshape(cam.height, cam.width)


def test_camera_round_trip():
    cam = _look_down([100.0, 50.0, 1000.0], tilt_deg=20)
    pts = np.array([[120.0, 40.0, 5.0], [80.0, 90.0, -30.0]])
    xy, z = cam.project(pts)
    np.testing.assert_allclose(cam.unproject(xy, z), pts, atol=1e-9)


def test_perspective_mapping_on_a_plane_and_occlusion():
    cam0 = _look_down([0.0, 0.0, 1000.0])
    cam1 = _look_down([80.0, -40.0, 1000.0], tilt_deg=15)
    m = PerspectiveMapping(cam0, cam1, _plane_depth(cam0), _plane_depth(cam1))
    xy0 = np.array([[10.0, 10.0], [31.5, 23.5], [50.2, 40.7]])
    xy1, valid = m(xy0)
    world = cam0.unproject(xy0, _plane_depth(cam0)[0, 0] * np.ones(3))  # flat plane, nadir: same depth
    expect, _ = cam1.project(world)
    inside = (expect[:, 0] >= 0) & (expect[:, 0] <= 63) & (expect[:, 1] >= 0) & (expect[:, 1] <= 47)
    assert valid.tolist() == inside.tolist() and inside.any()
    np.testing.assert_allclose(xy1[valid], expect[valid], atol=1e-6)

    # A tall box seen by cam1 hides ground points that cam0 sees: those become invalid.
    box = (60.0, 120.0, -60.0, 60.0, 400.0)
    m_occ = PerspectiveMapping(cam0, cam1, _plane_depth(cam0), _plane_depth(cam1, box=box))
    ys, xs = np.mgrid[0:48, 0:64]
    grid = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    _, v_plain = m(grid)
    _, v_occ = m_occ(grid)
    assert (v_occ <= v_plain).all() and v_occ.sum() < v_plain.sum()


def test_sample_angle_differences_wrap():
    s = PairSample(0, "ortho", np.zeros((2, 2), np.uint8), np.zeros((2, 2), np.uint8),
                   np.zeros((2, 2), bool), np.zeros((2, 2), bool),
                   Sun(azimuth_deg=350.0, elevation_deg=2.0), Sun(azimuth_deg=10.0, elevation_deg=4.5),
                   np.zeros((0, 4)), OrthoMapping(0, 0, (2, 2)))
    assert s.azimuth_difference_deg == pytest.approx(20.0)
    assert s.elevation_difference_deg == pytest.approx(2.5)
    s2 = PairSample(0, "ortho", s.image0, s.image1, s.shadow0, s.shadow1,
                    Sun(azimuth_deg=0.0, elevation_deg=2.0), Sun(azimuth_deg=180.0, elevation_deg=2.0),
                    s.correspondences, s.mapping)
    assert s2.azimuth_difference_deg == pytest.approx(180.0)


def test_meta_is_deterministic_json(tmp_path):
    meta = make_meta("ortho", {"window": (8, 8)}, 3, {})
    write_meta(tmp_path, meta, {"pairs": 1})
    first = (tmp_path / "meta.json").read_bytes()
    write_meta(tmp_path, meta, {"pairs": 1})
    assert (tmp_path / "meta.json").read_bytes() == first
    assert json.loads(first)["config"]["window"] == [8, 8]
