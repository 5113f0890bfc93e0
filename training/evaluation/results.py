"""The per-pair result records every other evaluation module passes around."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PairResult:
    """One pair matched by one matcher."""

    set: str
    matcher: str
    index: int
    az_diff: float
    el_diff: float
    matches: int
    correct1: int
    correct5: int
    median_error: float
    seconds: float
    lit_cells: int
    registration_error: float = float("inf")


@dataclass(frozen=True)
class SweepPoint:
    """One pair matched by one matcher, keeping only its matches with confidence above
    ``min_confidence`` (strictly, like LoFTR's own threshold)."""

    set: str
    matcher: str
    index: int
    az_diff: float
    el_diff: float
    min_confidence: float
    matches: int
    correct1: int
    correct5: int
