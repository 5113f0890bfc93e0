"""The record a training run keeps while it runs: ``log.csv`` (losses averaged over the steps since
the last row), ``val.csv`` (validation scores), both mirrored to TensorBoard when it is installed
(:class:`~training.tblog.ScalarLog`), and a progress bar or periodic log lines on the console.
"""

from __future__ import annotations

import csv
import logging
import time
from pathlib import Path

import numpy as np

from nacbase.progress import progress_enabled
from training.tblog import ScalarLog

log = logging.getLogger(__name__)

#: loss parts averaged into each ``log.csv`` row (``fine_ce`` joins them when the run logs it)
LOSS_COLUMNS = ("loss", "coarse", "fine")
#: keeps pairs/s finite when a window took no measurable time
_MIN_WINDOW_S = 1e-9


class ProgressBar:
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


def append_csv(path: Path, row: dict) -> None:
    """Append ``row`` to the CSV at ``path``, writing the header first when the file is new."""
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


class RunLog:
    """``log.csv``, ``val.csv``, the TensorBoard mirror and the console of the run in ``out``.

    :meth:`add_step` collects each step's loss parts; :meth:`write_train` averages them into one
    row and starts a new window; :meth:`write_val` adds a validation row.
    """

    def __init__(self, out: Path, total_steps: int, start_step: int, batch: int):
        self.out, self.batch = out, batch
        self.bar = ProgressBar(total_steps, start_step)
        self.scalars = ScalarLog(out)
        self.window: list[dict] = []
        self.t_window = time.time()

    def add_step(self, step: int, parts: dict[str, float]) -> None:
        """Keep the loss parts of the step that brought the run to ``step`` for the next row."""
        self.window.append(parts)
        self.bar.update(step, "", False)

    def restart_window_clock(self) -> None:
        """Start timing the window again (validation time is not training throughput)."""
        self.t_window = time.time()

    def write_train(self, step: int, elapsed_s: float, lr: float) -> dict:
        """Write the averaged window as the ``log.csv`` row of ``step``; returns the row."""
        w = self.window
        dt = time.time() - self.t_window
        parts = [*LOSS_COLUMNS, *(("fine_ce",) if "fine_ce" in w[0] else ())]
        row = {"step": step, "time_s": round(elapsed_s, 1), "lr": f"{lr:.3e}",
               **{k: f"{np.mean([x[k] for x in w]):.5f}" for k in parts},
               "gt_matches": f"{np.mean([x['gt_matches'] for x in w]):.1f}",
               "pairs_per_s": f"{len(w) * self.batch / max(dt, _MIN_WINDOW_S):.2f}"}
        append_csv(self.out / "log.csv", row)
        self.scalars.write("train", step, row)
        self.bar.update(step, f"loss {row['loss']} {row['pairs_per_s']} pairs/s", True)
        self.window, self.t_window = [], time.time()
        return row

    def write_val(self, step: int, row: dict) -> None:
        append_csv(self.out / "val.csv", row)
        self.scalars.write("val", step, row)

    def close(self) -> None:
        self.bar.close()
        self.scalars.close()
