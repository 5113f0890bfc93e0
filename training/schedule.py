"""What changes over a training run: the share of the run done, the learning-rate multiplier
(linear warm-up, then a cosine) and the widest sun azimuth difference of the pairs drawn
(illumination curriculum). Steps count from 0; angles are in degrees.
"""

from __future__ import annotations

import math

from training.data import WIDEST_AZIMUTH_DEG
from training.train_config import TrainConfig

#: keeps the cosine's denominator positive when the warm-up is the whole run
_MIN_DECAY_SHARE = 1e-9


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
    t = min(1.0, max(0.0, (frac - w) / max(_MIN_DECAY_SHARE, 1.0 - w)))
    return cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


def max_azimuth_difference(step: int, cfg: TrainConfig, frac: float | None = None) -> float:
    """Largest sun azimuth difference (deg) of the pairs drawn at ``step`` (see ``curriculum_steps``)."""
    if cfg.curriculum_steps <= 0:
        return WIDEST_AZIMUTH_DEG
    frac = step / cfg.steps if frac is None else frac
    t = min(1.0, frac * cfg.steps / cfg.curriculum_steps)
    return cfg.curriculum_start_deg + (WIDEST_AZIMUTH_DEG - cfg.curriculum_start_deg) * t
