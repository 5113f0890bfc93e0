"""The LoFTR trainer behind ``nacmosaic train-synth``.

One step: sample B pairs on the fly, coarse stage on both crops, ground-truth coarse matrix,
fine stage on (at most ``max_fine_matches``) ground-truth matches, focal + fine loss, AdamW with
linear warm-up and cosine decay (:mod:`training.schedule`). The run directory holds ``last.pt``
(every ``ckpt_every`` steps, every ``ckpt_minutes`` and on interrupt), ``best.pt`` (highest
validation score, :func:`training.validation.best_score`), ``config.json``, ``log.csv`` (loss per
logged step) and ``val.csv`` (validation RA-1/RA-5 and match count on a fixed set of unseen
opposite-sun pairs), both mirrored to ``tensorboard/`` when the tensorboard package is installed
(:mod:`training.runlog`). ``resume`` restores model, optimizer, LR schedule, step and the random
generators, so a resumed run continues the same sequence of batches.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nacbase.errors import ModelError, OutputError
from training.checkpoint import load_checkpoint, save_checkpoint
from training.data import chance_ra, sample_batch
from training.losses import loftr_loss
from training.model import FINE_WINDOW, LoFTRMatcher, build_model, count_parameters, fine_expectation
from training.onnx_import import is_onnx_init, model_from_onnx
from training.runlog import RunLog
from training.schedule import lr_factor, max_azimuth_difference, progress
from training.sources import build_source
from training.supervision import coarse_targets, fine_targets
from training.train_config import TrainConfig
from training.validation import best_score, default_validation, validate, validation_row

log = logging.getLogger(__name__)

#: training crops whose backbone statistics re-split the BatchNorms folded into an exported model
CALIBRATION_PAIRS = 16
#: the calibration crops come from a generator seeded ``seed + CALIBRATION_SEED_OFFSET``, apart from
#: the run's, so importing an exported model leaves the run's random stream unchanged
CALIBRATION_SEED_OFFSET = 99991
#: the generator that subsamples fine matches is seeded ``seed + FINE_SEED_OFFSET`` (its own stream)
FINE_SEED_OFFSET = 1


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


# --------------------------------------------------------------------------- setup

@dataclass
class _Run:
    """The state of one training session: what :func:`train` sets up and its steps advance."""

    cfg: TrainConfig
    out: Path
    model: LoFTRMatcher
    optimizer: torch.optim.Optimizer
    rng: np.random.Generator
    gen: torch.Generator
    source: Any
    val_pairs: list[dict]
    start: int
    best: float = -1.0
    elapsed_before: float = 0.0
    t_start: float = field(default_factory=time.time)
    #: the step reached, the step last validated and whether SIGTERM asked the run to stop
    step: int = 0
    last_val: int = -1
    stop: bool = False
    #: what the summary reports beyond the step: last validation, last loss, why the run stopped
    notes: dict[str, Any] = field(default_factory=dict)

    @property
    def last(self) -> Path:
        return self.out / "last.pt"

    def elapsed(self) -> float:
        """Seconds of the whole run so far (earlier sessions included)."""
        return self.elapsed_before + time.time() - self.t_start

    def extra(self) -> dict:
        """The trainer state saved in ``last.pt`` beside the weights."""
        return {"rng": _rng_state(self.rng, self.gen), "best_ra5": self.best,
                "train_config": self.cfg.record(), "elapsed_s": self.elapsed()}


def _run_dir(cfg: TrainConfig) -> Path:
    """The run directory, created; :class:`OutputError` when it already holds a run not resumed."""
    out = Path(cfg.out)
    if (out / "last.pt").exists() and not cfg.resume:
        raise OutputError(f"{out}: already holds a run (last.pt); resume it or choose another output directory")
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    return out


def _rng_state(rng: np.random.Generator, gen: torch.Generator) -> dict:
    return {"numpy": json.dumps(rng.bit_generator.state), "torch": torch.get_rng_state(),
            "fine": gen.get_state()}


def _restore_rng(state: dict, rng: np.random.Generator, gen: torch.Generator) -> None:
    rng.bit_generator.state = json.loads(state["numpy"])
    torch.set_rng_state(state["torch"])
    gen.set_state(state["fine"])


def _model_from_export(cfg: TrainConfig, source) -> LoFTRMatcher:
    """``init`` names an exported (ONNX) model: rebuild it in torch, BatchNorm statistics measured
    on augmented training crops (a generator of its own, so the run's random stream is unchanged)."""
    rng = np.random.default_rng(cfg.seed + CALIBRATION_SEED_OFFSET)
    batch = sample_batch(source, rng, CALIBRATION_PAIRS, augment=True)
    return model_from_onnx(cfg.init, torch.cat([batch.image0, batch.image1]), expect_config=cfg.model)


def _initial_model(cfg: TrainConfig, last: Path, source) -> tuple[LoFTRMatcher, dict | None, Any]:
    """The model to train, the checkpoint it resumes (or None) and the pair source, which an
    exported ``init`` needs built first (else ``source`` as given)."""
    if cfg.resume and last.exists():
        model, ck = load_checkpoint(last, expect_config=cfg.model if cfg.init is None else None)
        return model, ck, source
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
    return model, None, source


def _optimizer(model: LoFTRMatcher, cfg: TrainConfig) -> torch.optim.Optimizer:
    """AdamW with weight decay on weight matrices and kernels only (not on biases and norms)."""
    decay = [p for n, p in model.named_parameters() if p.dim() > 1]
    no_decay = [p for n, p in model.named_parameters() if p.dim() <= 1]
    return torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr)


