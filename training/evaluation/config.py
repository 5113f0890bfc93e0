"""Evaluation settings (:class:`EvalConfig`) and the report's fixed names and defaults: the metric
columns of the heat maps, the journal's file name, the lit-ground grid and the sweep's floors."""

from __future__ import annotations

from dataclasses import dataclass

from nacbase.errors import ParameterError
from nacmosaic.match.options import DEFAULT_MAX_SIZE

#: ``(column, title)`` of each per-cell metric a heat map shows, in panel order
METRICS = (("ra1", "RA-1 (%)"), ("ra5", "RA-5 (%)"), ("matches_per_pair", "matches / pair"),
           ("seconds_per_pair", "s / pair"), ("lit_cells_per_pair", "lit shared cells / pair"),
           ("reg1", "pairs registered < 1 px (%)"))


#: grid step (px) of :func:`~training.evaluation.metrics.lit_shared_cells`: LoFTR's coarse stride,
#: so the count reads in cells of the grid LoFTR matches on
LIT_CELL_PX = 8


#: reprojection-error thresholds (px) of RA-1 / RA-5 and of the registered shares reg1 / reg5
DEFAULT_THRESHOLDS_PX = (1.0, 5.0)


#: confidence floors of the operating-point sweep: the range above the learned matcher's own
#: coarse threshold, where fewer but surer matches are kept
DEFAULT_SWEEP = (0.3, 0.4, 0.5, 0.6, 0.7)


#: the smallest working side (px) of ``max_size``: two coarse cells of LoFTR's 8 px grid, the least
#: its transformer takes
MIN_MAX_SIZE = 16


#: per-pair journal of a report folder (:class:`~training.evaluation.journal.ResultsJournal`)
RESULTS_FILE = "results.jsonl"


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation settings: ``max_pairs`` per set (None = all), ``max_size`` the longest working side
    for LoFTR and LightGlue matchers (px), cell widths ``az_bin_deg`` / ``el_bin_deg`` (deg), the
    error thresholds ``thresholds_px`` (px), the torch ``device`` of torch matchers, and the
    ``sweep`` of confidence floors (each in [0, 1)) applied on top of every matcher's own output
    for the operating-point table (:func:`~training.evaluation.aggregate.sweep_table`)."""

    max_pairs: int | None = None
    max_size: int = DEFAULT_MAX_SIZE
    az_bin_deg: float = 15.0
    el_bin_deg: float = 1.0
    thresholds_px: tuple[float, float] = DEFAULT_THRESHOLDS_PX
    device: str = "cpu"
    sweep: tuple[float, ...] = DEFAULT_SWEEP

    def validate(self) -> None:
        """Raise :class:`~nacbase.errors.ParameterError` naming the first invalid field."""
        if self.max_pairs is not None and self.max_pairs < 1:
            raise ParameterError("max_pairs", f"must be at least 1 (got {self.max_pairs})")
        bad = [t for t in self.sweep if not 0.0 <= t < 1.0]
        if bad:
            raise ParameterError("sweep", f"confidence floors must lie in [0, 1) (got {bad[0]:g})")
        for name in ("az_bin_deg", "el_bin_deg"):
            if getattr(self, name) <= 0:
                raise ParameterError(name, f"must be positive (got {getattr(self, name):g} deg)")
        if self.max_size < MIN_MAX_SIZE:
            raise ParameterError("max_size", f"must be at least {MIN_MAX_SIZE} pixels (got {self.max_size})")
