"""Ortho pair datasets: building blocks, exact ground truth, shadow-free correspondences,
determinism and resume."""

import json
from pathlib import Path

import numpy as np
import pytest

from nacbase.errors import InputError, OutputError, ParameterError
from synth.dataset import load_dataset
from synth.dem import generate_dem
from synth.ground_truth import masked_shadow
from synth.pairs import (ANCHOR_SUNS, OBSERVATION_SUNS, OrthoPairConfig, Window, anchor_window_grid,
                         cut_ortho_pair, overlapping_windows, plan_ortho_pair, random_window, render_map,
                         render_map_stack, write_ortho_pairs)
from synth.render import Sun

WINDOW = (128, 96)


@pytest.fixture(scope="module")
def dem():
    return generate_dem((256, 256), pixel_size=10.0, seed=3)


def small_config(**kw):
    base = dict(window=WINDOW, n_correspondences=40,
                anchor_suns=((0.0, 4.0), (90.0, 2.0)), observation_suns=((30.0, 3.0), (200.0, 1.0)))
    base.update(kw)
    return OrthoPairConfig(**base)


def tree_bytes(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_sun_lists_follow_the_protocol():
    assert len(ANCHOR_SUNS) == 8 and len(OBSERVATION_SUNS) == 60
    assert {(s.azimuth_deg, s.elevation_deg) for s in ANCHOR_SUNS} == {
        (az, el) for el in (2.0, 4.0) for az in (0.0, 90.0, 180.0, 270.0)}
    assert sorted({s.elevation_deg for s in OBSERVATION_SUNS}) == [0, 1, 2, 3, 4]
    assert sorted({s.azimuth_deg for s in OBSERVATION_SUNS}) == list(range(0, 360, 30))


def test_anchor_grid_tiles_the_map_without_overlap():
    grid = anchor_window_grid((256, 300), WINDOW)
    assert len(grid) == 2 * 2
    for i, a in enumerate(grid):
        assert a.col >= 0 and a.row >= 0 and a.col + a.width <= 300 and a.row + a.height <= 256
        for b in grid[i + 1:]:
            assert a.overlap_fraction(b) == 0.0
    # The grid is centred: equal margins left/right (300 - 256 = 44 -> 22 each).
    assert min(g.col for g in grid) == 22


def test_window_larger_than_map_is_a_parameter_error():
    with pytest.raises(ParameterError, match="^window 128x96 is larger than the 100x100 map"):
        anchor_window_grid((100, 100), (128, 96))
    with pytest.raises(ParameterError, match="^window 640x480 is larger") as err:
        OrthoPairConfig(window=(640, 480)).validate((256, 256))
    assert err.value.parameter == "window"
    with pytest.raises(ParameterError, match="^n_correspondences must be >= 0"):
        OrthoPairConfig(window=WINDOW, n_correspondences=-1).validate((256, 256))
    with pytest.raises(ParameterError, match="^observation_suns holds a sun elevation of 95.0 deg"):
        small_config(observation_suns=((0.0, 95.0),)).validate((256, 256))


def test_overlapping_windows_respects_threshold():
    grid = anchor_window_grid((256, 256), WINDOW)
    w = Window(grid[0].col + 32, grid[0].row, *WINDOW)  # 3/4 on tile 0, 1/4 on tile 1
    assert w.overlap_fraction(grid[0]) == pytest.approx(0.75)
    assert overlapping_windows(w, grid, 0.3) == [0]
    assert overlapping_windows(w, grid, 0.2) == [0, 1]
    rng = np.random.default_rng(0)
    for _ in range(50):
        r = random_window((256, 256), WINDOW, rng)
        assert 0 <= r.col <= 256 - 128 and 0 <= r.row <= 256 - 96


def test_same_sun_pairs_warp_exactly(dem, tmp_path):
    """Anchor and observation under one sun: shifting image0 by the offset reproduces image1."""
    cfg = small_config(anchor_suns=((45.0, 10.0),), observation_suns=((45.0, 10.0),))
    ds = load_dataset(write_ortho_pairs(tmp_path / "same", dem, 8, cfg, seed=5))
    assert len(ds) == 8 and ds.kind == "ortho"
    offsets = set()
    for s in ds:
        dx, dy = s.entry["offset"]
        offsets.add((dx, dy))
        h, w = s.image0.shape
        assert (w, h) == WINDOW and s.image0.dtype == np.uint8
        ys, xs = np.mgrid[0:h, 0:w]
        xy1, valid = s.map_points(np.stack([xs.ravel(), ys.ravel()], 1))
        assert valid.sum() >= 0.3 * h * w  # the windows overlap by at least min_overlap
        x1, y1 = xy1[valid].astype(int).T
        np.testing.assert_array_equal(s.image1[y1, x1], s.image0.ravel()[valid])
        np.testing.assert_array_equal(s.shadow1[y1, x1], s.shadow0.ravel()[valid])
        assert s.azimuth_difference_deg == 0 and s.elevation_difference_deg == 0
    assert len(offsets) > 1  # translations vary between pairs


@pytest.mark.parametrize("opening", [0, 2])
def test_correspondences_avoid_masked_shadow(dem, tmp_path, opening):
    cfg = small_config(shadow_opening=opening)
    ds = load_dataset(write_ortho_pairs(tmp_path / f"o{opening}", dem, 6, cfg, seed=2))
    total = 0
    for s in ds:
        c = s.correspondences
        total += len(c)
        m0, m1 = masked_shadow(s.shadow0, opening), masked_shadow(s.shadow1, opening)
        x0, y0, x1, y1 = (np.rint(c[:, k]).astype(int) for k in range(4))
        assert not m0[y0, x0].any() and not m1[y1, x1].any()
        if opening == 0:
            assert not s.shadow0[y0, x0].any() and not s.shadow1[y1, x1].any()
        # Stored correspondences agree with the ground-truth mapping.
        xy1, valid = s.map_points(c[:, :2])
        assert valid.all()
        np.testing.assert_allclose(xy1, c[:, 2:], atol=1e-3)
        assert len(c) <= 40
    assert total > 0
    # Low suns leave large shadows, so the masks actually removed candidates.
    assert any(masked_shadow(s.shadow0, opening).any() for s in ds)


def test_same_seed_same_bytes_other_seed_differs(dem, tmp_path):
    cfg = small_config()
    a = write_ortho_pairs(tmp_path / "a", dem, 5, cfg, seed=11)
    b = write_ortho_pairs(tmp_path / "b", dem, 5, cfg, seed=11)
    c = write_ortho_pairs(tmp_path / "c", dem, 5, cfg, seed=12)
    assert tree_bytes(a) == tree_bytes(b)
    assert (a / "manifest.jsonl").read_bytes() != (c / "manifest.jsonl").read_bytes()
    meta = json.loads((a / "meta.json").read_text())
    assert meta["kind"] == "ortho" and meta["seed"] == 11 and meta["counts"]["pairs"] == 5


def test_resume_after_losing_last_entries(dem, tmp_path):
    cfg = small_config()
    out = write_ortho_pairs(tmp_path / "r", dem, 6, cfg, seed=4)
    reference = tree_bytes(out)
    lines = (out / "manifest.jsonl").read_text().splitlines(keepends=True)
    # Drop the last two entries and leave a torn, half-written line as an interrupted run would.
    (out / "manifest.jsonl").write_text("".join(lines[:-2]) + lines[-2][:25])
    for f in (out / "images").glob("000005_*"):
        f.unlink()
    write_ortho_pairs(out, dem, 6, cfg, seed=4)
    assert tree_bytes(out) == reference


def test_other_dataset_in_out_dir_is_refused_and_untouched(dem, tmp_path):
    out = write_ortho_pairs(tmp_path / "x", dem, 2, small_config(), seed=1)
    before = tree_bytes(out)
    with pytest.raises(OutputError, match="another dataset"):
        write_ortho_pairs(out, dem, 3, small_config(), seed=2)
    with pytest.raises(OutputError, match="another dataset"):
        write_ortho_pairs(out, dem, 3, small_config(min_overlap=0.5), seed=1)
    assert tree_bytes(out) == before


def test_invalid_config_writes_nothing(dem, tmp_path):
    out = tmp_path / "nothing"
    with pytest.raises(InputError):
        write_ortho_pairs(out, dem, 2, small_config(window=(300, 96)))
    with pytest.raises(InputError):
        write_ortho_pairs(out, dem, 2, small_config(observation_suns=((0.0, 95.0),)))
    assert not out.exists()


def test_map_stack_cache_round_trip(dem, tmp_path):
    suns = [Sun(azimuth_deg=0.0, elevation_deg=3.0), Sun(azimuth_deg=120.0, elevation_deg=5.0)]
    fresh = render_map_stack(dem, suns, cache_dir=tmp_path / "cache")
    assert len(list((tmp_path / "cache").rglob("*.png"))) == 4
    cached = render_map_stack(dem, suns, cache_dir=tmp_path / "cache")
    for a, b, sa, sb in zip(fresh.images, cached.images, fresh.shadows, cached.shadows):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(sa, sb)
    img, sh = render_map(dem, suns[0])
    np.testing.assert_array_equal(img, fresh.images[0])
    # Shadows fall on the side away from the sun and differ between suns.
    assert sh.dtype == bool and not np.array_equal(fresh.shadows[0], fresh.shadows[1])


def test_on_the_fly_pairs_equal_written_pairs(dem, tmp_path):
    """Training's path (plan + cut from a map stack) gives the pairs the writer stores."""
    cfg = small_config()
    ds = load_dataset(write_ortho_pairs(tmp_path / "w", dem, 4, cfg, seed=8))
    anchors = render_map_stack(dem, [Sun(azimuth_deg=a, elevation_deg=e) for a, e in cfg.anchor_suns])
    observations = render_map_stack(dem, [Sun(azimuth_deg=a, elevation_deg=e) for a, e in cfg.observation_suns])
    grid = anchor_window_grid(dem.heights.shape, cfg.window)
    for i in range(4):
        plan = plan_ortho_pair(i, 8, cfg, grid, dem.heights.shape)
        pair = cut_ortho_pair(plan, 8, cfg, (anchors.images[plan.anchor_sun], anchors.shadows[plan.anchor_sun]),
                              (observations.images[plan.observation_sun], observations.shadows[plan.observation_sun]))
        s = ds[i]
        np.testing.assert_array_equal(pair["image0"], s.image0)
        np.testing.assert_array_equal(pair["shadow1"], s.shadow1)
        np.testing.assert_allclose(pair["correspondences"], s.correspondences, atol=1e-3)
        assert list(pair["offset"]) == s.entry["offset"]
        assert s.sun1.azimuth_deg == cfg.observation_suns[plan.observation_sun][0]
