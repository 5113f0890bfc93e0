"""Trainer: the tiny config learns, checkpoints round-trip bit-identically, resume continues the
same run, bad checkpoints and configs give one-line errors."""

import csv
import json

import pytest
import torch
from typer.testing import CliRunner

from nacbase.errors import ModelError, OutputError, ParameterError
from training.checkpoint import load_checkpoint, save_checkpoint
from training.data import DataConfig, validation_pairs
from training.model import MODEL_CONFIGS, build_model, count_parameters
from training.schedule import lr_factor
from training.sources import MapPairSource, procedural_maps
from training.train import train
from training.train_config import TrainConfig

DCFG = DataConfig(crop=64, dem_shape=(160, 160), train_seeds=(1,), val_seed=2, min_matches=8)


@pytest.fixture(scope="module")
def pool():
    torch.manual_seed(0)
    source = MapPairSource([procedural_maps(1, DCFG)], DCFG)
    val = validation_pairs(MapPairSource([procedural_maps(2, DCFG)], DCFG), 2, seed=0)
    return source, val


class _StopAfter:
    """Pair source that raises KeyboardInterrupt (Ctrl-C) when batch ``n + 1`` starts."""

    def __init__(self, source, n_pairs):
        self.source, self.left = source, n_pairs

    def sample(self, rng, **kw):
        if self.left == 0:
            raise KeyboardInterrupt
        self.left -= 1
        return self.source.sample(rng, **kw)


def _cfg(out, steps, **kw):
    base = dict(model="tiny", steps=steps, batch=4, lr=3e-3, warmup=5, val_every=20, log_every=5, threads=1,
                ckpt_every=1000, data_config=DCFG)
    base.update(kw)
    return TrainConfig(out=str(out), **base)


def _losses(run):
    with open(run / "log.csv") as f:
        return [float(r["loss"]) for r in csv.DictReader(f)]


