"""Pair registration as a task an engine (:mod:`nacmosaic.engine`) can run anywhere: everything
one :func:`nacmosaic.register.register_pair` call needs, in one picklable object, and the
module-level function that runs it with the matcher its :class:`MatcherSpec` builds in the
worker process. Pixels are grid pixels, as in :mod:`nacmosaic.register`.
"""

from __future__ import annotations

from dataclasses import dataclass

from nacmosaic.frames import Frame
from nacmosaic.grid import MosaicGrid
from nacmosaic.matcher_spec import MatcherSpec
from nacmosaic.overlap import Footprint
from nacmosaic.register import PairRegistration, RegistrationConfig, register_pair


@dataclass(frozen=True)
class PairTask:
    """Register frames ``i`` and ``j`` over their overlap ``window``: the frames, the working
    grid, the settings, both frames' shadow levels (frame units) and the largest plausible shift
    (grid pixels)."""

    frame_i: Frame
    frame_j: Frame
    grid: MosaicGrid
    window: Footprint
    config: RegistrationConfig
    shadow_levels: tuple[float, float]
    i: int
    j: int
    max_shift_px: float


def run_pair_task(task: PairTask, spec: MatcherSpec) -> PairRegistration:
    """Register one pair with this process's matcher for ``spec``."""
    return register_pair(task.frame_i, task.frame_j, task.grid, task.window, spec.matcher(), task.config,
                         task.shadow_levels, task.i, task.j, max_shift_px=task.max_shift_px)
