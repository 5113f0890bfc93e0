"""The on-disk format of a pair dataset: ``meta.json`` (identity) and ``manifest.jsonl`` (one line
per pair), read and written here.

Layout of one dataset directory (one "set")::

    meta.json         {"format": "nacmosaic-pairs", "version", "kind", "config", "seed", "source",
                       "counts"}; identity = everything but "counts"
    manifest.jsonl    one JSON object per pair, sorted by "index" once a run completes
    images/, masks/   ortho pairs: uint8 PNG windows and their shadow masks (0 / 255)
    cams/NNNNN/       perspective pairs: cam0 frame, cam1 frames, masks, depth0.npy, depth1.npy

Manifest entries store suns as ``{"azimuth_deg", "elevation_deg"}`` (degrees) and
correspondences as rows ``(x0, y0, x1, y1)`` (pixels, (0, 0) the centre of the top-left pixel);
:mod:`synth.ground_truth` says what the ground-truth fields mean.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable, Sequence

from nacbase.atomic import atomic_output
from nacbase.errors import DatasetError
from synth.render import Sun

FORMAT = "nacmosaic-pairs"
FORMAT_VERSION = 1
MANIFEST = "manifest.jsonl"
META = "meta.json"
KINDS = ("ortho", "perspective")

# Identity keys of meta.json: a rerun must match all of them to resume.
IDENTITY_KEYS = ("format", "version", "kind", "config", "seed", "source")
# Decimals of stored correspondences (pixels): a thousandth of a pixel is below any matcher's error.
CORRESPONDENCE_DECIMALS = 3
# Decimals of stored fractions and angles (shadow fractions, co-visibility, pitch and roll in deg).
FRACTION_DECIMALS = 6


def json_line(entry: dict) -> str:
    """One manifest line: compact, key-sorted JSON (deterministic bytes)."""
    return json.dumps(entry, sort_keys=True, separators=(",", ":"), allow_nan=False)


def read_dataset_manifest(path: str | os.PathLike) -> list[dict]:
    """Read a pair dataset's JSON-lines manifest. A truncated last line (interrupted append) is
    ignored; a bad line elsewhere raises :class:`DatasetError`. Missing file -> empty list."""
    p = Path(path)
    if not p.exists():
        return []
    text = p.read_text(encoding="utf-8")
    lines = text.split("\n")
    complete = lines[:-1]  # the part after the last newline was never finished
    entries = []
    for number, line in enumerate(complete, start=1):
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            raise DatasetError(f"{p}: line {number} is not valid JSON") from None
        if not isinstance(entry, dict) or "index" not in entry:
            raise DatasetError(f"{p}: line {number} is not a pair entry")
        entries.append(entry)
    return entries


def append_manifest(path: str | os.PathLike, entries: Sequence[dict]) -> None:
    """Append entries with one write + fsync, so a group of entries lands together or not at all
    (a torn write leaves a truncated last line, which :func:`read_dataset_manifest` drops)."""
    if not entries:
        return
    data = "".join(json_line(e) + "\n" for e in entries).encode("utf-8")
    with open(path, "ab") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def rewrite_manifest(path: str | os.PathLike, entries: Iterable[dict]) -> None:
    """Replace the manifest atomically with ``entries`` sorted by index."""
    ordered = sorted(entries, key=lambda e: e["index"])
    with atomic_output(path, suffix=".jsonl") as tmp:
        tmp.write_text("".join(json_line(e) + "\n" for e in ordered), encoding="utf-8")


def make_meta(kind: str, config: dict, seed: int, source: dict) -> dict:
    """The identity part of meta.json (JSON-serialisable, deterministic)."""
    if kind not in KINDS:
        raise DatasetError(f"unknown dataset kind {kind!r} (expected one of {KINDS})")
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "kind": kind, "config": config,
            "seed": int(seed), "source": source}
    # Round-trip through JSON so tuples compare equal to what is read back later.
    return json.loads(json.dumps(meta))


def read_meta(root: str | os.PathLike) -> dict:
    """Read ``root/meta.json``; raise :class:`DatasetError` if missing or not a pair dataset."""
    p = Path(root) / META
    if not p.is_file():
        raise DatasetError(f"{Path(root)}: not a pair dataset (no {META})")
    try:
        meta = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError:
        raise DatasetError(f"{p}: not valid JSON") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DatasetError(f"{p}: not a nacmosaic pair dataset")
    if meta.get("version") != FORMAT_VERSION:
        raise DatasetError(f"{p}: format version {meta.get('version')} (this code reads {FORMAT_VERSION})")
    if meta.get("kind") not in KINDS:
        raise DatasetError(f"{p}: unknown dataset kind {meta.get('kind')!r}")
    return meta


def write_meta(root: str | os.PathLike, meta: dict, counts: dict | None = None) -> None:
    """Write meta.json atomically (identity plus ``counts``)."""
    full = dict(meta)
    full["counts"] = counts or {}
    with atomic_output(Path(root) / META, suffix=".json") as tmp:
        tmp.write_text(json.dumps(full, sort_keys=True, indent=2) + "\n", encoding="utf-8")


def sun_to_json(sun: Sun) -> dict:
    """``{"azimuth_deg", "elevation_deg"}`` of a sun (manifest form)."""
    return {"azimuth_deg": float(sun.azimuth_deg), "elevation_deg": float(sun.elevation_deg)}


def sun_from_json(d: dict) -> Sun:
    """Inverse of :func:`sun_to_json`."""
    return Sun(azimuth_deg=float(d["azimuth_deg"]), elevation_deg=float(d["elevation_deg"]))
