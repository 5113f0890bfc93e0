"""Evaluation settings and the report's fixed names (metric columns, journal file)."""

from __future__ import annotations

from dataclasses import dataclass

from nacbase.errors import InputError

METRICS = (("ra1", "RA-1 (%)"), ("ra5", "RA-5 (%)"), ("matches_per_pair", "matches / pair"),
           ("seconds_per_pair", "s / pair"), ("lit_cells_per_pair", "lit shared cells / pair"),
           ("reg1", "pairs registered < 1 px (%)"))


#: grid step (px) of :func:`lit_shared_cells`: LoFTR's coarse stride
LIT_CELL_PX = 8


#: confidence floors of the operating-point sweep (LoFTR's own threshold is 0.2)
DEFAULT_SWEEP = (0.3, 0.4, 0.5, 0.6, 0.7)


#: per-pair journal of a report folder (see the module docstring)
RESULTS_FILE = "results.jsonl"


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation settings: ``max_pairs`` per set (None = all), ``max_size`` the longest working side
    for LoFTR matchers (px), cell widths in degrees, error thresholds in pixels, and the
    ``sweep`` of confidence floors (each in [0, 1)) applied on top of every matcher's own output
    for the operating-point table (:func:`sweep_table`)."""

    max_pairs: int | None = None
    max_size: int = 1024
    az_bin_deg: float = 15.0
    el_bin_deg: float = 1.0
    thresholds_px: tuple[float, float] = (1.0, 5.0)
    device: str = "cpu"
    sweep: tuple[float, ...] = DEFAULT_SWEEP

    def validate(self) -> None:
        if self.max_pairs is not None and self.max_pairs < 1:
            raise InputError(f"--max-pairs {self.max_pairs} must be at least 1")
        bad = [t for t in self.sweep if not 0.0 <= t < 1.0]
        if bad:
            raise InputError(f"--sweep {bad[0]:g}: confidence floors must lie in [0, 1)")
        if self.az_bin_deg <= 0 or self.el_bin_deg <= 0:
            raise InputError("--az-bin and --el-bin must be positive (degrees)")
        if self.max_size < 16:
            raise InputError(f"--max-size {self.max_size} must be at least 16 pixels")