def _same_weights(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_tiny_loss_falls_and_checkpoint_reloads_bit_identically(tmp_path, pool):
    source, val = pool
    run = tmp_path / "run"
    summary = train(_cfg(run, 40), source=source, val_pairs=val)
    assert summary["step"] == 40 and not summary["interrupted"]
    losses = _losses(run)
    assert len(losses) == 8
    assert sum(losses[-2:]) / 2 < 0.85 * sum(losses[:2]) / 2, losses
    model, ck = load_checkpoint(run / "last.pt", expect_config="tiny")
    assert ck["step"] == 40 and model.config_name == "tiny"
    save_checkpoint(tmp_path / "again.pt", model, step=40)
    again, _ = load_checkpoint(tmp_path / "again.pt")
    assert _same_weights(model, again)
    im = torch.rand(1, 1, 64, 64)
    with torch.no_grad():
        assert torch.equal(model.forward_coarse(im, im)[0], again.forward_coarse(im, im)[0])
    with open(run / "val.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [20, 40]
    assert 0.0 <= float(rows[-1]["ra5_mnn"]) <= 1.0


def test_interrupt_and_resume_continue_the_same_run(tmp_path, pool):
    source, val = pool
    straight = tmp_path / "straight"
    train(_cfg(straight, 16, val_every=8), source=source, val_pairs=val)
    split = tmp_path / "split"
    first = train(_cfg(split, 16, val_every=8), source=_StopAfter(source, 8 * 4), val_pairs=val)
    assert first["interrupted"] and first["step"] == 8
    with pytest.raises(OutputError):
        train(_cfg(split, 16, val_every=8), source=source, val_pairs=val)
    second = train(_cfg(split, 16, val_every=8, resume=True), source=source, val_pairs=val)
    assert second["start_step"] == 8 and second["step"] == 16
    a, ca = load_checkpoint(straight / "last.pt")
    b, cb = load_checkpoint(split / "last.pt")
    assert _same_weights(a, b)
    for ga, gb in zip(ca["optimizer"]["state"].values(), cb["optimizer"]["state"].values()):
        assert torch.equal(ga["exp_avg"], gb["exp_avg"])


def test_bad_checkpoints_raise_model_error(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ModelError, match="junk.pt: not a readable checkpoint: not a PyTorch checkpoint"):
        load_checkpoint(junk)
    tiny = build_model("tiny")
    save_checkpoint(tmp_path / "tiny.pt", tiny)
    whole = (tmp_path / "tiny.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(whole[: len(whole) // 2])
    with pytest.raises(ModelError, match="cut.pt: not a readable checkpoint: truncated or corrupt"):
        load_checkpoint(tmp_path / "cut.pt")
    torch.save({"state_dict": {}, "module": torch.nn.Linear(2, 2)}, tmp_path / "pickled.pt")
    with pytest.raises(ModelError, match=r"holds a Python object \(torch.nn.modules.linear.Linear\)"):
        load_checkpoint(tmp_path / "pickled.pt")
    with pytest.raises(ModelError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(ModelError, match="does not match"):
        load_checkpoint(tmp_path / "tiny.pt", expect_config="lite")
    # weights of one config under another config's name
    payload = torch.load(tmp_path / "tiny.pt", weights_only=True)
    payload["config"] = MODEL_CONFIGS["lite"]
    torch.save(payload, tmp_path / "mixed.pt")
    with pytest.raises(ModelError, match="weights do not match"):
        load_checkpoint(tmp_path / "mixed.pt")


def test_full_config_is_kornia_loftr_and_loads_official_layout(tmp_path):
    from kornia.feature import LoFTR

    full = build_model("full")
    reference = LoFTR(pretrained=None)
    ours = {k: v.shape for k, v in full.state_dict().items()}
    theirs = {k: v.shape for k, v in reference.state_dict().items()}
    assert ours == theirs
    assert 11.0e6 < count_parameters(full) < 12.0e6
    # an official checkpoint: {"state_dict": {"matcher.<key>": ...}} and no config
    torch.save({"state_dict": {"matcher." + k: v for k, v in reference.state_dict().items()}}, tmp_path / "o.ckpt")
    model, _ = load_checkpoint(tmp_path / "o.ckpt")
    assert model.config_name == "full" and model.coarse_offset == -0.5
    assert torch.equal(model.state_dict()["backbone.conv1.weight"], reference.state_dict()["backbone.conv1.weight"])


def test_lr_schedule():
    cfg = TrainConfig(out="x", steps=1000, warmup=100, min_lr_ratio=0.1)
    assert lr_factor(0, cfg) == pytest.approx(0.01)
    assert lr_factor(99, cfg) == pytest.approx(1.0)
    assert lr_factor(550, cfg) == pytest.approx(0.55)
    assert lr_factor(1000, cfg) == pytest.approx(0.1)


def test_cli_train_synth(tmp_path):
    from nacmosaic.cli import app

    out = tmp_path / "cli-run"
    args = ["train-synth", "--out", str(out), "--config", "tiny", "--steps", "3", "--batch", "2", "--crop", "64",
            "--dem-size", "160", "--train-seeds", "1", "--val-seed", "2", "--val-pairs", "1", "--val-crop", "64",
            "--val-every", "3", "--threads", "1"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert (out / "last.pt").is_file() and (out / "val.csv").is_file()
    assert result.output.strip().endswith(f"stopped at step 3; checkpoint {out / 'last.pt'}")
    # each option sets its config field; every option left out keeps the config's default
    recorded = json.loads((out / "config.json").read_text())
    given = {"out": str(out), "model": "tiny", "steps": 3, "batch": 2, "val_pairs": 1, "val_crop": 64,
             "val_every": 3, "threads": 1}
    data = {"crop": 64, "dem_shape": [160, 160], "train_seeds": [1], "val_seed": 2,
            "cache_dir": str(tmp_path.resolve() / ".render-cache")}
    expected = json.loads(TrainConfig(**given, data_config=DataConfig(**{**data, "dem_shape": (160, 160),
                                                                          "train_seeds": (1,)})).record())
    assert recorded == expected
    assert {k: recorded[k] for k in given} == given
    assert {k: recorded["data_config"][k] for k in data} == data
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 1 and "already holds a run (last.pt); resume it" in again.output
    # a config field's error names the flag that sets it
    for flags, message in ((["--config", "huge"], "Error: --config 'huge' is not a model config"),
                           (["--hard-fraction", "2"], "Error: --hard-fraction must lie in [0, 1] (got 2.0)"),
                           (["--crop", "60"], "Error: --crop must be a multiple of 8"),
                           (["--dem-size", "100", "--crop", "128"], "Error: --dem-size (100, 100) is too small"),
                           (["--val-seed", "1", "--train-seeds", "1"], "Error: --val-seed 1 is also a training seed"),
                           (["--max-fine-matches", "0"], "Error: --max-fine-matches must be at least 1 (got 0)")):
        bad = CliRunner().invoke(app, ["train-synth", "--out", str(tmp_path / "b"), *flags])
        assert bad.exit_code == 1 and message in bad.output, bad.output
    assert not (tmp_path / "b").exists()


def test_map_pairs_follow_their_ground_truth_shift():
    # same sun on both maps and no augmentation: image1 at p + shift shows image0 at p
    cfg = DataConfig(crop=64, dem_shape=(160, 160), train_seeds=(1,), val_seed=2, anchor_suns=((90.0, 30.0),),
                     observation_suns=((90.0, 30.0),), augment=None, swap_prob=0.0, min_matches=1)
    source = MapPairSource([procedural_maps(3, cfg)], cfg)
    rng = __import__("numpy").random.default_rng(0)
    for _ in range(3):
        p = source.sample(rng)
        dx, dy = p["shift"]
        assert abs(dx) <= 0.35 * 64 + 1e-9 and abs(dy) <= 0.35 * 64 + 1e-9
        import cv2
        import numpy as np
        ref = p["image0"][16:48, 16:48]

        def err(ex, ey):   # image1 resampled at p + shift + (ex, ey) against image0 at p
            m = cv2.getRectSubPix(p["image1"], (32, 32), (31.5 + dx + ex, 31.5 + dy + ey))
            return float(np.abs(m - ref).mean())

        # the residual is the double bilinear resampling of rough terrain; any half-pixel error in
        # the shift would move the minimum off (0, 0)
        assert err(0, 0) < 0.06 * ref.mean()
        assert err(0, 0) < min(err(0.5, 0), err(-0.5, 0), err(0, 0.5), err(0, -0.5))
        assert err(0, 0) < 0.8 * min(err(2, 0), err(-2, 0), err(0, 2), err(0, -2))
        xy1, ok = p["point_map"](np.array([[10.0, 20.0]]))
        assert ok[0] and np.allclose(xy1, [[10.0 + dx, 20.0 + dy]])


def test_dataset_pairs_agree_with_the_dataset_correspondences(tmp_path):
    import numpy as np

    from synth.dem_source import DemSpec
    from synth.pairs import OrthoPairConfig, write_ortho_pairs
    from training.sources import DatasetPairSource

    out = write_ortho_pairs(tmp_path / "ds", DemSpec((192, 192), seed=4), 2,
                            OrthoPairConfig(window=(96, 80), n_correspondences=32, shadow_opening=0), seed=0)
    source = DatasetPairSource(out, DataConfig(crop=64, augment=None))
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(4):
        p = source.sample(rng)
        pair = source.ds[p["pair_index"]]
        dx, dy = pair.entry["offset"]
        (ox0, oy0), (ox1, oy1) = p["origin0"], p["origin1"]
        assert np.allclose(p["shift"], (ox0 + dx - ox1, oy0 + dy - oy1))
        corr = pair.correspondences
        xy1, ok = p["point_map"](corr[:, :2] - (ox0, oy0))
        expected = corr[:, 2:] - (ox1, oy1)
        assert np.allclose(xy1, expected)
        inside = (expected >= -0.5).all(1) & (expected <= 63.5).all(1)
        assert np.array_equal(ok, inside)
        checked += int(inside.sum())
    assert checked > 0


def test_black_level_augmentation_lifts_shadows_and_keeps_white():
    import numpy as np

    from training.augment import AugmentConfig, augment_image

    image = np.array([[0.0, 0.5, 1.0]], np.float32)
    only_black = AugmentConfig(black_level=(0.05, 0.1), black_level_prob=1.0, gain=(1.0, 1.0), gamma=(1.0, 1.0),
                               blur_prob=0.0, noise_std=(0.0, 0.0))
    out = augment_image(image, np.random.default_rng(0), only_black)
    assert 0.05 <= out[0, 0] <= 0.1 and out[0, 2] == pytest.approx(1.0)
    assert out[0, 1] == pytest.approx(out[0, 0] + (1 - out[0, 0]) * 0.5)
    off = AugmentConfig(black_level_prob=0.0, gain=(1.0, 1.0), gamma=(1.0, 1.0), blur_prob=0.0,
                        noise_std=(0.0, 0.0))
    assert np.array_equal(augment_image(image, np.random.default_rng(0), off), image)


def test_fine_heat_loss_trains_and_is_logged(tmp_path, pool):
    from training.losses import LossConfig

    source, val = pool
    run = tmp_path / "run"
    train(_cfg(run, 10, loss=LossConfig(fine_ce_weight=0.5)), source=source, val_pairs=val)
    with open(run / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows and all(float(r["fine_ce"]) > 0 for r in rows)
    with pytest.raises(ParameterError, match=r"fine_ce_weight must be a non-negative number \(got -1.0\)"):
        TrainConfig(out=str(tmp_path / "bad"), model="tiny", loss=LossConfig(fine_ce_weight=-1.0)).validate()


def test_training_scalars_go_to_tensorboard_when_it_is_installed(tmp_path, pool):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    source, val = pool
    run = tmp_path / "run"
    train(_cfg(run, 20, val_every=10), source=source, val_pairs=val)
    acc = EventAccumulator(str(run / "tensorboard"))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    assert {"train/loss", "train/coarse", "train/lr", "val/ra5"} <= set(tags)
    assert [e.step for e in acc.Scalars("val/ra5")] == [10, 20]
    with open(run / "log.csv") as f:
        logged = [float(r["loss"]) for r in csv.DictReader(f)]
    assert [round(e.value, 5) for e in acc.Scalars("train/loss")] == pytest.approx(logged, abs=1e-5)


def test_hard_fraction_draws_pairs_at_least_90_deg_apart(pool):
    import numpy as np

    from training.data import HARD_AZIMUTH_DEG, sample_batch
    from training.sources import _az_diff

    source, _ = pool

    def share_hard(fraction, seed):
        batch = sample_batch(source, np.random.default_rng(seed), 60, augment=False, hard_fraction=fraction)
        return np.mean([_az_diff(s0[0], s1[0]) >= HARD_AZIMUTH_DEG for s0, s1 in batch.suns])

    assert share_hard(1.0, 0) == 1.0
    # the uniform draw over 12 observation azimuths against 4 anchors leaves many easy pairs
    assert share_hard(0.0, 0) < 0.8
    assert 0.0 < share_hard(0.5, 0) < 1.0
    with pytest.raises(ParameterError, match=r"hard_fraction must lie in \[0, 1\] \(got 1.5\)"):
        TrainConfig(out="x", hard_fraction=1.5).validate()


def test_max_fine_matches_must_be_positive():
    from training.losses import LossConfig

    TrainConfig(out="x", loss=LossConfig(max_fine_matches=2048)).validate()
    with pytest.raises(ParameterError, match=r"max_fine_matches must be at least 1 \(got 0\)"):
        TrainConfig(out="x", loss=LossConfig(max_fine_matches=0)).validate()


def test_min_lit_fraction_decides_which_partly_lit_cells_are_matches(pool):
    import dataclasses

    import numpy as np

    from training.data import sample_batch
    from training.train import train_step

    source, _ = pool
    batch = sample_batch(source, np.random.default_rng(3), 2, augment=False)
    # columns 3-5 of every 8 sunlit: each anchor-centred 8 x 8 cell (anchors at x = 8c) is 3/8 lit
    lit = torch.zeros_like(batch.valid0)
    col = torch.arange(lit.shape[-1]) % 8
    lit[..., (col >= 3) & (col <= 5)] = True
    striped = dataclasses.replace(batch, valid0=batch.valid0 & lit, valid1=batch.valid1 & lit)

    def gt_matches(fraction):
        torch.manual_seed(0)
        model = build_model("tiny")
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        cfg = TrainConfig(out="x", model="tiny", min_lit_fraction=fraction, data_config=DCFG)
        return train_step(model, striped, opt, cfg, 0, torch.Generator().manual_seed(0))["gt_matches"]

    assert gt_matches(0.5) == 0
    assert gt_matches(0.25) > 0
    with pytest.raises(ParameterError, match=r"min_lit_fraction must lie in \(0, 1\] \(got 0.0\)"):
        TrainConfig(out="x", min_lit_fraction=0.0).validate()


def test_validation_interval_must_be_positive():
    # a zero interval would divide by zero at the first step, after the data is loaded
    with pytest.raises(ParameterError, match=r"val_every must be positive \(got 0\)"):
        TrainConfig(out="x", val_every=0).validate()
