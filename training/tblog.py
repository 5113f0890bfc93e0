"""Optional TensorBoard mirror of the training CSV logs.

``log.csv`` and ``val.csv`` stay the record of a run; when the ``tensorboard`` package is
installed the same scalars also go to ``<run>/tensorboard/`` (``tensorboard --logdir runs/``).
Without it every call is a no-op, so training never depends on it.
"""

from __future__ import annotations

import logging
from pathlib import Path

log = logging.getLogger(__name__)


class ScalarLog:
    """Writes ``{name: value}`` rows at a step under a tag prefix (``train/loss``, ``val/ra5``)."""

    def __init__(self, run_dir: str | Path) -> None:
        self.writer = None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # torch without the tensorboard package
            log.debug("tensorboard is not installed: logging to CSV only")
            return
        self.writer = SummaryWriter(log_dir=str(Path(run_dir) / "tensorboard"))

    @property
    def enabled(self) -> bool:
        return self.writer is not None

    def write(self, prefix: str, step: int, row: dict) -> None:
        """Every numeric value of ``row`` except ``step`` as ``prefix/name``."""
        if self.writer is None:
            return
        for name, value in row.items():
            if name == "step":
                continue
            try:
                self.writer.add_scalar(f"{prefix}/{name}", float(value), int(step))
            except (TypeError, ValueError):
                continue

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
