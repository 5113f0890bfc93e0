"""The report's figures (PNG): per-set heat maps (:func:`plot_heatmaps`), correct matches against
shared lit ground (:func:`plot_lit_ground`) and the operating points (:func:`plot_sweep`)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from nacbase.atomic import atomic_output
from training.evaluation.aggregate import (
    HARD_AZ_DEG,
    TARGET_MATCHES,
    TARGET_RA1,
    TARGET_RA5,
)
from training.evaluation.config import LIT_CELL_PX, METRICS
from training.evaluation.results import PairEvaluation

#: resolution of every figure (dots per inch): small files that still read at full size
FIGURE_DPI = 110

#: a heat-map cell whose value lies in the lower part of its colour scale (this share of it) is
#: dark in the colour maps used, so its label is written in white
LIGHT_TEXT_BELOW = 0.55

#: colour map of each heat-map metric
HEATMAP_CMAPS = {"ra1": "viridis", "ra5": "viridis", "matches_per_pair": "magma", "seconds_per_pair": "cividis",
                 "lit_cells_per_pair": "gray", "reg1": "viridis"}

#: fixed colour scales of the percent metrics; the others run from 0 to their largest value
PERCENT_SCALES = {"ra1": (0, 100), "ra5": (0, 100), "reg1": (0, 100)}


def _pyplot():
    """matplotlib's pyplot on the file-only Agg backend (reports are written, never shown)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save_figure(fig, path: Path) -> None:
    """Write ``fig`` to the PNG ``path`` atomically and release it."""
    import matplotlib.pyplot as plt

    with atomic_output(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=FIGURE_DPI, format="png")
    plt.close(fig)


def _heatmap_size(metrics: int, azs: int, els: int, matchers: int) -> tuple[float, float]:
    """Figure size (inches) for ``matchers`` rows of ``metrics`` panels of ``els`` x ``azs`` cells."""
    return 3.2 * metrics + 0.25 * azs * metrics, 0.9 + (1.2 + 0.45 * els) * matchers


def _colour_scales(rows: Sequence[dict], metrics) -> dict[str, tuple[float, float]]:
    """``(low, high)`` of each metric's colour scale over ``rows``."""
    scales = dict(PERCENT_SCALES)
    for key, _ in metrics:
        if key not in scales:
            vals = [r[key] for r in rows if np.isfinite(r[key])]
            scales[key] = (0, max(vals) if vals and max(vals) > 0 else 1)
    return scales


def _draw_panel(ax, grid: np.ndarray, key: str, scale: tuple[float, float]) -> None:
    """One heat-map panel: ``grid`` (elevation cells down, azimuth cells across) in ``key``'s colour
    map, each finite cell labelled with its value."""
    lo, hi = scale
    ax.imshow(grid, cmap=HEATMAP_CMAPS[key], vmin=lo, vmax=hi, aspect="auto")
    for (yy, xx), v in np.ndenumerate(grid):
        if np.isfinite(v):
            text = f"{v:.0f}" if key != "seconds_per_pair" else f"{v:.2f}"
            light = (v - lo) / (hi - lo + 1e-12) < LIGHT_TEXT_BELOW  # 1e-12: a flat scale divides by zero
            ax.text(xx, yy, text, ha="center", va="center", fontsize=7, color="white" if light else "black")


def plot_heatmaps(path: Path, rows: Sequence[dict], set_name: str, notes: Sequence[str] = ()) -> None:
    """Heat-map figure of one set from :func:`~training.evaluation.aggregate.aggregate` rows: a row
    of panels (:data:`~training.evaluation.config.METRICS`) per matcher, azimuth difference across
    and elevation difference down (deg), every cell annotated with its value."""
    plt = _pyplot()
    rs = [r for r in rows if r["set"] == set_name]
    matchers = list(dict.fromkeys(r["matcher"] for r in rs))
    azs = sorted({r["az_diff_deg"] for r in rs})
    els = sorted({r["el_diff_deg"] for r in rs})
    if not matchers:
        return
    # a metric measured for no pair of the set (registration on perspective pairs) gets no panel
    metrics = [(key, title) for key, title in METRICS if any(np.isfinite(r[key]) for r in rs)]
    fig, axes = plt.subplots(len(matchers), len(metrics), squeeze=False,
                             figsize=_heatmap_size(len(metrics), len(azs), len(els), len(matchers)))
    scales = _colour_scales(rs, metrics)
    for row, matcher in enumerate(matchers):
        grid = {key: np.full((len(els), len(azs)), np.nan) for key, _ in metrics}
        for r in rs:
            if r["matcher"] == matcher:
                for key, _ in metrics:
                    grid[key][els.index(r["el_diff_deg"]), azs.index(r["az_diff_deg"])] = r[key]
        for col, (key, title) in enumerate(metrics):
            ax = axes[row][col]
            _draw_panel(ax, grid[key], key, scales[key])
            ax.set_xticks(range(len(azs)), [f"{a:g}" for a in azs], fontsize=7)
            ax.set_yticks(range(len(els)), [f"{e:g}" for e in els], fontsize=7)
            if row == len(matchers) - 1:
                ax.set_xlabel("azimuth difference (deg)", fontsize=8)
            if col == 0:
                ax.set_ylabel(f"{matcher}\nelevation diff. (deg)", fontsize=8)
            if row == 0:
                ax.set_title(title, fontsize=9)
    caption = f"{set_name}" + ("  |  " + "; ".join(notes) if notes else "")
    fig.suptitle(caption, fontsize=9)
    fig.tight_layout()
    _save_figure(fig, path)


