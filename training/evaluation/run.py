"""``nacmosaic eval``'s orchestration (:func:`evaluate`): check the report folder, load the sets,
build the matchers, match every pair of every set with every matcher (resuming from the journal),
then write the tables and figures."""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, NamedTuple, Sequence

import numpy as np

from nacbase.atomic import atomic_output
from nacbase.errors import OutputError, ParameterError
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
from training.evaluation.results import PairEvaluation, SweepPoint
from training.evaluation.specs import make_matcher, matcher_fingerprint, matcher_label
from training.evaluation.tables import summary_markdown, sweep_markdown, write_csv

if TYPE_CHECKING:
    from synth.dataset import PairDataset

log = logging.getLogger(__name__)

#: a pair's results: its evaluation and one sweep point per confidence floor
Scored = tuple[PairEvaluation, list[SweepPoint]]


def _score_pair(sample, set_name: str, label: str, matcher: Matcher, config: EvalConfig) -> Scored:
    """Match one pair and score it: its :class:`PairEvaluation` and one :class:`SweepPoint` per
    confidence floor of ``config.sweep``."""
    t1, t5 = config.thresholds_px
    t0 = time.perf_counter()
    m = matcher.match(sample.image0, sample.image1)
    seconds = time.perf_counter() - t0
    err = reprojection_errors(sample, m)
    finite = err[np.isfinite(err)]
    az, el = float(sample.azimuth_difference_deg), float(sample.elevation_difference_deg)
    pair = PairEvaluation(set_name, label, int(sample.index), az, el, int(len(m)), int(np.sum(err < t1)),
                          int(np.sum(err < t5)), float(np.median(finite)) if len(finite) else float("nan"),
                          float(seconds), lit_shared_cells(sample), registration_error(sample, m))
    conf = np.asarray(m.confidence, np.float64) if len(m) else np.zeros(0)
    points = []
    for floor in config.sweep:
        e = err[conf > floor]
        points.append(SweepPoint(set_name, label, int(sample.index), az, el, float(floor), int(len(e)),
                                 int(np.sum(e < t1)), int(np.sum(e < t5))))
    return pair, points


def evaluate_matcher(dataset: PairDataset, set_name: str, label: str, matcher: Matcher, config: EvalConfig,
                     sweep_out: list[SweepPoint] | None = None, done: dict[int, Scored] | None = None,
                     record: Callable[[PairEvaluation, list[SweepPoint]], None] | None = None,
                     ) -> list[PairEvaluation]:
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
        fresh[indices[i]] = _score_pair(dataset[i], set_name, label, matcher, config)
        if record is not None:
            record(*fresh[indices[i]])
    out = []
    for index in indices:
        pair, points = fresh[index] if index in fresh else done[index]
        out.append(pair)
        if sweep_out is not None:
            sweep_out.extend(points)
    return out


def check_report_dir(out: Path, data: Sequence[Path], overwrite: bool, resume: bool) -> None:
    """Raise unless ``out`` can take the report: a new or empty folder, one to replace
    (``overwrite``) or one whose journal to reuse (``resume``), and none of the ``data`` folders."""
    if overwrite and resume:
        raise ParameterError("resume", "and overwrite exclude each other (reuse the earlier results, or start again)")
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


class EvaluatedSet(NamedTuple):
    """A pair dataset under its report name (the folder name, made unique)."""

    name: str
    folder: Path
    dataset: PairDataset


class EvaluatedMatcher(NamedTuple):
    """A built matcher with its report label and journal fingerprint."""

    label: str
    matcher: Matcher
    fingerprint: str


def load_sets(folders: Sequence[Path]) -> list[EvaluatedSet]:
    """Load each pair dataset folder; a name already taken gets ``_`` appended."""
    from synth.dataset import load_dataset

    sets: list[EvaluatedSet] = []
    for folder in folders:
        name = folder.name or str(folder)
        while name in {s.name for s in sets}:
            name += "_"
        sets.append(EvaluatedSet(name, folder, load_dataset(folder)))
    return sets


def build_matchers(specs: Sequence[str], config: EvalConfig) -> tuple[list[EvaluatedMatcher], list[str]]:
    """Build each distinct spec's matcher; an unavailable optional one is left out with a note.
    Returns ``(matchers, notes)``; raises when none is available."""
    built, notes = [], []
    for spec in dict.fromkeys(specs):
        matcher, note = make_matcher(spec, config)
        if matcher is None:
            log.warning(note)
            notes.append(note)
            continue
        built.append(EvaluatedMatcher(matcher_label(spec), matcher, matcher_fingerprint(spec)))
    if not built:
        raise ParameterError("matchers", "names no available matcher (" + "; ".join(notes) + ")")
    return built, notes


