"""Build's match pictures (``--matches-dir``): one side-by-side PNG per registered pair, drawn on
the working images the pair was matched at."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from nacbase.progress import track
from nacmosaic.frames import Frame
from nacmosaic.grid import MosaicGrid
from nacmosaic.match.base import Matches
from nacmosaic.register import NO_OVERLAP, PairRegistration
from nacmosaic.transforms import residuals
from nacmosaic.warp import grid_to_work, warp_box

#: residual (pixels) at which a match line's colour reaches the far end of the scale (blue)
RESIDUAL_SCALE_PX = 2.0


def write_match_pictures(frames: Sequence[Frame], grid: MosaicGrid, results: Sequence[PairRegistration],
                         directory: Path) -> int:
    """One side-by-side picture per pair of its accepted inliers (or of nothing, if rejected),
    lines coloured by their residual under the pair's final transform (red = 0, blue >=
    :data:`RESIDUAL_SCALE_PX`). Returns the number of pictures written."""
    from nacmosaic.match.plot import write_match_plot

    directory.mkdir(parents=True, exist_ok=True)
    n = 0
    for r in track(results, "match pictures", len(results)):
        col0, row0, col1, row1 = r.window
        if col1 <= col0 or row1 <= row0 or r.reason == NO_OVERLAP:
            continue
        a = warp_box(frames[r.i], grid, r.window, r.decimation)
        b = warp_box(frames[r.j], grid, r.window, r.decimation)
        stem_i, stem_j = frames[r.i].path.stem, frames[r.j].path.stem
        write_match_plot(directory / f"{stem_i}__{stem_j}.png", np.where(a.valid, a.values, 0),
                         np.where(b.valid, b.values, 0), _working_matches(r), title=_title(r, stem_i, stem_j))
        n += 1
    return n


def _working_matches(r: PairRegistration) -> Matches:
    """The pair's inliers in working-image pixels, scored 1 at zero residual, 0 at the scale's end."""
    if not r.accepted:
        return Matches.empty()
    origin = [r.window[0], r.window[1]]
    score = np.clip(1.0 - residuals(r.h, r.points_i, r.points_j) / RESIDUAL_SCALE_PX, 0.0, 1.0)
    return Matches(grid_to_work(r.points_i, origin, r.decimation), grid_to_work(r.points_j, origin, r.decimation),
                   score)


def _title(r: PairRegistration, stem_i: str, stem_j: str) -> str:
    if r.accepted:
        return (f"{stem_i} - {stem_j}: {r.inliers} inliers, RMS {r.rms:.2f} px "
                f"(colour = residual {RESIDUAL_SCALE_PX:g} .. 0 px)")
    return f"{stem_i} - {stem_j}: rejected ({r.reason})"