def plot_lit_ground(path: Path, results: Sequence[PairEvaluation], set_name: str,
                    min_az: float = HARD_AZ_DEG) -> None:
    """Scatter of one set's pairs with azimuth difference >= ``min_az`` deg: matches under the
    second error threshold per pair against the lit ground the pair shares
    (:func:`~training.evaluation.metrics.lit_shared_cells`), one panel per matcher, points coloured
    by azimuth difference; the dashed line marks the correct matches the target asks for
    (:data:`TARGET_RA5` of :data:`TARGET_MATCHES`), the dotted diagonal one correct match per lit
    shared cell."""
    plt = _pyplot()
    rs = [r for r in results if r.set == set_name and r.az_diff >= min_az]
    matchers = list(dict.fromkeys(r.matcher for r in rs))
    if not matchers:
        return
    target = TARGET_RA5 / 100 * TARGET_MATCHES
    fig, axes = plt.subplots(1, len(matchers), squeeze=False, figsize=(4.2 * len(matchers), 3.6), sharey=True)
    top = max(max(r.lit_cells for r in rs), max(r.correct5 for r in rs), target) * 1.05
    for ax, matcher in zip(axes[0], matchers):
        mine = [r for r in rs if r.matcher == matcher]
        # azimuth differences run up to 180 deg
        sc = ax.scatter([r.lit_cells for r in mine], [r.correct5 for r in mine], c=[r.az_diff for r in mine],
                        cmap="plasma", vmin=min_az, vmax=180, s=14)
        ax.axhline(target, color="0.4", ls="--", lw=0.8)
        ax.plot([0, top], [0, top], color="0.6", ls=":", lw=0.8)
        ax.set_xlim(0, top)
        ax.set_ylim(0, top)
        ax.set_title(matcher, fontsize=9)
        ax.set_xlabel(f"lit shared {LIT_CELL_PX} px cells / pair", fontsize=8)
    axes[0][0].set_ylabel("matches under 5 px / pair", fontsize=8)
    fig.colorbar(sc, ax=axes[0].tolist(), label="azimuth difference (deg)")
    fig.suptitle(f"{set_name}: pairs with azimuth difference >= {min_az:g} deg", fontsize=9)
    _save_figure(fig, path)


def plot_sweep(path: Path, head: Sequence[dict], sweep: Sequence[dict], set_name: str) -> None:
    """Operating points of one set's hard cells (``*_az90`` keys of the
    :func:`~training.evaluation.aggregate.headline` and sweep rows): mean RA-5 (left) and mean RA-1
    (right) over those cells against their mean matches per pair, one line per matcher from its own
    threshold (the headline) through the confidence floors of the sweep; each point is labelled with
    its floor and the cells on target. Dashed lines: the target's matches per pair and RA."""
    plt = _pyplot()
    lines = {}
    for h in head:
        if h["set"] == set_name and "mean_ra5_az90" in h:
            lines.setdefault(h["matcher"], []).append(("own", h))
    for r in sweep:
        if r["set"] == set_name and r["matcher"] in lines:
            lines[r["matcher"]].append((f"{r['min_confidence']:g}", r))
    if not lines:
        return
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    right = 1.1 * max([TARGET_MATCHES] + [p["mean_matches_az90"] for pts in lines.values() for _, p in pts])
    for ax, key, target, title in ((axes[0], "mean_ra5_az90", TARGET_RA5, "RA-5"),
                                   (axes[1], "mean_ra1_az90", TARGET_RA1, "RA-1")):
        for matcher, pts in lines.items():
            xs = [p["mean_matches_az90"] for _, p in pts]
            ys = [p[key] for _, p in pts]
            ax.plot(xs, ys, "o-", ms=4, lw=1, label=matcher)
            for (label, p), x, y in zip(pts, xs, ys):
                ax.annotate(f"{label} ({p['cells_az90_on_target']}/{p['cells_az90']})", (x, y), fontsize=6,
                            xytext=(3, 3), textcoords="offset points")
        ax.axvline(TARGET_MATCHES, color="0.5", ls="--", lw=0.8)
        ax.axhline(target, color="0.5", ls="--", lw=0.8)
        ax.set_ylim(0, 100)
        ax.set_xlim(0, right)
        ax.set_xlabel("mean matches / pair (cells >= 90 deg)", fontsize=8)
        ax.set_ylabel(f"mean {title} % (cells >= 90 deg)", fontsize=8)
        ax.set_title(f"{title}: label = confidence floor (cells on target)", fontsize=8)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{set_name}: operating points beyond 90 deg azimuth difference", fontsize=9)
    fig.tight_layout()
    _save_figure(fig, path)
