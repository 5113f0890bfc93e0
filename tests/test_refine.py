"""The full-resolution refinement stage: patch sampling, training patches, the training loop's
checkpoints and resume, the ONNX export and its use by the LoFTR pipeline."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from nacbase.errors import ModelError, ParameterError
from nacmosaic.match.manifest import MODELS_DIR, read_model_manifest
from nacmosaic.match.patches import extract_patches, patch_offsets
from training.refine_data import RefineDataConfig, RefinePatchSource
from training.refine_model import PATCH, RefineNet, laplace_nll, multiply_adds, normalise_patches
from training.refine_train import RefineTrainConfig, load_refine_checkpoint, train_refine
from training.sources import RenderedMaps

RAMP_X, RAMP_Y = 0.002, 0.001  # brightness per pixel along x and y of the ramp maps


def ramp_maps(size: int = 96) -> RenderedMaps:
    """Two identical 16-bit-like ramp "renders" (uint8 would quantise the ramp): brightness is
    linear in x and y, so a patch's mean is the brightness at its centre."""
    y, x = np.mgrid[0:size, 0:size].astype(np.float64)
    image = 0.1 + RAMP_X * x + RAMP_Y * y
    images = np.stack([image, image]) * 255.0
    return RenderedMaps(images, np.ones(images.shape, bool), [(0.0, 2.0), (90.0, 2.0)], [0], [1], "ramp")


def test_patches_sample_sub_pixel_positions_and_views():
    y, x = np.mgrid[0:40, 0:50].astype(np.float32)
    image = x + 100.0 * y  # bilinear sampling reproduces a linear image exactly
    centre = np.array([[20.25, 15.5]])
    patch = extract_patches(image, centre, 6)[0]
    g = patch_offsets(6)
    assert np.allclose(patch, (20.25 + g)[None, :] + 100.0 * (15.5 + g)[:, None], atol=1e-3)
    quarter = np.array([[0.0, -1.0], [1.0, 0.0]])  # patch x runs along image y
    turned = extract_patches(image, centre, 6, quarter)[0]
    assert np.allclose(turned, 20.25 - g[:, None] + 100.0 * (15.5 + g[None, :]), atol=1e-3)


def test_patches_are_exact_bilinear_samples_and_nan_where_the_point_is_not():
    from scipy.ndimage import map_coordinates

    rng = np.random.default_rng(1)
    image = rng.random((40, 50)).astype(np.float32)
    centres = np.array([[20.013, 15.49], [30.7, 22.001], [np.nan, 3.0]])  # not on OpenCV's 1/32 px grid
    g = patch_offsets(7)
    gx, gy = np.meshgrid(g, g)
    turn = np.array([[np.cos(0.1), -np.sin(0.1)], [np.sin(0.1), np.cos(0.1)]])
    for jac in (None, turn):
        patches = extract_patches(image, centres, 7, jac)
        for patch, (cx, cy) in zip(patches[:2], centres[:2]):
            ox, oy = (gx, gy) if jac is None else (turn[0, 0] * gx + turn[0, 1] * gy, turn[1, 0] * gx + turn[1, 1] * gy)
            ref = map_coordinates(image.astype(np.float64), [cy + oy, cx + ox], order=1)
            assert np.abs(patch - ref).max() < 1e-6
        assert np.isnan(patches[2]).all()


def test_training_patches_carry_the_correction_back_to_the_point():
    cfg = RefineDataConfig(region=64, augment=None, view_change_prob=0.0, same_sun_prob=0.0)
    patches, corrections = RefinePatchSource([ramp_maps()], cfg).sample(np.random.default_rng(3), 4, 16, augment=False)
    assert patches.shape == (64, 2, PATCH, PATCH) and corrections.shape == (64, 2)
    # patch1 sits at p - correction on the same ramp as patch0 at p (the two maps are identical)
    diff = patches[:, 1].mean(axis=(1, 2)) - patches[:, 0].mean(axis=(1, 2))
    assert np.allclose(diff, -(RAMP_X * corrections[:, 0] + RAMP_Y * corrections[:, 1]), atol=2e-5)
    assert np.abs(corrections).max() > 1.0  # the wide part of the simulated error is drawn


def test_network_starts_with_no_correction_and_counts_its_cost():
    net = RefineNet().eval()
    out = net(torch.randn(5, 2, PATCH, PATCH))
    assert torch.equal(out, torch.zeros(5, 3))
    with torch.no_grad():  # any weights: swapping the patches negates the correction
        for p in net.parameters():
            p.add_(0.1 * torch.randn_like(p))
        a = torch.randn(5, 2, PATCH, PATCH)
        ab, ba = net(a), net(a.flip(1))
        same = net(torch.cat([a[:, :1], a[:, :1]], 1))
    assert torch.allclose(ab[:, :2], -ba[:, :2], atol=1e-6) and torch.allclose(ab[:, 2], ba[:, 2], atol=1e-6)
    assert ab[:, :2].abs().max() > 1e-3 and same[:, :2].abs().max() < 1e-6
    assert multiply_adds(net) == 1_221_792
    target = torch.tensor([[1.0, -2.0]])
    sure_right = laplace_nll(torch.tensor([[1.0, -2.0, -3.0]]), target)
    sure_wrong = laplace_nll(torch.tensor([[0.0, 0.0, -3.0]]), target)
    unsure_wrong = laplace_nll(torch.tensor([[0.0, 0.0, 1.0]]), target)
    assert sure_right < unsure_wrong < sure_wrong