def _setup(cfg: TrainConfig, source, val_pairs: list[dict] | None) -> _Run:
    """Validate, seed, build or resume the model and optimizer, then the data (in this order: the
    random streams depend on it)."""
    cfg.validate()
    out = _run_dir(cfg)
    torch.set_num_threads(max(1, cfg.threads))
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed + FINE_SEED_OFFSET)
    model, ck, source = _initial_model(cfg, out / "last.pt", source)
    model.to(torch.device(cfg.device)).train()
    optimizer = _optimizer(model, cfg)
    start, best, elapsed = 0, -1.0, 0.0
    if ck is not None:
        try:
            optimizer.load_state_dict(ck["optimizer"])
            _restore_rng(ck["extra"]["rng"], rng, gen)
        except (KeyError, TypeError, ValueError) as err:
            raise ModelError(f"{out / 'last.pt'}: checkpoint lacks the trainer state to resume from ({err})") from None
        start, best = int(ck["step"]), float(ck["extra"].get("best_ra5", -1.0))
        elapsed = float(ck["extra"].get("elapsed_s", 0.0))
        log.info("resumed %s at step %d", out / "last.pt", start)
    if source is None:
        source = build_source(cfg.data_config, data=cfg.data, dem=cfg.dem)
    if val_pairs is None:
        val_pairs = default_validation(cfg)
    (out / "config.json").write_text(cfg.record() + "\n")
    log.info("model %s: %.2f M parameters; %d validation pairs (chance RA-5 %.4f)", model.config_name,
             count_parameters(model) / 1e6, len(val_pairs), chance_ra(cfg.val_crop))
    return _Run(cfg, out, model, optimizer, rng, gen, source, val_pairs, start, best, elapsed, step=start)


# --------------------------------------------------------------------------- the loop

def _run_validation(run: _Run, runlog: RunLog) -> None:
    """Validate at ``run.step``, record the scores and keep ``best.pt`` when the score beats the best
    so far."""
    step = run.step
    v = validate(run.model, run.val_pairs)
    runlog.write_val(step, validation_row(step, v))
    log.info("step %d validation: RA-5 %.3f RA-1 %.3f, %.1f matches/pair (all mutual NN: RA-5 %.3f, %.1f)",
             step, v["ra5"], v["ra1"], v["matches"], v["ra5_mnn"], v["matches_mnn"])
    run.notes["val"] = v
    run.last_val = step
    score = best_score(v)
    if score > run.best:
        run.best = score
        save_checkpoint(run.out / "best.pt", run.model, None, step, {"val": v, "best_ra5": run.best})


