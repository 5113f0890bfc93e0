"""Pair registrations kept in ``<out>.work/pairs/`` so an interrupted or repeated build resumes.

Each pair is one ``.npz`` (written atomically) named by a key that hashes everything its result
depends on: both input files (path, size, modification time, georeferencing), the overlap
window, the working grid, the matcher (its name and the sha256 of its model graphs, so a replaced
or upgraded model file registers the pairs again), the registration settings and
:data:`CACHE_VERSION`. A cached result is therefore reused only where registering again would give
the same one: ``--overwrite`` (which replaces outputs) keeps the cache; ``--fresh`` clears it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from nacbase.atomic import atomic_output
from nacmosaic.frames import Frame
from nacmosaic.grid import MosaicGrid
from nacmosaic.matcher_spec import MatcherSpec
from nacmosaic.register import PairRegistration, RegistrationConfig

log = logging.getLogger(__name__)

#: hex digits of the SHA-256 kept in a cache file's name (80 bits: no collision in any one build)
KEY_DIGITS = 20
#: raised when what a cached pair means changes, so older cache files are never read as current
CACHE_VERSION = 3


class PairCache:
    """The pair results of builds writing to one work folder (``<out>.work``)."""

    def __init__(self, workdir: Path):
        self.folder = Path(workdir) / "pairs"

    @staticmethod
    def key(fi: Frame, fj: Frame, window, grid: MosaicGrid, matcher: MatcherSpec, config: RegistrationConfig) -> str:
        """The cache key of registering ``fi`` and ``fj`` over ``window`` (an overlap Footprint)
        with ``matcher`` (its name and model checksums) under ``config``."""
        def ident(f: Frame):
            st = f.path.stat()
            return [str(f.path.resolve()), st.st_size, st.st_mtime_ns, list(f.transform)[:6]]

        blob = json.dumps([ident(fi), ident(fj), asdict(window), list(grid.transform)[:6],
                           grid.crs.to_wkt() if grid.crs else None, matcher.name, matcher.model_sha256,
                           asdict(config), CACHE_VERSION],
                          sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:KEY_DIGITS]

    def clear(self) -> int:
        """Remove every stored pair (``--fresh``): the next registrations all run again. Call it
        only with the work folder locked. Returns how many were removed."""
        removed = 0
        for path in sorted(self.folder.glob("*.npz")) if self.folder.is_dir() else []:
            path.unlink(missing_ok=True)
            removed += 1
        if removed:
            log.info("--fresh: %d cached pair result(s) removed from %s", removed, self.folder)
        return removed

    def save(self, key: str, r: PairRegistration) -> None:
        """Store ``r`` under ``key``."""
        meta = dict(accepted=r.accepted, reason=r.reason, matches=r.matches, inliers=r.inliers,
                    rms=None if not math.isfinite(r.rms) else r.rms, means=r.means, decimation=r.decimation,
                    window=list(r.window), grid_shifts=r.grid_shifts, short_of_inliers=r.short_of_inliers)
        self.folder.mkdir(parents=True, exist_ok=True)
        with atomic_output(self.folder / f"{key}.npz") as tmp:
            np.savez(tmp, points_i=r.points_i, points_j=r.points_j,
                     h=np.eye(3) if r.h is None else r.h, has_h=r.h is not None, meta=json.dumps(meta))

    def load(self, key: str, i: int, j: int) -> PairRegistration | None:
        """The result stored under ``key`` as the pair (``i``, ``j``), or None (absent or unreadable)."""
        path = self.folder / f"{key}.npz"
        if not path.exists():
            return None
        try:
            with np.load(path) as z:
                meta = json.loads(str(z["meta"]))
                return PairRegistration(
                    i, j, bool(meta["accepted"]), meta["reason"], int(meta["matches"]), int(meta["inliers"]),
                    float("nan") if meta["rms"] is None else float(meta["rms"]),
                    z["h"] if bool(z["has_h"]) else None, z["points_i"], z["points_j"],
                    None if meta["means"] is None else tuple(meta["means"]), float(meta["decimation"]),
                    tuple(meta["window"]), int(meta["grid_shifts"]), bool(meta["short_of_inliers"]))
        except (OSError, ValueError, KeyError):
            log.debug("ignoring unreadable cache file %s", path)
            return None
