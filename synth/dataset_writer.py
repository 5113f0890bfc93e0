"""Resumable writing of a pair dataset: check the output directory, start or resume a run, finish
it; and the per-pair random stream that makes any subset of pairs reproducible.

Image files are written atomically first and the manifest line is appended last, so an
interrupted run leaves only complete entries (plus at most a truncated final line, dropped when
read). A rerun with the same identity resumes; a different identity is refused before any write.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from nacbase.errors import DatasetError, OutputError
from synth.dataset_manifest import (IDENTITY_KEYS, MANIFEST, META, read_dataset_manifest, read_meta,
                                    rewrite_manifest, write_meta)

# Tag that derives a pair's correspondence stream from its (seed, index[, frame]), apart from the
# stream of pair_rng: changing the number of correspondences leaves windows and poses alone.
CORRESPONDENCE_STREAM = 1


def check_output_dataset(root: str | os.PathLike, meta: dict) -> list[dict]:
    """Validate an output directory for writing a dataset with identity ``meta``; writes nothing.

    Returns the entries already written (for resuming). Raises :class:`OutputError` if ``root``
    is a file, a non-empty directory that is not a dataset, or a dataset with another identity
    (kind, config, seed or source).
    """
    out = Path(root)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a directory")
    if not out.exists() or not any(out.iterdir()):
        return []
    if not (out / META).is_file():
        raise OutputError(f"{out}: directory is not empty and holds no {META}; "
                          "choose an empty or new output directory")
    try:
        existing = read_meta(out)
    except DatasetError as err:
        raise OutputError(str(err)) from None
    for key in IDENTITY_KEYS:
        if existing.get(key) != meta.get(key):
            raise OutputError(
                f"{out}: holds another dataset (different {key}); choose another output directory")
    try:
        return read_dataset_manifest(out / MANIFEST)
    except DatasetError as err:
        raise OutputError(str(err)) from None


def begin_dataset(root: str | os.PathLike, meta: dict, keep: Sequence[dict]) -> None:
    """Create the directory and meta.json, and make the manifest hold exactly ``keep`` (drops a
    truncated last line or entries a caller found incomplete)."""
    out = Path(root)
    out.mkdir(parents=True, exist_ok=True)
    if not (out / META).is_file():
        write_meta(out, meta, {})
    manifest = out / MANIFEST
    if (not manifest.exists() or read_dataset_manifest(manifest) != list(keep)
            or not _ends_cleanly(manifest)):
        rewrite_manifest(manifest, keep)


def finish_dataset(root: str | os.PathLike, meta: dict, counts: dict) -> list[dict]:
    """Sort the manifest by index (a resumed run may have appended out of order) and record counts."""
    out = Path(root)
    entries = read_dataset_manifest(out / MANIFEST)
    if [e["index"] for e in entries] != sorted(e["index"] for e in entries):
        rewrite_manifest(out / MANIFEST, entries)
        entries = read_dataset_manifest(out / MANIFEST)
    write_meta(out, meta, counts)
    return entries


def _ends_cleanly(path: Path) -> bool:
    size = path.stat().st_size
    if size == 0:
        return True
    with open(path, "rb") as fh:
        fh.seek(size - 1)
        return fh.read(1) == b"\n"


def pair_rng(seed: int, index: int) -> np.random.Generator:
    """The RNG of one pair (or camera group): derived from (seed, index) only, so any subset of
    pairs can be (re)generated in any order with the same result."""
    return np.random.default_rng([int(seed), int(index)])