def test_training_checkpoints_and_resumes(tmp_path, monkeypatch):
    import training.refine_train as rt

    maps = ramp_maps()
    data = RefineDataConfig(region=64, augment=None)
    monkeypatch.setattr(rt, "VAL_REGIONS", 2)
    monkeypatch.setattr(rt, "procedural_maps", lambda seed, cfg: maps)
    cfg = RefineTrainConfig(out=str(tmp_path / "run"), train_seeds=(1,), steps=6, regions=2, per_region=8,
                            warmup=2, checkpoint_every=3, log_every=3, val_every=3, time_budget_min=None, data=data)
    train_refine(RefineTrainConfig(**{**cfg.__dict__, "steps": 3}))
    with pytest.raises(ParameterError, match="already holds a run"):
        train_refine(cfg)
    summary = train_refine(cfg, resume=True)
    assert summary["step"] == 6
    _, ckpt = load_refine_checkpoint(tmp_path / "run" / "last.pt")
    assert ckpt["step"] == 6
    assert [int(r.split(",")[0]) for r in (tmp_path / "run" / "val.csv").read_text().split()[1:]] == [3, 6]


def _sure_net() -> RefineNet:
    """A network with random corrections of a few tenths of a pixel, sure of every one."""
    torch.manual_seed(0)
    net = RefineNet()
    with torch.no_grad():
        net.head[-1].weight.normal_(0.0, 5.0)
        net.head[-1].bias.copy_(torch.tensor([0.0, 0.0, -4.0]))
    return net.eval()


def test_exported_stage_moves_the_matches_it_is_sure_of(tmp_path):
    from training.refine_export import attach_refine
    from training.refine_train import save_refine_checkpoint
    from nacmosaic.match.loftr_onnx import LoftrOnnxMatcher
    from nacmosaic.match.loftr_prepare import prepare_pair
    from nacmosaic.match.options import LoftrOptions

    for name in ("loftr.json", "loftr.coarse.onnx", "loftr.fine.onnx"):
        shutil.copy(MODELS_DIR / name, tmp_path / name)
    net = _sure_net()
    save_refine_checkpoint(tmp_path / "r.pt", net)
    attach_refine(tmp_path / "r.pt", tmp_path / "loftr.json", iterations=1)
    manifest = read_model_manifest(tmp_path / "loftr.json")
    assert manifest.refine == tmp_path / "loftr.refine.onnx" and manifest.refine_settings["patch"] == PATCH

    rng = np.random.default_rng(0)
    image = (rng.random((200, 240)) * 255).astype(np.uint8)
    image = np.kron(image[:100, :120], np.ones((2, 2), np.uint8))  # some structure at 2 px
    other = np.roll(image, (1, 2), axis=(0, 1))  # patches that differ, so the network has something to move
    plain = LoftrOnnxMatcher(tmp_path / "loftr.json", LoftrOptions(refine=False)).match(image, other)
    moved = LoftrOnnxMatcher(tmp_path / "loftr.json").match(image, other)
    assert len(plain) > 20 and len(moved) == len(plain) and moved.info["refined"] == len(moved)
    pair = prepare_pair(image, other, None, None, 1024, 8)  # the working images the pipeline refines on
    patches = np.stack([extract_patches(pair.tensor0[0, 0], plain.points0, PATCH),
                        extract_patches(pair.tensor1[0, 0], plain.points1, PATCH)], 1)
    with torch.no_grad():
        expected = net(normalise_patches(torch.from_numpy(patches.astype(np.float32)))).numpy()[:, :2]
    assert np.abs(expected).max() > 0.05  # the test means something only if the matches move
    assert np.allclose(moved.points1 - plain.points1, expected, atol=1e-4)

    # on four grid shifts too (each shift's matches refined on its own shifted images)
    dense = LoftrOnnxMatcher(tmp_path / "loftr.json", LoftrOptions(grid_shifts=4)).match(image, other)
    assert dense.info["refined"] == len(dense) > len(moved)

    data = json.loads((tmp_path / "loftr.json").read_text())
    data["refine"]["sha256"] = "0" * 64
    (tmp_path / "loftr.json").write_text(json.dumps(data))
    with pytest.raises(ModelError, match="sha256 mismatch"):
        LoftrOnnxMatcher(tmp_path / "loftr.json")
