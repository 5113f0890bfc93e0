"""The LoFTR trainer behind ``nacmosaic train-synth``.

One step: sample B pairs on the fly, coarse stage on both crops, ground-truth coarse matrix,
fine stage on (at most ``max_fine_matches``) ground-truth matches, focal + fine loss, AdamW with
linear warm-up and cosine decay. The run directory holds ``last.pt`` (every ``ckpt_every`` steps,
every ``ckpt_minutes`` and on interrupt), ``best.pt`` (highest validation RA-5), ``log.csv`` (loss
per logged step) and ``val.csv`` (validation RA-1/RA-5 and match count on a fixed set of unseen
180-deg azimuth-difference pairs), both mirrored to ``tensorboard/`` when the tensorboard package
is installed. ``resume`` restores model, optimizer, LR schedule, step and the
random generators, so a resumed run continues the same sequence of batches.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import signal
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nacbase.errors import InputError, ModelError, OutputError
from nacbase.progress import progress_enabled
from training.checkpoint import load_checkpoint, save_checkpoint
from training.data import DataConfig, MapPairSource, build_source, chance_ra, collate, procedural_maps, \
    sample_batch, validation_pairs
from training.losses import LossConfig, loftr_loss
from training.model import FINE_WINDOW, MODEL_CONFIGS, LoFTRMatcher, build_model, count_parameters, fine_expectation
from training.onnx_import import is_onnx_init, model_from_onnx
from training.supervision import coarse_targets, fine_targets
from training.tblog import ScalarLog

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """Trainer settings. ``lr`` peak learning rate, reached after ``warmup`` steps and decayed by a
    cosine to ``lr * min_lr_ratio`` at ``steps``; ``fine_start`` the step from which the fine loss
    counts (coarse-first curriculum); ``curriculum_steps`` > 0 widens the largest sun azimuth
    difference of training pairs linearly from ``curriculum_start_deg`` to 180 deg over that many
    steps (illumination curriculum); ``hard_fraction`` of the pairs are drawn with sun azimuths at
    least 90 deg apart (:data:`~training.data.HARD_AZIMUTH_DEG`; 0 = uniform draw);
    ``min_lit_fraction``: a coarse cell is a ground-truth match only when at least this share of
    its 8 x 8 pixels is valid and sunlit in both images (a cell below it is a negative);
    ``max_minutes`` stops this session of the run after that many minutes (checkpoint kept,
    resumable); ``time_budget_min`` is the wall time of the whole run
    (all sessions): the LR schedule and curriculum follow :func:`progress` and the run ends when
    the budget is spent (not deterministic, unlike a step-only run); ``val_every`` steps between
    validations on ``val_pairs``
    pairs of ``val_crop`` px; ``threads`` torch CPU threads."""

    out: str
    model: str = "lite"
    steps: int = 5000
    batch: int = 4
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup: int = 200
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    fine_start: int = 0
    curriculum_steps: int = 0
    curriculum_start_deg: float = 30.0
    hard_fraction: float = 0.0
    min_lit_fraction: float = 0.5
    seed: int = 0
    device: str = "cpu"
    threads: int = 2
    ckpt_every: int = 500
    ckpt_minutes: float = 4.0
    val_every: int = 250
    val_pairs: int = 12
    val_crop: int = 320
    log_every: int = 10
    max_minutes: float | None = None
    time_budget_min: float | None = None
    init: str | None = None
    resume: bool = False
    data: str | None = None
    dem: str | None = None
    data_config: DataConfig = field(default_factory=DataConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    def validate(self) -> None:
        """Raise :class:`InputError` for unusable settings."""
        if self.model not in MODEL_CONFIGS:
            raise InputError(f"--config {self.model!r}: unknown model config (choose from {', '.join(MODEL_CONFIGS)})")
        if self.steps < 1 or self.batch < 1:
            raise InputError(f"--steps {self.steps} / --batch {self.batch}: must be positive")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise InputError(f"--lr {self.lr}: must be a positive number")
        if self.device not in ("cpu", "cuda"):
            raise InputError(f"--device {self.device!r}: choose cpu or cuda")
        if self.device == "cuda" and not torch.cuda.is_available():
            raise InputError("--device cuda: no CUDA device is available")
        if not (self.loss.fine_ce_weight >= 0 and math.isfinite(self.loss.fine_ce_weight)):
            raise InputError(f"--fine-ce-weight {self.loss.fine_ce_weight}: must be a non-negative number")
        if self.loss.max_fine_matches < 1:
            raise InputError(f"--max-fine-matches {self.loss.max_fine_matches}: must be at least 1")
        if not 0.0 <= self.hard_fraction <= 1.0:
            raise InputError(f"--hard-fraction {self.hard_fraction}: must lie in [0, 1]")
        if not 0.0 < self.min_lit_fraction <= 1.0:
            raise InputError(f"--min-lit-fraction {self.min_lit_fraction}: must lie in (0, 1]")
        if self.val_crop % 8:
            raise InputError(f"val_crop {self.val_crop}: must be a multiple of 8")
        self.data_config.validate()


def progress(step: int, elapsed_s: float, cfg: TrainConfig) -> float:
    """Fraction of the run done: ``step / steps``, or the elapsed share of ``time_budget_min`` when
    that is larger (so a slow machine still completes the LR schedule and curriculum in time)."""
    p = step / cfg.steps
    if cfg.time_budget_min:
        p = max(p, elapsed_s / (60.0 * cfg.time_budget_min))
    return min(1.0, p)


def lr_factor(step: int, cfg: TrainConfig, frac: float | None = None) -> float:
    """Multiplier of the peak LR: linear warm-up over ``warmup`` steps, then a cosine to
    ``min_lr_ratio`` at the end of the run (``frac`` = :func:`progress`, default ``step / steps``)."""
    if step < cfg.warmup:
        return (step + 1) / cfg.warmup
    frac = step / cfg.steps if frac is None else frac
    w = cfg.warmup / cfg.steps
    t = min(1.0, max(0.0, (frac - w) / max(1e-9, 1.0 - w)))
    return cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


def max_azimuth_difference(step: int, cfg: TrainConfig, frac: float | None = None) -> float:
    """Largest sun azimuth difference (deg) of the pairs drawn at ``step`` (see ``curriculum_steps``)."""
    if cfg.curriculum_steps <= 0:
        return 180.0
    frac = step / cfg.steps if frac is None else frac
    t = min(1.0, frac * cfg.steps / cfg.curriculum_steps)
    return cfg.curriculum_start_deg + (180.0 - cfg.curriculum_start_deg) * t


def train_step(model, batch, optimizer, cfg: TrainConfig, step: int, generator: torch.Generator) -> dict[str, float]:
    """One optimisation step on a :class:`training.data.PairBatch`; returns the loss parts."""
    dev = next(model.parameters()).device
    model.train()
    im0, im1 = batch.image0.to(dev), batch.image1.to(dev)
    gt = coarse_targets(batch.mapping, tuple(im0.shape[2:]), batch.valid0, batch.valid1,
                        min_valid_fraction=cfg.min_lit_fraction)
    conf, ff0, ff1 = model.forward_coarse(im0, im1)
    b, i, j, offsets = fine_targets(gt, cfg.loss.max_fine_matches, generator)
    loss_cfg = cfg.loss if step >= cfg.fine_start else replace(cfg.loss, fine_weight=0.0, fine_ce_weight=0.0)
    if b.numel() and (loss_cfg.fine_weight > 0 or loss_cfg.fine_ce_weight > 0):
        logits = model.fine_logits(ff0, ff1, b.to(dev), i.to(dev), j.to(dev))
        expec = fine_expectation(logits)
    else:
        expec, offsets = conf.new_zeros((0, 3)), conf.new_zeros((0, 2))
        logits = conf.new_zeros((0, FINE_WINDOW * FINE_WINDOW))
    loss, parts = loftr_loss(conf, gt.matrix.to(dev), expec, offsets.to(dev), loss_cfg, fine_logits=logits)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if cfg.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    optimizer.step()
    parts["gt_matches"] = float(gt.b_ids.numel()) / im0.shape[0]
    return parts


@torch.no_grad()
def validate(model, pairs: list[dict], threshold: float | None = None) -> dict[str, float]:
    """RA-1/RA-5 (fraction of matches within 1 / 5 px of the ground truth, pooled over pairs) and
    mean match count per pair at the model's threshold (or ``threshold``); ``ra5_mnn`` and
    ``matches_mnn`` the same for every mutual nearest neighbour (threshold 0), which shows learning
    before the confidences pass the threshold."""
    was_training = model.training
    model.eval()
    dev = next(model.parameters()).device
    thr = model.config["match"]["thr"] if threshold is None else float(threshold)
    n_ok1 = n_ok5 = n_all = m_ok5 = m_all = 0
    for p in pairs:
        b = collate([p])
        out = model(b.image0.to(dev), b.image1.to(dev), threshold=0.0)
        p0 = out["points0"].cpu().numpy().astype(np.float64)
        p1 = out["points1"].cpu().numpy().astype(np.float64)
        conf = out["confidence"].cpu().numpy()
        if len(p0) == 0:
            continue
        gt1, ok = p["point_map"](p0)
        err = np.linalg.norm(gt1 - p1, axis=1)
        err[~ok] = np.inf
        m_all += len(p0)
        m_ok5 += int((err < 5.0).sum())
        keep = conf > thr
        n_all += int(keep.sum())
        n_ok1 += int((err[keep] < 1.0).sum())
        n_ok5 += int((err[keep] < 5.0).sum())
    model.train(was_training)
    n = max(1, len(pairs))
    return {"ra1": n_ok1 / n_all if n_all else 0.0, "ra5": n_ok5 / n_all if n_all else 0.0,
            "matches": n_all / n, "ra5_mnn": m_ok5 / m_all if m_all else 0.0, "matches_mnn": m_all / n}


class _Bar:
    """A rich progress bar with loss and pairs/s when progress is enabled, else periodic log lines."""

    def __init__(self, total: int, start: int):
        self.total, self.start = total, start
        self.bar = None
        if progress_enabled():
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                       TimeRemainingColumn)
            self.bar = Progress(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TextColumn("eta"),
                                TimeRemainingColumn(), console=Console(stderr=True))
            self.bar.start()
            self.task = self.bar.add_task("train", total=total, completed=start, info="")

    def update(self, step: int, info: str, log_line: bool) -> None:
        if self.bar is not None:
            self.bar.update(self.task, completed=step, info=info)
        elif log_line:
            log.info("step %d/%d %s", step, self.total, info)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _append_csv(path: Path, row: dict) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


def _rng_state(rng: np.random.Generator, gen: torch.Generator) -> dict:
    return {"numpy": json.dumps(rng.bit_generator.state), "torch": torch.get_rng_state(),
            "fine": gen.get_state()}


def _restore_rng(state: dict, rng: np.random.Generator, gen: torch.Generator) -> None:
    rng.bit_generator.state = json.loads(state["numpy"])
    torch.set_rng_state(state["torch"])
    gen.set_state(state["fine"])


def _config_record(cfg: TrainConfig) -> str:
    return json.dumps(asdict(cfg), sort_keys=True, default=str)


#: training crops whose backbone statistics re-split the BatchNorms folded into an exported model
CALIBRATION_PAIRS = 16


def _model_from_export(cfg: TrainConfig, source) -> LoFTRMatcher:
    """``--init`` names an exported (ONNX) model: rebuild it in torch, BatchNorm statistics measured
    on augmented training crops (a generator of its own, so the run's random stream is unchanged)."""
    batch = sample_batch(source, np.random.default_rng(cfg.seed + 99991), CALIBRATION_PAIRS, augment=True)
    return model_from_onnx(cfg.init, torch.cat([batch.image0, batch.image1]), expect_config=cfg.model)


def train(cfg: TrainConfig, source=None, val_pairs: list[dict] | None = None) -> dict[str, Any]:
    """Run (or resume) a training run into ``cfg.out``; returns a summary dict.

    ``source``/``val_pairs`` override the pair source and validation set built from the config
    (tests pass small ones). Stops cleanly on Ctrl-C / SIGTERM after saving ``last.pt``.
    """
    cfg.validate()
    out = Path(cfg.out)
    last = out / "last.pt"
    if last.exists() and not cfg.resume:
        raise OutputError(f"{out}: already holds a run (last.pt); pass --resume to continue it or choose "
                          "another --out")
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, cfg.threads))
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    dev = torch.device(cfg.device)

    if cfg.resume and last.exists():
        model, ck = load_checkpoint(last, expect_config=cfg.model if cfg.init is None else None)
        start = int(ck["step"])
    else:
        ck = None
        start = 0
        if is_onnx_init(cfg.init):
            if source is None:
                source = build_source(cfg.data_config, data=cfg.data, dem=cfg.dem)
            model = _model_from_export(cfg, source)
        elif cfg.init is not None:
            model, _ = load_checkpoint(cfg.init, expect_config=cfg.model)
        else:
            model = build_model(cfg.model)
        # our supervision puts coarse cell (c, r) on pixel 8 (c, r), whatever the initial weights
        model.coarse_offset = 0.0
    model.to(dev).train()
    decay = [p for n, p in model.named_parameters() if p.dim() > 1]
    no_decay = [p for n, p in model.named_parameters() if p.dim() <= 1]
    optimizer = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                                   {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr)
    best = -1.0
    if ck is not None:
        try:
            optimizer.load_state_dict(ck["optimizer"])
            _restore_rng(ck["extra"]["rng"], rng, gen)
        except (KeyError, TypeError, ValueError) as err:
            raise ModelError(f"{last}: checkpoint lacks trainer state for --resume ({err})") from None
        best = float(ck["extra"].get("best_ra5", -1.0))
        log.info("resumed %s at step %d", last, start)

    if source is None:
        source = build_source(cfg.data_config, data=cfg.data, dem=cfg.dem)
    if val_pairs is None:
        val_pairs = default_validation(cfg)
    (out / "config.json").write_text(_config_record(cfg) + "\n")
    log.info("model %s: %.2f M parameters; %d validation pairs (chance RA-5 %.4f)", model.config_name,
             count_parameters(model) / 1e6, len(val_pairs), chance_ra(cfg.val_crop))

    def extra(step: int) -> dict:
        return {"rng": _rng_state(rng, gen), "best_ra5": best,
                "train_config": _config_record(cfg), "elapsed_s": elapsed + time.time() - t_start}

    elapsed = float(ck["extra"].get("elapsed_s", 0.0)) if ck is not None else 0.0
    t_start = time.time()
    t_ckpt = time.time()
    stop = {"flag": False}

    def on_term(signum, frame):  # SIGTERM (kill, nohup shutdown) ends the run like Ctrl-C
        stop["flag"] = True

    old_term = signal.signal(signal.SIGTERM, on_term) if _main_thread() else None
    bar = _Bar(cfg.steps, start)
    scalars = ScalarLog(out)
    step = start
    last_val = -1
    summary: dict[str, Any] = {"out": str(out), "start_step": start, "interrupted": False}
    window: list[dict] = []

    def run_validation() -> None:
        nonlocal best, last_val
        v = validate(model, val_pairs)
        val_row = {"step": step, "ra1": f"{v['ra1']:.4f}", "ra5": f"{v['ra5']:.4f}",
                   "matches": f"{v['matches']:.1f}", "ra5_mnn": f"{v['ra5_mnn']:.4f}",
                   "matches_mnn": f"{v['matches_mnn']:.1f}"}
        _append_csv(out / "val.csv", val_row)
        scalars.write("val", step, val_row)
        log.info("step %d validation: RA-5 %.3f RA-1 %.3f, %.1f matches/pair (all mutual NN: RA-5 %.3f, %.1f)",
                 step, v["ra5"], v["ra1"], v["matches"], v["ra5_mnn"], v["matches_mnn"])
        summary["val"] = v
        last_val = step
        # RA-5 counts only with enough matches, so that a handful of lucky ones never wins
        score = v["ra5"] * min(1.0, v["matches"] / 20.0)
        if score > best:
            best = score
            save_checkpoint(out / "best.pt", model, None, step, {"val": v, "best_ra5": best})

    try:
        deadline = None if cfg.max_minutes is None else time.time() + 60.0 * cfg.max_minutes
        t_win = time.time()
        while step < cfg.steps and not stop["flag"]:
            if deadline is not None and time.time() > deadline:
                log.info("session time limit of %.1f min reached at step %d", cfg.max_minutes, step)
                summary["time_limited"] = True
                break
            frac = progress(step, elapsed + time.time() - t_start, cfg)
            if frac >= 1.0:
                log.info("time budget of %.1f min spent at step %d", cfg.time_budget_min, step)
                summary["budget_spent"] = True
                break
            for group in optimizer.param_groups:
                group["lr"] = cfg.lr * lr_factor(step, cfg, frac)
            batch = sample_batch(source, rng, cfg.batch,
                                 max_azimuth_difference=max_azimuth_difference(step, cfg, frac),
                                 hard_fraction=cfg.hard_fraction)
            parts = train_step(model, batch, optimizer, cfg, step, gen)
            step += 1
            window.append(parts)
            if step % cfg.log_every == 0 or step == cfg.steps:
                dt = time.time() - t_win
                row = {"step": step, "time_s": round(elapsed + time.time() - t_start, 1),
                       "lr": f"{optimizer.param_groups[0]['lr']:.3e}",
                       "loss": f"{np.mean([w['loss'] for w in window]):.5f}",
                       "coarse": f"{np.mean([w['coarse'] for w in window]):.5f}",
                       "fine": f"{np.mean([w['fine'] for w in window]):.5f}",
                       **({"fine_ce": f"{np.mean([w['fine_ce'] for w in window]):.5f}"}
                          if "fine_ce" in window[0] else {}),
                       "gt_matches": f"{np.mean([w['gt_matches'] for w in window]):.1f}",
                       "pairs_per_s": f"{len(window) * cfg.batch / max(dt, 1e-9):.2f}"}
                _append_csv(out / "log.csv", row)
                scalars.write("train", step, row)
                bar.update(step, f"loss {row['loss']} {row['pairs_per_s']} pairs/s", True)
                summary["last_loss"] = float(row["loss"])
                window, t_win = [], time.time()
            else:
                bar.update(step, "", False)
            if step % cfg.val_every == 0 or step == cfg.steps:
                run_validation()
                t_win = time.time()
            if step % cfg.ckpt_every == 0 or time.time() - t_ckpt > 60 * cfg.ckpt_minutes:
                save_checkpoint(last, model, optimizer, step, extra(step))
                t_ckpt = time.time()
        if step > start and last_val != step and not stop["flag"]:
            run_validation()  # stopped by a time limit: validate the final weights too
    except KeyboardInterrupt:
        summary["interrupted"] = True
        log.warning("interrupted at step %d: saving %s", step, last)
    finally:
        bar.close()
        scalars.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    if stop["flag"]:
        summary["interrupted"] = True
    save_checkpoint(last, model, optimizer, step, extra(step))
    summary.update({"step": step, "checkpoint": str(last), "best_score": best})
    return summary


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def default_validation(cfg: TrainConfig) -> list[dict]:
    """The fixed validation set: ``val_pairs`` 180-deg azimuth-difference pairs of ``val_crop`` px
    from the unseen DEM (``data_config.val_seed``)."""
    dcfg = replace(cfg.data_config, crop=cfg.val_crop)
    source = MapPairSource([procedural_maps(dcfg.val_seed, dcfg)], dcfg)
    return validation_pairs(source, cfg.val_pairs, seed=12345, azimuth_difference=180.0)


