"""ONNX LoFTR matcher and SIFT: known-translation round trips, selection rules, bad models.

The ONNX round trip uses a small hand-designed LoFTR-shaped network (normalised image patches as
coarse and fine features, dual-softmax coarse matching, 5 x 5 fine expectation), exported with
torch's ONNX exporter and described by a manifest exactly like a trained model. It has no learned
weights, so a translation it recovers tests the app-side glue: resizing, coarse selection, fine
windows and the pixel-centre bookkeeping.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from dataclasses import replace

from nacbase.errors import InputError, ModelError, ParameterError
from nacmosaic.match.base import get_matcher
from nacmosaic.match.coarse_selection import select_coarse_matches, select_matches_from_features
from nacmosaic.match.dual_softmax import CoarseFeatures, coarse_confidence_rows, dual_softmax_best
from nacmosaic.match.loftr_onnx import LoftrOnnxMatcher
from nacmosaic.match.loftr_prepare import prepare_pair, shift_pair, working_size
from nacmosaic.match.manifest import find_model_manifest, read_model_manifest, sha256_file, write_model_manifest
from nacmosaic.match.options import DENSE_MAX_FINE_STD, LoftrOptions

PATCH_TEMPERATURE = 0.02
SHIFT = (10.0, -6.0)  # image1 = image0 content moved by (+10, -6) px: x1 = x0 + 10, y1 = y0 - 6


def texture(h: int, w: int, seed: int = 0, sigma: float = 3.0) -> np.ndarray:
    """Smooth random float32 texture in [0, 1] (any dtype goes into the matchers)."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), sigma)
    return (img - img.min()) / (img.max() - img.min())


def shifted_pair(h: int = 160, w: int = 192, shift=SHIFT, seed: int = 0, pad: int = 40):
    """(image0, image1) crops of one texture with image1(x + dx, y + dy) = image0(x, y)."""
    big = texture(h + 2 * pad, w + 2 * pad, seed)
    dx, dy = int(shift[0]), int(shift[1])
    im0 = big[pad:pad + h, pad:pad + w]
    im1 = big[pad - dy:pad - dy + h, pad - dx:pad - dx + w]
    return im0, im1


