"""Frames too small to register: a pair needs common ground of at least
:data:`nacmosaic.register.MIN_WINDOW_PX` grid pixels a side, so a frame whose footprint is
narrower (a 5 x 5 px cut-out inside a larger frame) cannot be registered whatever it overlaps.
Its pairs are rejected with that reason, without matching (matching would only find too few
common valid pixels, which misnames the problem).
"""

from __future__ import annotations

from typing import Sequence

from nacmosaic.frames import Frame
from nacmosaic.grid import MosaicGrid
from nacmosaic.overlap import footprint
from nacmosaic.register import MIN_WINDOW_PX, PairRegistration


def too_small_reason(frame: Frame, grid: MosaicGrid) -> str | None:
    """Why ``frame`` cannot be registered on ``grid`` (its footprint, in grid pixels, is under
    :data:`MIN_WINDOW_PX` a side), else None."""
    fp = footprint(frame, grid)
    w, h = fp.x1 - fp.x0, fp.y1 - fp.y0
    if min(w, h) >= MIN_WINDOW_PX:
        return None
    return (f"{frame.name} is {w:.0f} x {h:.0f} px in the mosaic grid: too small to register "
            f"(a pair needs at least {MIN_WINDOW_PX} x {MIN_WINDOW_PX} px of common ground)")


def reject_too_small(frames: Sequence[Frame], grid: MosaicGrid, pairs) -> dict[int, PairRegistration]:
    """The rejected registration of every pair (by its index in ``pairs``) that holds a frame too
    small to register."""
    reasons = {k: too_small_reason(f, grid) for k, f in enumerate(frames)}
    out = {}
    for n, p in enumerate(pairs):
        why = reasons[p.i] or reasons[p.j]
        if why is not None:
            out[n] = PairRegistration(p.i, p.j, False, why)
    return out
