"""``nacmosaic eval``'s orchestration: check the report folder, match every pair of every set with every
matcher (resuming from the journal), write the tables and figures."""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from nacbase.atomic import atomic_output
from nacbase.errors import InputError, OutputError
from nacbase.progress import track
from nacmosaic.match.base import Matcher
from training.evaluation.aggregate import aggregate, headline, sweep_table
from training.evaluation.config import RESULTS_FILE, EvalConfig
from training.evaluation.journal import ResultsJournal
from training.evaluation.metrics import (
    lit_shared_cells,
    registration_error,
    reprojection_errors,
)
from training.evaluation.plots import plot_heatmaps, plot_lit_ground, plot_sweep
from training.evaluation.results import PairResult, SweepPoint
from training.evaluation.specs import make_matcher, matcher_fingerprint, matcher_label
from training.evaluation.tables import summary_markdown, sweep_markdown, write_csv

log = logging.getLogger(__name__)


def _match_pair(sample, set_name: str, label: str, matcher: Matcher,
                config: EvalConfig) -> tuple[PairResult, list[SweepPoint]]:
    """Match one pair and score it: its :class:`PairResult` and one :class:`SweepPoint` per
    confidence floor of ``config.sweep``."""
    t1, t5 = config.thresholds_px
    t0 = time.perf_counter()
    m = matcher.match(sample.image0, sample.image1)
    seconds = time.perf_counter() - t0
    err = reprojection_errors(sample, m)
    finite = err[np.isfinite(err)]
    az, el = float(sample.azimuth_difference_deg), float(sample.elevation_difference_deg)
    pair = PairResult(set_name, label, int(sample.index), az, el, int(len(m)), int(np.sum(err < t1)),
                      int(np.sum(err < t5)), float(np.median(finite)) if len(finite) else float("nan"),
                      float(seconds), lit_shared_cells(sample), registration_error(sample, m))
    conf = np.asarray(m.confidence, np.float64) if len(m) else np.zeros(0)
    points = []
    for floor in config.sweep:
        e = err[conf > floor]
        points.append(SweepPoint(set_name, label, int(sample.index), az, el, float(floor), int(len(e)),
                                 int(np.sum(e < t1)), int(np.sum(e < t5))))
    return pair, points


def evaluate_matcher(dataset, set_name: str, label: str, matcher: Matcher, config: EvalConfig,
                     sweep_out: list[SweepPoint] | None = None,
                     done: dict[int, tuple[PairResult, list[SweepPoint]]] | None = None,
                     record: Callable[[PairResult, list[SweepPoint]], None] | None = None) -> list[PairResult]:
    """Run one matcher over (the first ``max_pairs`` of) one dataset. With ``sweep_out``, also
    append one :class:`SweepPoint` per pair and confidence floor of ``config.sweep``. ``done``
    maps pair indices (the manifest's ``index``) to the results of an earlier run, reused instead
    of matching those pairs again; ``record`` is called with every newly matched pair's results."""
    n = len(dataset) if config.max_pairs is None else min(len(dataset), config.max_pairs)
    done = done or {}
    indices = [int(dataset.entries[i]["index"]) for i in range(n)]
    todo = [i for i, index in enumerate(indices) if index not in done]
    title = f"{label} on {set_name}" + (f" ({n - len(todo)} of {n} pairs from the earlier run)"
                                        if len(todo) < n else "")
    if len(todo) < n:
        log.info(title)
    fresh = {}
    for i in track(todo, title, len(todo)):
        fresh[indices[i]] = _match_pair(dataset[i], set_name, label, matcher, config)
        if record is not None:
            record(*fresh[indices[i]])
    out = []
    for index in indices:
        pair, points = fresh[index] if index in fresh else done[index]
        out.append(pair)
        if sweep_out is not None:
            sweep_out.extend(points)
    return out