def build_patch_model(folder: Path, name: str = "patch") -> Path:
    """Export the patch-correlation network as coarse + fine ONNX graphs plus manifest; returns the
    manifest path. Coarse cell (c, r) is centred on pixel (8c, 8r), fine cell (u, v) on (2u, 2v)."""
    import torch
    import torch.nn.functional as F

    def normalise(d):
        d = d - d.mean(dim=1, keepdim=True)
        return d / (d.norm(dim=1, keepdim=True) + 1e-6)

    class Coarse(torch.nn.Module):
        def forward(self, image0, image1):
            h, w = image0.shape[2], image0.shape[3]
            feats = []
            for im in (image0, image1):
                c = normalise(F.unfold(F.pad(im, (15, 15, 15, 15)), 31, stride=8))    # (1, 961, L)
                f = normalise(F.unfold(F.pad(im, (3, 3, 3, 3)), 7, stride=2))        # (1, 49, H/2*W/2)
                feats.append((c, f.reshape(1, 49, h // 2, w // 2)))
            # matching features (1, L, 961); the glue forms S = feat_c0 feat_c1^T / PATCH_TEMPERATURE
            return feats[0][0].transpose(1, 2), feats[1][0].transpose(1, 2), feats[0][1], feats[1][1]

    class Fine(torch.nn.Module):
        def forward(self, feat_f0, feat_f1, b_ids, i_ids, j_ids):
            wc = feat_f0.shape[3] // 4
            c = feat_f0.shape[1]
            table0 = feat_f0[0].reshape(c, -1)
            centre0 = table0[:, (i_ids // wc) * 4 * feat_f0.shape[3] + (i_ids % wc) * 4].t()      # (M, C)
            padded = F.pad(feat_f1, (2, 2, 2, 2))
            wp = padded.shape[3]
            offs = torch.arange(5, dtype=j_ids.dtype)
            rows = ((j_ids // wc) * 4)[:, None] + offs
            cols = ((j_ids % wc) * 4)[:, None] + offs
            flat = (rows[:, :, None] * wp + cols[:, None, :]).reshape(-1)
            win = padded[0].reshape(c, -1)[:, flat].t().reshape(-1, 25, c)               # (M, 25, C)
            heat = F.softmax(torch.einsum("mc,mrc->mr", centre0, win) / 0.01, dim=1)
            g = torch.linspace(-1.0, 1.0, 5)
            grid = torch.stack([g.repeat(5), g.repeat_interleave(5)], -1)
            mean = heat @ grid
            std = torch.sqrt(torch.clamp(heat @ grid ** 2 - mean ** 2, min=1e-10)).sum(-1, keepdim=True)
            return torch.cat([mean, std], -1)

    folder.mkdir(parents=True, exist_ok=True)
    img = torch.rand(1, 1, 64, 80)
    coarse_path, fine_path = folder / f"{name}.coarse.onnx", folder / f"{name}.fine.onnx"
    torch.onnx.export(Coarse(), (img, img), str(coarse_path), input_names=["image0", "image1"],
                      output_names=["feat_c0", "feat_c1", "feat_f0", "feat_f1"], dynamo=False,
                      dynamic_axes={"image0": {2: "h", 3: "w"}, "image1": {2: "h", 3: "w"}})
    ff = torch.rand(1, 49, 32, 40)
    ids = torch.tensor([11, 12, 13], dtype=torch.int64)
    torch.onnx.export(Fine(), (ff, ff, ids * 0, ids, ids), str(fine_path),
                      input_names=["feat_f0", "feat_f1", "b_ids", "i_ids", "j_ids"], output_names=["expec_f"],
                      dynamo=False, dynamic_axes={"feat_f0": {2: "hf", 3: "wf"}, "feat_f1": {2: "hf", 3: "wf"},
                                                  "b_ids": {0: "m"}, "i_ids": {0: "m"}, "j_ids": {0: "m"},
                                                  "expec_f": {0: "m"}})
    manifest = folder / f"{name}.json"
    write_model_manifest(manifest, coarse_path, fine_path, name=name, coarse_stride=8, fine_stride=2,
                         fine_window=5, coarse_offset=0.0, threshold=0.2, border_rm=1,
                         coarse_temperature=PATCH_TEMPERATURE)
    return manifest


@pytest.fixture(scope="module")
def patch_model(tmp_path_factory) -> Path:
    return build_patch_model(tmp_path_factory.mktemp("model"))


def assert_recovers_shift(m, shift, tol: float, min_matches: int, min_fraction: float = 0.9):
    assert len(m) >= min_matches, f"only {len(m)} matches"
    err = np.linalg.norm(m.points1 - m.points0 - np.asarray(shift), axis=1)
    assert np.mean(err < tol) >= min_fraction, f"median error {np.median(err):.2f} px"


def test_sift_recovers_translation():
    im0, im1 = shifted_pair(240, 320)
    m = get_matcher("sift").match((im0 * 4000).astype(np.uint16), (im1 * 4000).astype(np.uint16))
    assert_recovers_shift(m, SHIFT, tol=1.0, min_matches=20)


def test_onnx_recovers_translation(patch_model):
    im0, im1 = shifted_pair()
    m = get_matcher(f"onnx:{patch_model}").match(im0, im1)
    assert_recovers_shift(m, SHIFT, tol=0.5, min_matches=100)
    # image0 points lie on the coarse grid (pixel-centre convention: cell (c, r) -> (8c, 8r))
    assert np.allclose(m.points0 % 8, 0)
    assert np.all(m.confidence > 0.2) and np.all(m.confidence <= 1.0)


def test_max_fine_std_needs_a_fine_stage_that_reports_std(patch_model):
    class NoStd(LoftrOnnxMatcher):
        def _run_fine(self, state, i_ids, j_ids):
            return super()._run_fine(state, i_ids, j_ids)[:, :2]

    im0, im1 = shifted_pair()
    assert len(NoStd(patch_model).match(im0, im1)) > 100
    with pytest.raises(ModelError, match="returns no std"):
        NoStd(patch_model, LoftrOptions(max_fine_std=0.9)).match(im0, im1)
    with pytest.raises(ParameterError, match="max_fine_std must be positive"):
        LoftrOnnxMatcher(patch_model, LoftrOptions(max_fine_std=-1))


def test_onnx_maps_back_to_full_resolution(patch_model):
    im0, im1 = shifted_pair()
    up0 = cv2.resize(im0, None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR)
    up1 = cv2.resize(im1, None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR)
    m = LoftrOnnxMatcher(patch_model, LoftrOptions(max_size=192)).match(up0, up1)  # working size = half the input
    assert m.info["working_shape"] == (160, 192)
    assert_recovers_shift(m, (2 * SHIFT[0], 2 * SHIFT[1]), tol=1.0, min_matches=100)
    # working point 8c maps to (8c + 0.5) * 2 - 0.5 in the input grid
    assert np.allclose(((m.points0 + 0.5) / 2 - 0.5) % 8, 0.0)


def test_onnx_masks_and_unequal_sizes(patch_model):
    im0, im1 = shifted_pair()
    mask0 = np.ones(im0.shape, bool)
    mask0[:, :96] = False
    m = LoftrOnnxMatcher(patch_model).match(im0, im1[:120, :176], mask0=mask0)
    assert len(m) > 20
    assert np.all(m.points0[:, 0] >= 96)
    assert np.all(m.points1[:, 0] < 176) and np.all(m.points1[:, 1] < 120)
    # image0 points whose true position lies well inside the cropped image1 must be right
    gt = m.points0 + np.asarray(SHIFT)
    inside = (gt[:, 0] >= 16) & (gt[:, 0] < 176 - 16) & (gt[:, 1] >= 16) & (gt[:, 1] < 120 - 16)
    assert_recovers_shift(m.subset(inside), SHIFT, tol=0.5, min_matches=20)


def test_select_coarse_matches_rules():
    grid = (4, 5)
    conf = np.zeros((20, 20))
    conf[6, 7] = 0.9     # mutual, inside -> kept
    conf[7, 8] = 0.5
    conf[12, 8] = 0.6    # column 8's maximum is row 12: row 7 is not mutual
    conf[11, 11] = 0.1   # below threshold
    conf[0, 1] = 0.95    # on the border
    i, j, c = select_coarse_matches(conf, grid, grid, threshold=0.2, border_rm=1)
    assert i.tolist() == [6, 12] and j.tolist() == [7, 8] and np.allclose(c, [0.9, 0.6])
    # an extent of 3 rows puts row 2 (cells 10-14) on the border
    i, j, _ = select_coarse_matches(conf, grid, grid, 0.2, 1, extent0=(3, 5))
    assert i.tolist() == [6]


def _direct_dual_softmax(f0, f1, temperature):
    s = f0.astype(np.float64) @ f1.astype(np.float64).T / temperature
    a = np.exp(s - s.max(axis=0, keepdims=True))
    b = np.exp(s - s.max(axis=1, keepdims=True))
    return a / a.sum(axis=0, keepdims=True) * (b / b.sum(axis=1, keepdims=True))


@pytest.mark.parametrize("chunk", [1, 7, 13, 64, 1000])
def test_chunked_dual_softmax_equals_full_matrix(chunk):
    """The chunked numpy selection on features is the selection on the full confidence matrix,
    for chunk sizes that do not divide L (and one larger than L)."""
    rng = np.random.default_rng(chunk)
    grid = (9, 11)
    l = grid[0] * grid[1]
    f1 = rng.normal(size=(l, 16)).astype(np.float32) / 4
    f0 = (f1[rng.permutation(l)] + 0.05 * rng.normal(size=(l, 16))).astype(np.float32)
    coarse = CoarseFeatures(f0, f1, 0.1)
    conf = _direct_dual_softmax(f0, f1, 0.1)
    valid0, valid1 = rng.random(l) > 0.1, rng.random(l) > 0.1
    for args in [dict(), dict(valid0=valid0, valid1=valid1, extent0=(8, 10), extent1=(9, 9))]:
        i_ref, j_ref, c_ref = select_coarse_matches(conf, grid, grid, 0.2, 1, **args)
        i, j, c = select_matches_from_features(coarse, grid, grid, 0.2, 1, chunk=chunk, **args)
        assert len(i_ref) > 10
        assert i.tolist() == i_ref.tolist() and j.tolist() == j_ref.tolist()
        np.testing.assert_allclose(c, c_ref, rtol=2e-5)
    # chunks reduce in order, so threads change nothing
    one, two = dual_softmax_best(coarse, chunk, workers=1), dual_softmax_best(coarse, chunk, workers=2)
    assert all(np.array_equal(x, y) for x, y in zip(one, two))
    # float32 similarities, as in the model: agreement to float32 rounding of S (|S| ~ 10 here)
    np.testing.assert_allclose(coarse_confidence_rows(coarse, chunk=chunk), conf, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(coarse_confidence_rows(coarse, [5, 0, 98], chunk=chunk), conf[[5, 0, 98]],
                               rtol=1e-5, atol=1e-6)


def test_old_format_model_asks_for_reexport(patch_model, tmp_path):
    data = json.loads(patch_model.read_text())
    for key in ("coarse_output", "coarse_temperature"):
        data.pop(key)
    for role in ("coarse", "fine"):
        data[role]["file"] = str(patch_model.parent / data[role]["file"])
    old = tmp_path / "old.json"
    old.write_text(json.dumps(data))
    with pytest.raises(ModelError, match="re-export"):
        LoftrOnnxMatcher(old)


def test_working_size_and_prepare():
    assert working_size(480, 640, 1024) == (480, 640)
    assert working_size(2000, 3000, 1024) == (680, 1024)
    assert working_size(101, 77, 1024) == (96, 72)
    with pytest.raises(InputError, match="smaller than the model's stride"):
        working_size(5, 100, 1024)
    pair = prepare_pair(np.zeros((64, 80), np.uint16), np.ones((40, 48), np.float32))
    assert pair.tensor0.shape == pair.tensor1.shape == (1, 1, 64, 80)
    assert pair.extent1 == (5, 6) and pair.grid == (8, 10)
    assert not pair.valid1[40:].any() and pair.valid1[:40, :48].all()


def test_image_smaller_than_stride(patch_model):
    matcher = LoftrOnnxMatcher(patch_model)
    with pytest.raises(InputError, match="image1.*smaller than the model's stride"):
        matcher.match(texture(64, 64), texture(6, 64))
    with pytest.raises(InputError, match="single-band"):
        matcher.match(np.zeros((3, 64, 64)), texture(64, 64))


def test_checksum_mismatch_and_corrupt_model(patch_model, tmp_path):
    folder = tmp_path / "bad"
    folder.mkdir()
    manifest = json.loads(patch_model.read_text())
    for role in ("coarse", "fine"):
        (folder / manifest[role]["file"]).write_bytes((patch_model.parent / manifest[role]["file"]).read_bytes())
    # tamper with one byte of the fine graph: the checksum catches it before ONNX Runtime loads it
    fine = folder / manifest["fine"]["file"]
    data = bytearray(fine.read_bytes())
    data[len(data) // 2] ^= 0xFF
    fine.write_bytes(bytes(data))
    (folder / "patch.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelError, match="sha256 mismatch") as err:
        LoftrOnnxMatcher(folder / "patch.json")
    assert "\n" not in str(err.value)
    # a garbage graph whose checksum is recorded still fails with a one-line ModelError
    fine.write_bytes(b"not an onnx graph")
    manifest["fine"]["sha256"] = sha256_file(fine)
    (folder / "patch.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelError, match="not a loadable ONNX graph") as err:
        LoftrOnnxMatcher(folder / "patch.json")
    assert "\n" not in str(err.value)
    (folder / "patch.json").write_text("{not json")
    with pytest.raises(ModelError, match="not a readable model manifest"):
        LoftrOnnxMatcher(folder / "patch.json")


def test_manifest_lookup(patch_model, tmp_path):
    coarse = patch_model.parent / "patch.coarse.onnx"
    assert find_model_manifest(coarse) == patch_model
    assert find_model_manifest(patch_model.parent) == patch_model
    assert read_model_manifest(patch_model).border_rm == 1
    lonely = tmp_path / "lonely.onnx"
    lonely.write_bytes(b"x")
    with pytest.raises(ModelError, match="no model manifest"):
        find_model_manifest(lonely)
    with pytest.raises(ModelError, match="not found"):
        find_model_manifest(tmp_path / "missing.onnx")


def test_missing_bundled_model_is_clear(monkeypatch, tmp_path):
    import nacmosaic.match.manifest as manifest

    monkeypatch.setattr(manifest, "MODELS_DIR", tmp_path)
    with pytest.raises(ModelError, match="no bundled LoFTR model is installed"):
        get_matcher("loftr")


def test_shift_pair_moves_both_grids_and_pads_what_it_uncovers():
    im0, im1 = shifted_pair()
    pair = prepare_pair(im0, im1)
    moved = shift_pair(pair, (4, 0))
    assert moved.tensor0.shape == pair.tensor0.shape and moved.grid == pair.grid
    assert np.array_equal(moved.tensor0[0, 0, :, :-4], pair.tensor0[0, 0, :, 4:])
    assert np.array_equal(moved.tensor1[0, 0, :, :-4], pair.tensor1[0, 0, :, 4:])
    assert not moved.valid0[:, -4:].any() and not moved.valid1[:, -4:].any()
    # 192 px wide = 24 cells; 188 px still cover 23 whole cells, the 160 px height all 20
    assert pair.extent0 == (20, 24) and moved.extent0 == (20, 23)
    assert shift_pair(pair, (4, 4)).extent1 == (19, 23)
    assert shift_pair(pair, (0, 0)) is pair


def test_grid_shifts_pool_matches_from_half_cell_shifted_grids(patch_model):
    im0, im1 = shifted_pair()
    mask0 = np.ones(im0.shape, bool)
    mask0[:, :96] = False
    runs = {n: LoftrOnnxMatcher(patch_model, LoftrOptions(grid_shifts=n)).match(im0, im1, mask0=mask0)
            for n in (1, 2, 4)}
    phases = {n: {tuple(p) for p in m.points0 % 8} for n, m in runs.items()}
    assert phases == {1: {(0, 0)}, 2: {(0, 0), (4, 4)}, 4: {(0, 0), (4, 4), (4, 0), (0, 4)}}
    one = runs[1]
    for n, m in runs.items():
        gt = m.points0 + np.asarray(SHIFT)  # image0 points that image1 shows, away from its edge
        inside = (gt[:, 0] >= 16) & (gt[:, 0] < 192 - 16) & (gt[:, 1] >= 16) & (gt[:, 1] < 160 - 16)
        assert_recovers_shift(m.subset(inside), SHIFT, tol=0.5, min_matches=n * 40)
        assert np.all(m.points0[:, 0] >= 96)  # the mask holds on every shifted grid
        # the unshifted grid's matches are those of the one-grid run, point for point
        base = np.all(m.points0 % 8 == 0, axis=1)
        assert np.array_equal(m.points0[base], one.points0) and np.array_equal(m.points1[base], one.points1)
    assert 3.5 * len(one) <= len(runs[4]) <= 4.5 * len(one)
    assert runs[4].info["grid_shifts"] == 4 and runs[4].info["coarse_matches"] >= len(runs[4])
    with pytest.raises(ParameterError, match="grid_shifts must be 1, 2 or 4"):
        get_matcher(f"onnx:{patch_model}", grid_shifts=3)
    # the dense variant (build's retry of a pair short of inliers) shares the model and matches as
    # a matcher made with its settings; the original keeps its own
    base = LoftrOnnxMatcher(patch_model)
    dense = base.dense_variant()
    assert (dense.grid_shifts, dense.options.two_way_fine, dense.options.max_fine_std) == (4, True, DENSE_MAX_FINE_STD)
    assert (base.grid_shifts, base.options.two_way_fine, base.options.max_fine_std) == (1, False, None)
    assert dense._coarse is base._coarse and dense.dense_variant() is None  # already dense: no further retry
    made = LoftrOnnxMatcher(patch_model, LoftrOptions(grid_shifts=4, two_way_fine=True,
                                                      max_fine_std=DENSE_MAX_FINE_STD))
    a, b = dense.match(im0, im1, mask0=mask0), made.match(im0, im1, mask0=mask0)
    assert len(a) > 0 and np.array_equal(a.points0, b.points0) and np.array_equal(a.points1, b.points1)


def test_spread_by_confidence_keeps_the_most_confident_match_of_each_block():
    from nacmosaic.match.coarse_selection import spread_by_confidence

    grid = (12, 20)  # 240 cells; a cap of 15 cuts them into 4 x 4 blocks (3 x 5 of them)
    rng = np.random.default_rng(3)
    i_ids = np.sort(rng.choice(240, 150, replace=False))
    conf = rng.uniform(0.2, 1.0, len(i_ids))
    pick = spread_by_confidence(i_ids, conf, grid, 15)
    rows, cols = i_ids // 20, i_ids % 20
    block = (rows // 4) * 5 + cols // 4
    best = {b: i_ids[block == b][np.argmax(conf[block == b])] for b in np.unique(block)}
    assert sorted(i_ids[pick].tolist()) == sorted(best.values()) and len(pick) <= 15
    assert np.all(np.diff(pick) > 0)  # raster order kept
    # no more matches than the cap: all of them, in their order
    assert np.array_equal(spread_by_confidence(i_ids[:15], conf[:15], grid, 15), np.arange(15))
    # a cap that no block size reaches exactly still holds: 7 blocks at most
    assert len(spread_by_confidence(i_ids, conf, grid, 7)) <= 7
    with pytest.raises(ParameterError) as err:
        spread_by_confidence(i_ids, conf, grid, 0)
    assert err.value.parameter == "max_matches"


def test_a_capped_matcher_refines_a_spread_subset_of_the_same_matches(patch_model):
    """Capping picks coarse matches before the fine stage, which treats each match on its own:
    the capped matches are the uncapped matcher's own, point for point, spread over image0."""
    im0, im1 = shifted_pair()
    base = LoftrOnnxMatcher(patch_model)
    full = base.match(im0, im1)
    capped = base.capped(40)
    few = capped.match(im0, im1)
    assert capped._coarse is base._coarse and base.options.max_matches is None
    assert len(full) > 100 and 20 <= len(few) <= 40
    index = {tuple(p): k for k, p in enumerate(full.points0)}
    k = np.array([index[tuple(p)] for p in few.points0])
    assert np.allclose(few.points1, full.points1[k], atol=1e-4)
    # spread: every quarter of image0 holds some of them
    h, w = im0.shape
    quarters = {(int(x >= w / 2), int(y >= h / 2)) for x, y in few.points0}
    assert quarters == {(0, 0), (0, 1), (1, 0), (1, 1)}
    sift = get_matcher("sift")
    assert sift.capped(10) is sift  # no coarse stage to pick from early: all its matches


def test_bundled_graphs_run_with_threads_that_sleep_between_runs():
    """Spinning runtime threads took the cores the matcher's numpy work between graph runs needs."""
    from nacmosaic.match.runtime import ALLOW_SPINNING

    m = LoftrOnnxMatcher()
    for session in (m._coarse, m._fine, m.refiner._session):
        entry = session.get_session_options().get_session_config_entry("session.intra_op.allow_spinning")
        assert entry == ALLOW_SPINNING == "0"


def test_factories_refuse_unknown_options(patch_model):
    """An option a matcher does not take is an error naming it, never silently dropped."""
    with pytest.raises(ParameterError, match="symmetric_fine is not a LoFTR option") as err:
        get_matcher(f"onnx:{patch_model}", symmetric_fine=True)
    assert err.value.parameter == "symmetric_fine"
    with pytest.raises(ParameterError, match="max_size is not an option of the sift matcher"):
        get_matcher("sift", max_size=1024)
    assert get_matcher("sift", ratio=0.7).ratio == 0.7
    # None takes the default (the model's threshold and border)
    m = get_matcher(f"onnx:{patch_model}", threshold=None, max_size=512)
    assert (m.options.threshold, m.options.border_rm, m.options.max_size) == (0.2, 1, 512)


@pytest.mark.parametrize("field,value,problem", [("threshold", 1.0, "must lie in [0, 1)"),
                                                 ("max_fine_std", 0.0, "must be positive"),
                                                 ("grid_shifts", 3, "must be 1, 2 or 4"),
                                                 ("border_rm", -1, "must be a non-negative"),
                                                 ("max_size", 0, "must be a positive"),
                                                 ("max_matches", 0, "must be at least 1")])
def test_loftr_options_name_the_bad_field(field, value, problem):
    with pytest.raises(ParameterError) as err:
        LoftrOptions(**{field: value})
    assert err.value.parameter == field and problem in err.value.problem


def test_dense_recipe_and_the_matchers_without_one():
    from nacmosaic.match.options import DEFAULT_MAX_FINE_STD, DENSE_GRID_SHIFTS

    dense = LoftrOptions(max_size=640, threshold=0.3).dense_variant()
    assert dense == LoftrOptions(max_size=640, threshold=0.3, two_way_fine=True,
                                 max_fine_std=DENSE_MAX_FINE_STD, grid_shifts=DENSE_GRID_SHIFTS)
    # +sharp on the plain grid takes the plain grid's limit
    assert LoftrOptions().with_sharp_fine().max_fine_std == DEFAULT_MAX_FINE_STD
    sift = get_matcher("sift")
    assert sift.dense_variant() is None and sift.grid_shifts == 1


def test_manifest_writer_reproduces_the_bundled_manifest(tmp_path):
    """Written from the bundled manifest's own fields, the writer's manifest reads back the same
    (the one reader and the one writer agree on the schema), with the graphs' sha256 unchanged."""
    from nacmosaic.match.manifest import bundled_manifest_path

    from nacmosaic.match.manifest import add_refine_graph

    bundled = read_model_manifest(find_model_manifest(None))
    assert bundled_manifest_path() == bundled.path
    for graph in (bundled.coarse, bundled.fine, bundled.refine):
        (tmp_path / graph.name).symlink_to(graph)
    meta = {k: v for k, v in bundled.meta.items()
            if k not in ("format", "version", "name", "coarse_output", "coarse_temperature", "coarse_stride",
                         "fine_stride", "fine_window", "coarse_offset", "threshold", "border_rm")}
    again = write_model_manifest(
        tmp_path / "loftr.json", tmp_path / bundled.coarse.name, tmp_path / bundled.fine.name, name=bundled.name,
        config=bundled.config, coarse_temperature=bundled.meta["coarse_temperature"],
        coarse_stride=bundled.coarse_stride, fine_stride=bundled.fine_stride, fine_window=bundled.fine_window,
        coarse_offset=bundled.coarse_offset, threshold=bundled.threshold, border_rm=bundled.border_rm, meta=meta)
    again = add_refine_graph(again.path, tmp_path / bundled.refine.name, bundled.refine_settings)
    moved = {"path": again.path, "coarse": again.coarse, "fine": again.fine, "refine": again.refine}
    assert replace(bundled, **moved) == again
    again.verify()
