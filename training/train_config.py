"""Settings of a training run (:class:`TrainConfig`), the one object the ``train-synth`` command
builds and :func:`training.train.train` consumes. It nests the data settings
(:class:`~training.data.DataConfig`) and the loss settings (:class:`~training.losses.LossConfig`);
:meth:`TrainConfig.validate` checks all three and raises :class:`ParameterError` naming the field.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field

import torch

from nacbase.errors import ParameterError
from training.data import DataConfig
from training.losses import LossConfig
from training.model import COARSE_STRIDE, MODEL_CONFIGS

#: devices a run may train on
DEVICES = ("cpu", "cuda")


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
    resumable); ``time_budget_min`` is the wall time of the whole run (all sessions): the LR
    schedule and curriculum follow :func:`training.schedule.progress` and the run ends when the
    budget is spent (not deterministic, unlike a step-only run); ``val_every`` steps between
    validations on ``val_pairs`` pairs of ``val_crop`` px; ``threads`` torch CPU threads;
    ``init`` a checkpoint or exported model to start from; ``data``/``dem`` a pair dataset
    directory or a DEM file to train on instead of procedural DEMs."""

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
        """Raise :class:`ParameterError` naming the first unusable field (here, in ``loss`` or in
        ``data_config``)."""
        if self.model not in MODEL_CONFIGS:
            raise ParameterError("model", f"{self.model!r} is not a model config (choose from "
                                 f"{', '.join(MODEL_CONFIGS)})")
        for name in ("steps", "batch", "val_every"):
            if getattr(self, name) < 1:
                raise ParameterError(name, f"must be positive (got {getattr(self, name)})")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ParameterError("lr", f"must be a positive number (got {self.lr})")
        self._validate_device()
        self.loss.validate()
        if not 0.0 <= self.hard_fraction <= 1.0:
            raise ParameterError("hard_fraction", f"must lie in [0, 1] (got {self.hard_fraction})")
        if not 0.0 < self.min_lit_fraction <= 1.0:
            raise ParameterError("min_lit_fraction", f"must lie in (0, 1] (got {self.min_lit_fraction})")
        if self.val_crop % COARSE_STRIDE:
            raise ParameterError("val_crop", f"must be a multiple of {COARSE_STRIDE} (got {self.val_crop})")
        self.data_config.validate()

    def _validate_device(self) -> None:
        if self.device not in DEVICES:
            raise ParameterError("device", f"must be {' or '.join(DEVICES)} (got {self.device!r})")
        if self.device == "cuda" and not torch.cuda.is_available():
            raise ParameterError("device", "is cuda, but no CUDA device is available")

    def record(self) -> str:
        """The settings as one JSON line (sorted keys), as written to ``config.json`` and into
        checkpoints."""
        return json.dumps(asdict(self), sort_keys=True, default=str)
