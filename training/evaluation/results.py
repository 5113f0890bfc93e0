"""The per-pair records every other evaluation module passes around: one pair scored for one
matcher (:class:`PairEvaluation`) and the same pair at one confidence floor (:class:`SweepPoint`).
Types only, so that every module can import them without a cycle."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PairEvaluation:
    """One pair matched by one matcher and scored against ground truth.

    ``set``: the dataset's report name; ``matcher``: the matcher's report label; ``index``: the
    pair's manifest index. ``az_diff`` / ``el_diff``: sun azimuth / elevation difference (deg).
    ``matches``: match count; ``correct1`` / ``correct5``: matches with reprojection error under
    the first / second of ``EvalConfig.thresholds_px``; ``median_error``: median finite error (px,
    NaN without one). ``seconds``: wall time of ``match()``. ``lit_cells``: lit ground the pair
    shares (:func:`~training.evaluation.metrics.lit_shared_cells`). ``registration_error``: RMS px of
    build's placement (:func:`~training.evaluation.metrics.registration_error`; ``inf`` = build
    would reject the pair, NaN = not measured). The field names are the ``pairs.csv`` columns and
    the journal's keys."""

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
    ``min_confidence`` (strictly, like LoFTR's own threshold); angles in degrees, ``correct1`` /
    ``correct5`` as in :class:`PairEvaluation`."""

    set: str
    matcher: str
    index: int
    az_diff: float
    el_diff: float
    min_confidence: float
    matches: int
    correct1: int
    correct5: int
