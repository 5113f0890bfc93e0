"""Refuse frames with nothing to register (all nodata, all shadow), comparing like with like.

The all-shadow test compares a frame's brightness range (p1-p99, in its own units) with that of
the other frames. Frames in different units cannot be compared in raw numbers: an 8-bit frame's
range (about 200 DN) is tiny beside a 16-bit one's (about 40,000 DN) and huge beside an I/F
frame's (about 0.3), so comparing them would reject the good frame. Each frame is compared only
with the frames of its own units (pixel type and the product's units: ``uint8 DN``, ``uint16 DN``,
``float32 I/F``); a frame alone in its units is not compared (nothing says what is dark in them).
"""

from __future__ import annotations

import logging
from collections import defaultdict
from typing import Sequence

import numpy as np

from nacbase.errors import InputError
from nacmosaic.frames import Frame, FrameStats

log = logging.getLogger(__name__)

#: a frame whose p1-p99 contrast is at most this share of the median of its units' frames is all shadow
ALL_SHADOW_CONTRAST = 0.05


def frame_units(frame: Frame) -> str:
    """What a frame's values are: its pixel type and units, e.g. ``uint16 DN`` or ``float32 I/F``."""
    units = frame.product.units if frame.product is not None else "DN"
    return f"{frame.dtype} {units}"


def check_frames_lit(frames: Sequence[Frame], stats: Sequence[FrameStats]) -> None:
    """Raise :class:`InputError` for the first frame without valid pixels or all in shadow (its
    contrast at most :data:`ALL_SHADOW_CONTRAST` of the median of the frames in its units); warn
    once when the frames come in more than one unit."""
    groups: dict[str, list[float]] = defaultdict(list)
    for f, s in zip(frames, stats):
        groups[frame_units(f)].append(s.contrast)
    for f, s in zip(frames, stats):
        if s.valid_fraction == 0:
            raise InputError(f"{f.path}: has no valid pixels (all nodata); remove it from the inputs")
        peers = groups[frame_units(f)]
        if len(peers) > 1 and s.contrast <= ALL_SHADOW_CONTRAST * float(np.median(peers)):
            raise InputError(f"{f.path}: all shadow (no lit terrain to register); remove it from the inputs")
    if len(groups) > 1:
        counts = ", ".join(f"{len(v)} in {k}" for k, v in sorted(groups.items()))
        log.warning("the frames come in different units (%s): each is checked for shadow only against "
                    "frames of its own units, and the mosaic scales them into one (the report's units "
                    "say which, and by what factor)", counts)
