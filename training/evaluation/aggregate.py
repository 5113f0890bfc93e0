"""From per-pair results to report rows: per-cell aggregation (:func:`aggregate`), the headline per
set and matcher with its hard cells (:func:`headline`), the target those cells are held to
(:func:`meets_target`) and the operating-point sweep table (:func:`sweep_table`). Rows are dicts
keyed by the CSV column names; angles in degrees, RA and registered shares in percent."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from training.evaluation.config import DEFAULT_THRESHOLDS_PX
from training.evaluation.metrics import bin_angle
from training.evaluation.results import PairEvaluation, SweepPoint

#: azimuth difference (deg) from which a cell is a hard one, held to the target: from there on a
#: slope lit in one image faces away from the sun in the other, so its shading inverts
HARD_AZ_DEG = 90.0


#: the issue's per-cell target for the hard cells: RA-5 %, matches per pair, RA-1 %
TARGET_RA5, TARGET_MATCHES, TARGET_RA1 = 80.0, 300.0, 50.0


def sweep_table(points: Sequence[SweepPoint], az_bin: float, el_bin: float,
                min_az: float = HARD_AZ_DEG) -> list[dict]:
    """Operating points: per set, matcher and confidence floor, the :func:`headline` numbers of the
    matches above that floor (pooled RA-1 / RA-5 and matches per pair over all cells; mean and worst
    values and cells on target from ``min_az`` deg); cell widths ``az_bin`` / ``el_bin`` in deg."""
    groups: dict[float, list[PairEvaluation]] = {}
    for p in points:
        groups.setdefault(p.min_confidence, []).append(
            PairEvaluation(p.set, p.matcher, p.index, p.az_diff, p.el_diff, p.matches, p.correct1,
                           p.correct5, float("nan"), 0.0, 0))
    rows = []
    for floor, results in sorted(groups.items()):
        for item in headline(aggregate(results, az_bin, el_bin), min_az):
            for key in ("seconds_per_pair", "reg1", "reg5", "mean_reg1_az90"):  # no refit per floor
                item.pop(key, None)
            rows.append({"set": item.pop("set"), "matcher": item.pop("matcher"), "min_confidence": floor, **item})
    rows.sort(key=lambda r: (r["set"], r["matcher"], r["min_confidence"]))
    return rows


def aggregate(results: Sequence[PairEvaluation], az_bin: float, el_bin: float,
              thresholds_px: tuple[float, float] = DEFAULT_THRESHOLDS_PX) -> list[dict]:
    """Per (set, matcher, azimuth cell, elevation cell) (cell widths ``az_bin`` / ``el_bin`` deg,
    :func:`~training.evaluation.metrics.bin_angle`): pooled RA-1 / RA-5 (%), mean matches, seconds
    and lit shared cells per pair, pair and match counts, and the percent of pairs registered within
    each of ``thresholds_px`` (px; ``reg1``, ``reg5``)."""
    t1, t5 = thresholds_px
    groups: dict[tuple, list[PairEvaluation]] = {}
    for r in results:
        key = (r.set, r.matcher, bin_angle(r.az_diff, az_bin), bin_angle(r.el_diff, el_bin))
        groups.setdefault(key, []).append(r)
    rows = []
    for (set_name, matcher, az, el), rs in sorted(groups.items(), key=lambda kv: kv[0]):
        total = sum(r.matches for r in rs)
        rows.append({
            "set": set_name, "matcher": matcher, "az_diff_deg": az, "el_diff_deg": el, "pairs": len(rs),
            "matches": total,
            "ra1": 100.0 * sum(r.correct1 for r in rs) / total if total else 0.0,
            "ra5": 100.0 * sum(r.correct5 for r in rs) / total if total else 0.0,
            "matches_per_pair": total / len(rs),
            "seconds_per_pair": float(np.mean([r.seconds for r in rs])),
            "lit_cells_per_pair": float(np.mean([r.lit_cells for r in rs])),
            "reg1": _percent_registered(rs, t1),
            "reg5": _percent_registered(rs, t5),
        })
    return rows


def _percent_registered(results: Sequence[PairEvaluation], threshold_px: float) -> float:
    """Percent of ``results`` whose registration error is under ``threshold_px``."""
    # NaN (not measured: perspective pairs) stays NaN; inf (build would not place it) counts as not registered
    errors = np.array([r.registration_error for r in results], np.float64)
    errors = errors[~np.isnan(errors)]
    return 100.0 * float(np.mean(errors < threshold_px)) if len(errors) else float("nan")


def meets_target(cell: dict) -> bool:
    """Whether one cell reaches all three of :data:`TARGET_RA5`, :data:`TARGET_MATCHES` and
    :data:`TARGET_RA1` (each inclusive)."""
    return (cell["ra5"] >= TARGET_RA5 and cell["matches_per_pair"] >= TARGET_MATCHES
            and cell["ra1"] >= TARGET_RA1)


def _pair_weighted(rows: Sequence[dict], key: str) -> float:
    """Mean of ``key`` over cells weighted by their pair counts (NaN when no cell has it)."""
    have = [r for r in rows if not math.isnan(r[key])]
    pairs = sum(r["pairs"] for r in have)
    return sum(r[key] * r["pairs"] for r in have) / pairs if pairs else float("nan")


def headline(rows: Sequence[dict], min_az: float = HARD_AZ_DEG) -> list[dict]:
    """Per set and matcher: pooled RA-1 / RA-5, mean matches and seconds per pair and the percent
    of pairs registered (``reg1``, ``reg5``, weighted by pairs) over all cells, and the worst and
    mean (unweighted over cells) values of the hard cells, azimuth difference >= ``min_az`` deg
    (the ``*_az90`` keys), with how many of them meet the target (:func:`meets_target`)."""
    out = []
    keys = sorted({(r["set"], r["matcher"]) for r in rows})
    for set_name, matcher in keys:
        rs = [r for r in rows if r["set"] == set_name and r["matcher"] == matcher]
        total, pairs = sum(r["matches"] for r in rs), sum(r["pairs"] for r in rs)
        hard = [r for r in rs if r["az_diff_deg"] >= min_az]
        item = {"set": set_name, "matcher": matcher, "pairs": pairs,
                "ra1": sum(r["ra1"] * r["matches"] for r in rs) / total if total else 0.0,
                "ra5": sum(r["ra5"] * r["matches"] for r in rs) / total if total else 0.0,
                "matches_per_pair": total / pairs if pairs else 0.0,
                "seconds_per_pair": sum(r["seconds_per_pair"] * r["pairs"] for r in rs) / pairs if pairs else 0.0,
                "reg1": _pair_weighted(rs, "reg1"), "reg5": _pair_weighted(rs, "reg5")}
        if hard:
            item.update(min_ra1_az90=min(r["ra1"] for r in hard), min_ra5_az90=min(r["ra5"] for r in hard),
                        min_matches_az90=min(r["matches_per_pair"] for r in hard),
                        mean_ra1_az90=float(np.mean([r["ra1"] for r in hard])),
                        mean_ra5_az90=float(np.mean([r["ra5"] for r in hard])),
                        mean_matches_az90=float(np.mean([r["matches_per_pair"] for r in hard])),
                        mean_reg1_az90=float(np.mean([r["reg1"] for r in hard])),  # NaN if not measured
                        cells_az90=len(hard), cells_az90_on_target=sum(meets_target(r) for r in hard))
        out.append(item)
    return out