def train_synth(out: str | os.PathLike, model: str = "lite", data: str | None = None, dem: str | None = None,
                steps: int = 5000, batch: int = 4, lr: float = 1e-3, init: str | None = None,
                device: str = "cpu", resume: bool = False, seed: int = 0, crop: int = 256,
                threads: int = 2, warmup: int = 200, val_every: int = 250, ckpt_every: int = 500,
                ckpt_minutes: float = 4.0, max_minutes: float | None = None, time_budget_min: float | None = None,
                fine_start: int = 0, fine_ce_weight: float = 0.0, max_fine_matches: int = 512,
                curriculum_steps: int = 0, hard_fraction: float = 0.0, min_lit_fraction: float = 0.5,
                train_seeds: tuple[int, ...] = (1, 2, 3, 4), val_seed: int = 1000,
                dem_size: int = 1024, val_pairs: int = 12, val_crop: int = 320,
                cache_dir: str | None = None) -> dict[str, Any]:
    """``nacmosaic train-synth``: build the configs from plain options and :func:`train`.

    ``crop`` is the training crop side in pixels; ``dem_size`` the side of the procedural DEMs
    (pixels, 10 m/px); ``val_pairs`` pairs of ``val_crop`` px form the validation set;
    ``cache_dir`` holds rendered maps (default ``<out>/../.render-cache``, shared by runs).
    """
    if cache_dir is None:
        cache_dir = str(Path(out).resolve().parent / ".render-cache")
    dcfg = DataConfig(crop=crop, train_seeds=tuple(train_seeds), val_seed=val_seed, cache_dir=cache_dir,
                      dem_shape=(dem_size, dem_size))
    cfg = TrainConfig(out=str(out), model=model, steps=steps, batch=batch, lr=lr, init=init, device=device,
                      resume=resume, seed=seed, threads=threads, warmup=warmup, val_every=val_every,
                      ckpt_every=ckpt_every, ckpt_minutes=ckpt_minutes, max_minutes=max_minutes,
                      time_budget_min=time_budget_min, fine_start=fine_start, curriculum_steps=curriculum_steps,
                      hard_fraction=hard_fraction, min_lit_fraction=min_lit_fraction, data=data, dem=dem,
                      val_pairs=val_pairs, val_crop=val_crop,
                      data_config=dcfg, loss=LossConfig(fine_ce_weight=fine_ce_weight,
                                                         max_fine_matches=max_fine_matches))
    return train(cfg)