def _out_of_time(run: _Run, deadline: float | None) -> float | None:
    """The run's progress fraction at ``run.step``, or None when the session limit or the run's
    time budget ends it here (noted in ``run.notes``)."""
    cfg = run.cfg
    if deadline is not None and time.time() > deadline:
        log.info("session time limit of %.1f min reached at step %d", cfg.max_minutes, run.step)
        run.notes["time_limited"] = True
        return None
    frac = progress(run.step, run.elapsed(), cfg)
    if frac >= 1.0:
        log.info("time budget of %.1f min spent at step %d", cfg.time_budget_min, run.step)
        run.notes["budget_spent"] = True
        return None
    return frac


def _one_step(run: _Run, frac: float) -> dict[str, float]:
    """Set the learning rate, draw a batch and take the optimisation step numbered ``run.step``."""
    cfg, step = run.cfg, run.step
    for group in run.optimizer.param_groups:
        group["lr"] = cfg.lr * lr_factor(step, cfg, frac)
    batch = sample_batch(run.source, run.rng, cfg.batch, max_azimuth_difference=max_azimuth_difference(step, cfg, frac),
                         hard_fraction=cfg.hard_fraction)
    return train_step(run.model, batch, run.optimizer, cfg, step, run.gen)


def _loop(run: _Run, runlog: RunLog) -> None:
    """Steps until ``steps``, a stop request or a time limit, advancing ``run.step``; logs,
    validates and checkpoints on their schedules as it goes."""
    cfg = run.cfg
    deadline = None if cfg.max_minutes is None else time.time() + 60.0 * cfg.max_minutes
    t_ckpt = time.time()
    runlog.restart_window_clock()
    while run.step < cfg.steps and not run.stop:
        frac = _out_of_time(run, deadline)
        if frac is None:
            break
        parts = _one_step(run, frac)
        run.step += 1
        step = run.step
        runlog.add_step(step, parts)
        if step % cfg.log_every == 0 or step == cfg.steps:
            row = runlog.write_train(step, run.elapsed(), run.optimizer.param_groups[0]["lr"])
            run.notes["last_loss"] = float(row["loss"])
        if step % cfg.val_every == 0 or step == cfg.steps:
            _run_validation(run, runlog)
            runlog.restart_window_clock()
        if step % cfg.ckpt_every == 0 or time.time() - t_ckpt > 60 * cfg.ckpt_minutes:
            save_checkpoint(run.last, run.model, run.optimizer, step, run.extra())
            t_ckpt = time.time()
    if run.step > run.start and run.last_val != run.step and not run.stop:
        _run_validation(run, runlog)  # stopped by a time limit: validate the final weights too


def train(cfg: TrainConfig, source=None, val_pairs: list[dict] | None = None) -> dict[str, Any]:
    """Run (or resume) a training run into ``cfg.out``; returns a summary dict.

    ``source``/``val_pairs`` override the pair source and validation set built from the config
    (tests pass small ones). Stops cleanly on Ctrl-C / SIGTERM after saving ``last.pt``.
    """
    run = _setup(cfg, source, val_pairs)

    def on_term(signum, frame):  # SIGTERM (kill, nohup shutdown) ends the run like Ctrl-C
        run.stop = True

    main_thread = threading.current_thread() is threading.main_thread()
    old_term = signal.signal(signal.SIGTERM, on_term) if main_thread else None
    runlog = RunLog(run.out, cfg.steps, run.start, cfg.batch)
    interrupted = False
    try:
        _loop(run, runlog)
    except KeyboardInterrupt:
        interrupted = True
        log.warning("interrupted at step %d: saving %s", run.step, run.last)
    finally:
        runlog.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    save_checkpoint(run.last, run.model, run.optimizer, run.step, run.extra())
    return {"out": str(run.out), "start_step": run.start, "interrupted": interrupted or run.stop, **run.notes,
            "step": run.step, "checkpoint": str(run.last), "best_score": run.best}


def train_synth(cfg: TrainConfig) -> dict[str, Any]:
    """``nacmosaic train-synth``: :func:`train` with the rendered maps cached, unless
    ``cfg.data_config.cache_dir`` says where, in ``.render-cache`` beside the run directory
    (shared by runs)."""
    if cfg.data_config.cache_dir is None:
        cache_dir = str(Path(cfg.out).resolve().parent / ".render-cache")
        cfg = replace(cfg, data_config=replace(cfg.data_config, cache_dir=cache_dir))
    return train(cfg)