def _check_report_dir(out: Path, data: Sequence[Path], overwrite: bool, resume: bool) -> None:
    if overwrite and resume:
        raise InputError("--resume and --overwrite exclude each other (reuse the earlier results, or start again)")
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    for d in data:
        if Path(d).resolve() == out.resolve():
            raise OutputError(f"{out}: report folder is also a --data folder")
    if not out.is_dir() or not any(out.iterdir()) or overwrite:
        return
    has_results = (out / RESULTS_FILE).is_file()
    if resume and not has_results:
        raise OutputError(f"{out}: nothing to resume (no {RESULTS_FILE}; pass --overwrite to replace the report)")
    if not resume:
        hint = "--resume to reuse its results, or --overwrite to start again" if has_results else \
            "--overwrite to replace the report"
        raise OutputError(f"{out}: folder is not empty (pass {hint})")


def evaluate(data: Sequence[str | os.PathLike], matchers: Sequence[str], out: str | os.PathLike,
             config: EvalConfig = EvalConfig(), overwrite: bool = False, resume: bool = False) -> dict:
    """Evaluate ``matchers`` (specs, see :func:`make_matcher`) on the pair datasets ``data`` and write
    the report folder ``out``; ``resume`` reuses the per-pair results in its ``results.jsonl``
    (see the module docstring). Returns ``{"cells", "pairs", "headline", "notes"}``."""
    from synth.dataset import load_dataset

    config.validate()
    data = [Path(d) for d in data]
    out = Path(out)
    if not data:
        raise InputError("--data: give at least one pair dataset folder")
    if not matchers:
        raise InputError("--matcher: give at least one matcher")
    _check_report_dir(out, data, overwrite, resume)
    datasets = {}
    for d in data:
        name = d.name or str(d)
        while name in datasets:
            name += "_"
        datasets[name] = load_dataset(d)
    built, notes = [], []
    for spec in dict.fromkeys(matchers):
        matcher, note = make_matcher(spec, config)
        if matcher is None:
            log.warning(note)
            notes.append(note)
            continue
        built.append((matcher_label(spec), matcher, matcher_fingerprint(spec)))
    if not built:
        raise InputError("--matcher: none of the requested matchers is available (" + "; ".join(notes) + ")")
    out.mkdir(parents=True, exist_ok=True)
    journal = ResultsJournal(out / RESULTS_FILE, config)
    if overwrite:
        journal.path.unlink(missing_ok=True)
    pairs: list[PairResult] = []
    points: list[SweepPoint] = []
    for (set_name, ds), folder in zip(datasets.items(), data):
        for label, matcher, fingerprint in built:
            done = journal.earlier(folder, set_name, label, fingerprint, ds.kind) if resume else {}
            pairs.extend(evaluate_matcher(ds, set_name, label, matcher, config, points, done,
                                          lambda pair, pts, f=fingerprint, d=folder, k=ds.kind:
                                          journal.record(d, f, pair, pts, k)))
    cells = aggregate(pairs, config.az_bin_deg, config.el_bin_deg, config.thresholds_px)
    head = headline(cells)
    sweep = sweep_table(points, config.az_bin_deg, config.el_bin_deg)
    write_csv(out / "cells.csv", cells)
    write_csv(out / "pairs.csv", [asdict(p) for p in pairs])
    write_csv(out / "sweep.csv", sweep)
    summary = {"config": asdict(config), "data": [str(d) for d in data], "matchers": [b[0] for b in built],
               "headline": head, "sweep": sweep, "notes": notes}
    with atomic_output(out / "summary.json", suffix=".json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
    with atomic_output(out / "summary.md", suffix=".md") as tmp:
        tmp.write_text(summary_markdown(head, notes) + ("\nOperating points (matches above each confidence floor):\n\n"
                                                 + sweep_markdown(sweep) if sweep else ""))
    for set_name in datasets:
        plot_heatmaps(out / f"heatmap_{set_name}.png", cells, set_name, notes)
        plot_lit_ground(out / f"lit_{set_name}.png", pairs, set_name)
        plot_sweep(out / f"sweep_{set_name}.png", head, sweep, set_name)
    log.info("eval report -> %s", out)
    return {"cells": cells, "pairs": pairs, "headline": head, "sweep": sweep, "notes": notes}
