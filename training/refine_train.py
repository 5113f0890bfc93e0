"""Training of the refinement stage (:mod:`training.refine_model`): ``nacmosaic train-refine``.

A run lives in one folder: ``last.pt`` (model, optimiser, step, random state; written every
``checkpoint_every`` steps and at the end, atomically, so a killed run resumes from it with
``--resume``), ``log.csv`` (training loss every ``log_every`` steps) and ``val.csv`` (scores on a
fixed validation set of an unseen DEM every ``val_every`` steps). The learning rate warms up
linearly, then follows a cosine to 5 % of its peak over ``steps``; ``time_budget_min`` ends a run
early, at a checkpoint.
"""

from __future__ import annotations

import csv
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from nacbase.atomic import atomic_output
from nacbase.errors import ModelError, ParameterError
from training.data import DataConfig
from training.refine_data import RefineDataConfig, RefinePatchSource
from training.refine_model import RefineNet, laplace_nll, normalise_patches
from training.sources import procedural_maps

log = logging.getLogger(__name__)

FORMAT = "nacmosaic-refine"
VERSION = 1
#: validation draws (regions x points) of the unseen DEM: 4096 patches, enough for medians to 0.01 px
VAL_REGIONS, VAL_PER_REGION = 128, 32
#: seed of the validation draw, fixed so every run and every step scores the same patches
VAL_SEED = 12345


@dataclass(frozen=True)
class RefineTrainConfig:
    """``out``: run folder. ``train_seeds`` / ``val_seed``: procedural DEMs (as LoFTR's training).
    ``steps``, ``regions`` x ``per_region`` patches per step, ``lr`` peak (AdamW), ``warmup`` steps.
    ``cache_dir``: where rendered maps are kept between runs (None: render every time)."""

    out: str
    train_seeds: tuple[int, ...] = tuple(range(1, 13))
    val_seed: int = 1000
    steps: int = 20000
    regions: int = 8
    per_region: int = 64
    lr: float = 2e-3
    warmup: int = 200
    weight_decay: float = 1e-4
    time_budget_min: float | None = None
    checkpoint_every: int = 250
    log_every: int = 50
    val_every: int = 1000
    seed: int = 0
    threads: int = 2
    cache_dir: str | None = None
    data: RefineDataConfig = field(default_factory=RefineDataConfig)

    def validate(self) -> None:
        """Raise :class:`ParameterError` naming the first unusable field."""
        for name in ("steps", "regions", "per_region", "checkpoint_every", "log_every", "val_every"):
            if getattr(self, name) < 1:
                raise ParameterError(name, f"must be at least 1 (got {getattr(self, name)})")
        if not self.lr > 0:
            raise ParameterError("lr", f"must be positive (got {self.lr})")
        if self.val_seed in self.train_seeds:
            raise ParameterError("val_seed", f"{self.val_seed} is also a training seed; validation must be unseen")


def save_refine_checkpoint(path: Path, model: RefineNet, optimizer=None, step: int = 0, extra: dict | None = None) -> None:
    """Write the model (and optimiser state, step, ``extra`` plain values) atomically."""
    payload = {"format": FORMAT, "version": VERSION, "patch": model.patch, "widths": list(model.widths),
               "hidden": model.head[1].out_features, "state_dict": model.state_dict(),
               "optimizer": optimizer.state_dict() if optimizer is not None else None,
               "step": int(step), "extra": extra or {}}
    with atomic_output(path, suffix=".tmp") as tmp:
        torch.save(payload, tmp)