def match_all(sets: Sequence[EvaluatedSet], matchers: Sequence[EvaluatedMatcher], config: EvalConfig,
              journal: ResultsJournal, resume: bool) -> tuple[list[PairEvaluation], list[SweepPoint]]:
    """Every pair of every set with every matcher, each newly matched pair recorded in ``journal``;
    with ``resume``, the pairs the journal already holds are reused."""
    pairs: list[PairEvaluation] = []
    points: list[SweepPoint] = []
    for s in sets:
        for m in matchers:
            done = journal.earlier(s.folder, s.name, m.label, m.fingerprint, s.dataset.kind) if resume else {}
            pairs.extend(evaluate_matcher(s.dataset, s.name, m.label, m.matcher, config, points, done,
                                          lambda pair, pts, f=m.fingerprint, d=s.folder, k=s.dataset.kind:
                                          journal.record(d, f, pair, pts, k)))
    return pairs, points


@dataclass(frozen=True)
class Report:
    """What :func:`evaluate` writes: per-cell rows, per-pair results, headline and sweep rows."""

    cells: list[dict]
    pairs: list[PairEvaluation]
    headline: list[dict]
    sweep: list[dict]
    notes: list[str]

    def as_dict(self) -> dict:
        """The fields by name, the records left as they are (``dataclasses.asdict`` would turn
        them into dicts)."""
        return {"cells": self.cells, "pairs": self.pairs, "headline": self.headline, "sweep": self.sweep,
                "notes": self.notes}


def write_report(out: Path, report: Report, config: EvalConfig, sets: Sequence[EvaluatedSet],
                 matchers: Sequence[EvaluatedMatcher]) -> None:
    """The report folder's tables (CSV, JSON, markdown) and per-set figures."""
    write_csv(out / "cells.csv", report.cells)
    write_csv(out / "pairs.csv", [asdict(p) for p in report.pairs])
    write_csv(out / "sweep.csv", report.sweep)
    summary = {"config": asdict(config), "data": [str(s.folder) for s in sets],
               "matchers": [m.label for m in matchers], "headline": report.headline, "sweep": report.sweep,
               "notes": report.notes}
    with atomic_output(out / "summary.json", suffix=".json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
    sweep_text = ("\nOperating points (matches above each confidence floor):\n\n" + sweep_markdown(report.sweep)
                  if report.sweep else "")
    with atomic_output(out / "summary.md", suffix=".md") as tmp:
        tmp.write_text(summary_markdown(report.headline, report.notes) + sweep_text)
    for s in sets:
        plot_heatmaps(out / f"heatmap_{s.name}.png", report.cells, s.name, report.notes)
        plot_lit_ground(out / f"lit_{s.name}.png", report.pairs, s.name)
        plot_sweep(out / f"sweep_{s.name}.png", report.headline, report.sweep, s.name)


def evaluate(data: Sequence[str | os.PathLike], matchers: Sequence[str], out: str | os.PathLike,
             config: EvalConfig = EvalConfig(), overwrite: bool = False, resume: bool = False) -> dict:
    """Evaluate ``matchers`` (specs, see :func:`~training.evaluation.specs.make_matcher`) on the pair
    datasets ``data`` and write the report folder ``out`` (described in :mod:`training.evaluation`);
    ``resume`` reuses the per-pair results in its ``results.jsonl``, ``overwrite`` replaces it.
    Returns ``{"cells", "pairs", "headline", "sweep", "notes"}``."""
    config.validate()
    folders, out = [Path(d) for d in data], Path(out)
    if not folders:
        raise ParameterError("data", "needs at least one pair dataset folder")
    if not matchers:
        raise ParameterError("matchers", "needs at least one matcher spec")
    check_report_dir(out, folders, overwrite, resume)
    sets = load_sets(folders)
    built, notes = build_matchers(matchers, config)
    out.mkdir(parents=True, exist_ok=True)
    journal = ResultsJournal(out / RESULTS_FILE, config)
    if overwrite:
        journal.path.unlink(missing_ok=True)
    pairs, points = match_all(sets, built, config, journal, resume)
    cells = aggregate(pairs, config.az_bin_deg, config.el_bin_deg, config.thresholds_px)
    head = headline(cells)
    report = Report(cells, pairs, head, sweep_table(points, config.az_bin_deg, config.el_bin_deg), notes)
    write_report(out, report, config, sets, built)
    log.info("eval report -> %s", out)
    return report.as_dict()

