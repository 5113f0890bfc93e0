"""The report folder's per-pair journal (``results.jsonl``, :class:`ResultsJournal`): appended as
pairs finish, read back when an eval resumes."""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import Sequence

from training.evaluation.config import EvalConfig
from training.evaluation.metrics import registration_method
from training.evaluation.results import PairEvaluation, SweepPoint


class ResultsJournal:
    """``results.jsonl`` of a report folder: one JSON line per matched pair, appended and flushed as
    each pair finishes (append-only: a later line for the same pair wins; an overwriting eval
    starts it afresh), so that an interrupted eval can be resumed. A line holds the dataset
    folder (resolved path), set name, matcher label,
    :func:`~training.evaluation.specs.matcher_fingerprint`, the per-pair settings, the
    :class:`PairEvaluation` and its sweep points as ``[floor, matches, correct1, correct5]`` rows."""

    def __init__(self, path: Path, config: EvalConfig):
        self.path = path
        self.settings = {"max_size": config.max_size, "thresholds_px": list(config.thresholds_px),
                         "sweep": list(config.sweep)}
        self._line_ended = False
        self._earlier_records: list[dict] | None = None

    def earlier(self, data: Path, set_name: str, label: str,
                fingerprint: str, kind: str) -> dict[int, tuple[PairEvaluation, list[SweepPoint]]]:
        """Results of an earlier run for this dataset (of ``kind``), matcher and settings, by pair
        index. Lines that do not parse (a run killed mid-write) or do not fit are ignored; the last
        line of a pair wins."""
        found = {}
        if self._earlier_records is None:
            # read and parse once: what this run appends belongs to other (set, matcher) keys
            self._earlier_records = []
            for line in self.path.read_text().splitlines() if self.path.is_file() else []:
                try:
                    self._earlier_records.append(json.loads(line))
                except ValueError:
                    continue
        for rec in self._earlier_records:
            try:
                if (rec["data"], rec["set"], rec["matcher"], rec["fingerprint"], rec["settings"]) != (
                        str(data.resolve()), set_name, label, fingerprint, self.settings_for(kind)):
                    continue
                pair = PairEvaluation(**rec["pair"])
                points = [SweepPoint(set_name, label, pair.index, pair.az_diff, pair.el_diff, float(f), int(k),
                                     int(c1), int(c5)) for f, k, c1, c5 in rec["sweep"]]
            except (ValueError, KeyError, TypeError):
                continue
            found[pair.index] = (pair, points)
        return found

    def settings_for(self, kind: str) -> dict:
        """The per-pair settings a ``kind`` dataset's lines carry: ortho lines also name how
        :func:`~training.evaluation.metrics.registration_error` places a frame (perspective pairs
        are not registered)."""
        if kind != "ortho":
            return self.settings
        return {**self.settings, "registration": registration_method()}

    def record(self, data: Path, fingerprint: str, pair: PairEvaluation, points: Sequence[SweepPoint],
               kind: str) -> None:
        """Append one pair's results."""
        if not self._line_ended:
            # a run killed mid-write leaves a cut line: end it, so the next line parses on its own
            if self.path.is_file() and self.path.stat().st_size:
                with open(self.path, "rb") as fh:
                    fh.seek(-1, os.SEEK_END)
                    cut = fh.read(1) != b"\n"
                if cut:
                    with open(self.path, "a") as fh:
                        fh.write("\n")
            self._line_ended = True
        with open(self.path, "a") as fh:
            fh.write(self._line(data, pair.set, pair.matcher, fingerprint, pair, points, kind))
            fh.flush()

    def _line(self, data: Path, set_name: str, label: str, fingerprint: str, pair: PairEvaluation,
              points: Sequence[SweepPoint], kind: str) -> str:
        rec = {"data": str(data.resolve()), "set": set_name, "matcher": label, "fingerprint": fingerprint,
               "settings": self.settings_for(kind), "pair": asdict(pair),
               "sweep": [[p.min_confidence, p.matches, p.correct1, p.correct5] for p in points]}
        return json.dumps(rec) + "\n"