def load_refine_checkpoint(path: str | Path) -> tuple[RefineNet, dict]:
    """``(model in eval mode, the checkpoint dict)``; ModelError when it is not a refinement checkpoint."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError) as err:
        raise ModelError(f"{path}: not a readable checkpoint ({str(err).splitlines()[0][:120]})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ModelError(f"{path}: not a refinement-stage checkpoint (format {FORMAT!r})")
    model = RefineNet(ckpt["patch"], tuple(ckpt["widths"]), ckpt["hidden"])
    model.load_state_dict(ckpt["state_dict"])
    return model.eval(), ckpt


def _learning_rate(cfg: RefineTrainConfig, step: int) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    frac = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * frac)))


@torch.no_grad()
def validation_scores(model: RefineNet, patches: np.ndarray, targets: np.ndarray) -> dict[str, float]:
    """Scores on fixed patches: median error (px) before and after the correction, share within
    0.25 / 0.5 px after, and the median error of the half of the patches the model is surest of."""
    model.eval()
    pred = model(normalise_patches(torch.from_numpy(patches))).numpy()
    model.train()
    before = np.linalg.norm(targets, axis=1)
    after = np.linalg.norm(pred[:, :2] - targets, axis=1)
    sure = pred[:, 2] <= np.median(pred[:, 2])
    return {"median_before_px": float(np.median(before)), "median_after_px": float(np.median(after)),
            "within_0.25_pct": 100.0 * float(np.mean(after < 0.25)),
            "within_0.5_pct": 100.0 * float(np.mean(after < 0.5)),
            "median_after_surest_half_px": float(np.median(after[sure]))}


def _append_csv(path: Path, row: dict) -> None:
    new = not path.exists()
    with path.open("a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


def _sources(cfg: RefineTrainConfig) -> tuple[RefinePatchSource, tuple[np.ndarray, np.ndarray]]:
    data_cfg = DataConfig(cache_dir=cfg.cache_dir)
    train_maps = [procedural_maps(s, data_cfg) for s in cfg.train_seeds]
    val_source = RefinePatchSource([procedural_maps(cfg.val_seed, data_cfg)], cfg.data)
    val = val_source.sample(np.random.default_rng(VAL_SEED), VAL_REGIONS, VAL_PER_REGION)
    return RefinePatchSource(train_maps, cfg.data), val


def train_refine(cfg: RefineTrainConfig, resume: bool = False) -> dict:
    """Train (or with ``resume`` continue from ``out/last.pt``) and return the last scores."""
    cfg.validate()
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    last = out / "last.pt"
    if last.exists() and not resume:
        raise ParameterError("out", f"{out} already holds a run (last.pt); pass --resume to continue it")
    source, (val_patches, val_targets) = _sources(cfg)
    model = RefineNet()
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, rng = 0, np.random.default_rng(cfg.seed)
    if resume and last.exists():
        model, ckpt = load_refine_checkpoint(last)
        optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        optimizer.load_state_dict(ckpt["optimizer"])
        step = int(ckpt["step"])
        rng.bit_generator.state = ckpt["extra"]["rng"]
        log.info("resumed %s at step %d", last, step)
    model.train()
    with atomic_output(out / "config.json") as tmp:
        tmp.write_text(_config_json(cfg))
    t_start, deadline = time.monotonic(), None
    if cfg.time_budget_min:
        deadline = t_start + 60.0 * cfg.time_budget_min
    losses, scores = [], {}
    while step < cfg.steps:
        for group in optimizer.param_groups:
            group["lr"] = _learning_rate(cfg, step)
        patches, targets = source.sample(rng, cfg.regions, cfg.per_region)
        pred = model(normalise_patches(torch.from_numpy(patches)))
        loss = laplace_nll(pred, torch.from_numpy(targets))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
        step += 1
        if step % cfg.log_every == 0:
            _append_csv(out / "log.csv", {"step": step, "loss": float(np.mean(losses)), "lr": _learning_rate(cfg, step),
                                          "seconds": round(time.monotonic() - t_start, 1)})
            losses = []
        out_of_time = deadline is not None and time.monotonic() > deadline
        if step % cfg.val_every == 0 or step == cfg.steps or out_of_time:
            scores = validation_scores(model, val_patches, val_targets)
            _append_csv(out / "val.csv", {"step": step, **{k: round(v, 4) for k, v in scores.items()}})
            log.info("step %d: %s", step, ", ".join(f"{k} {v:.3f}" for k, v in scores.items()))
        if step % cfg.checkpoint_every == 0 or step == cfg.steps or out_of_time:
            save_refine_checkpoint(last, model, optimizer, step, {"rng": rng.bit_generator.state})
        if out_of_time:
            log.info("time budget of %s min reached at step %d", cfg.time_budget_min, step)
            break
    return {"step": step, **scores}


def _config_json(cfg: RefineTrainConfig) -> str:
    import json

    return json.dumps(asdict(cfg), indent=2, default=str) + "\n"
