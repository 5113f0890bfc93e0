"""The report's tables: CSV files of report rows (:func:`write_csv`) and the markdown of
``summary.md`` (:func:`summary_markdown`, :func:`sweep_markdown`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

from nacbase.atomic import atomic_output


def write_csv(path: Path, rows: Sequence[dict]) -> None:
    """Write ``rows`` (dicts with the same keys, the first row's order) to ``path`` atomically,
    floats with 4 decimals; no rows give an empty file."""
    import csv

    with atomic_output(path, suffix=".csv") as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            if not rows:
                fh.write("")
                return
            writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
            writer.writeheader()
            for r in rows:
                writer.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in r.items()})


def _hard_columns(row: dict) -> list[str]:
    """The five hard-cell columns (``*_az90`` keys) of a
    :func:`~training.evaluation.aggregate.headline` / :func:`~training.evaluation.aggregate.sweep_table`
    row, or dashes when the set has no hard cell."""
    if "min_ra5_az90" not in row:
        return ["-"] * 5
    return ([f"{row[k]:.1f}" for k in ("mean_ra1_az90", "mean_ra5_az90", "min_ra5_az90")]
            + [f"{row['min_matches_az90']:.0f}", f"{row['cells_az90_on_target']} of {row['cells_az90']}"])


def sweep_markdown(sweep: Sequence[dict]) -> str:
    """Markdown table of the :func:`~training.evaluation.aggregate.sweep_table` rows."""
    lines = ["| set | matcher | confidence > | RA-1 % | RA-5 % | matches/pair | az >= 90: mean RA-1 % | "
             "mean RA-5 % | min RA-5 % | min matches/pair | cells on target |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in sweep:
        lines.append(f"| {r['set']} | {r['matcher']} | {r['min_confidence']:g} | {r['ra1']:.1f} | {r['ra5']:.1f} | "
                     f"{r['matches_per_pair']:.0f} | " + " | ".join(_hard_columns(r)) + " |")
    return "\n".join(lines) + "\n"


def _percent_text(value: float) -> str:
    """A percentage with one decimal, ``-`` when not measured (NaN)."""
    return "-" if math.isnan(value) else f"{value:.1f}"


def summary_markdown(head: Sequence[dict], notes: Sequence[str]) -> str:
    """Markdown table of the :func:`~training.evaluation.aggregate.headline` rows, then ``notes`` as a
    list (skipped matchers)."""
    lines = ["| set | matcher | pairs | RA-1 % | RA-5 % | matches/pair | s/pair | registered < 1 px % | "
             "az >= 90: mean RA-1 % | mean RA-5 % | min RA-5 % | min matches/pair | cells on target | "
             "mean registered < 1 px % |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for h in head:
        reg_hard = _percent_text(h.get("mean_reg1_az90", float("nan")))
        lines.append(f"| {h['set']} | {h['matcher']} | {h['pairs']} | {h['ra1']:.1f} | {h['ra5']:.1f} | "
                     f"{h['matches_per_pair']:.0f} | {h['seconds_per_pair']:.2f} | {_percent_text(h['reg1'])} | "
                     + " | ".join(_hard_columns(h)) + f" | {reg_hard} |")
    lines += [f"\n- {n}" for n in notes]
    return "\n".join(lines) + "\n"
