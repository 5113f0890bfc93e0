"""One radiometric scale for a mosaic of frames that come in different units.

Real NAC products come as 8-bit DN (EDR), 16-bit DN and float I/F (CDR, ISIS level 1). Blended
in raw numbers, an I/F frame (values about 0.05) next to an 8-bit one (about 100) is black, and
the blend has no common meaning. Each group of frames in the same units (pixel type and product
units, :func:`nacmosaic.lit_check.frame_units`) is scaled by one factor into the units of the
reference group: the ratio of the groups' median brightness range (p1-p99 of the valid pixels,
:class:`nacmosaic.frames.FrameStats`). One factor per group, not per frame, keeps the brightness
differences between frames of the same units, which are the tone step's job (``--tone gain``).
A range ratio is used rather than a mean ratio because polar frames are mostly shadow, whose
level says little about the scale of the lit ground.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from nacmosaic.frames import Frame, FrameStats
from nacmosaic.lit_check import frame_units

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class UnitScales:
    """Per-frame factors (n,) that put each frame's values in ``units`` (the reference frame's)."""

    factors: np.ndarray
    units: str
    reference: str

    def record(self, frames: Sequence[Frame]) -> dict:
        """The report's ``units``: the mosaic's units, and each scaled group's factor."""
        scaled = {}
        for f, s in zip(frames, self.factors):
            if s != 1.0:
                scaled.setdefault(frame_units(f), dict(factor=float(s), frames=[]))["frames"].append(f.name)
        return dict(units=self.units, reference_frame=self.reference, scaled=scaled)


def unit_scales(frames: Sequence[Frame], stats: Sequence[FrameStats], reference: int) -> UnitScales:
    """Scale factors for ``frames`` (with their ``stats``) into the units of ``frames[reference]``;
    all ones when every frame has the same units. A group whose range is not positive keeps 1."""
    n = len(frames)
    ref_units = frame_units(frames[reference])
    groups: dict[str, list[int]] = defaultdict(list)
    for k, f in enumerate(frames):
        groups[frame_units(f)].append(k)
    factors = np.ones(n)
    if len(groups) > 1:
        ref_range = float(np.median([stats[k].contrast for k in groups[ref_units]]))
        for units, members in groups.items():
            group_range = float(np.median([stats[k].contrast for k in members]))
            if units != ref_units and group_range > 0 and ref_range > 0:
                factors[members] = ref_range / group_range
                log.info("frames in %s scaled by %.6g into %s (the units of %s)", units,
                         ref_range / group_range, ref_units, frames[reference].name)
    return UnitScales(factors, ref_units, frames[reference].name)
