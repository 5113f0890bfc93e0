"""Build's adjustment stage: from the accepted pairs to one correction per frame (3x3, grid
pixels, see :mod:`nacmosaic.adjust`), one fixed frame per connected group, and tone gains.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from nacbase.errors import RegistrationError
from nacmosaic.adjust import Constraint, adjust, best_connected, frame_normalisation, solve_gains
from nacmosaic.compose import corrected_bbox
from nacmosaic.frames import Frame
from nacmosaic.grid import MosaicGrid
from nacmosaic.overlap import connected_groups
from nacmosaic.register import PairRegistration

log = logging.getLogger(__name__)

TONES = ("none", "gain")


@dataclass
class Solution:
    """Corrections per frame (None = excluded), the connected groups (lists of frame indices,
    largest first), each group's fixed frame, the index of the group tied to the anchor or
    reference, each accepted pair's RMS after adjustment (grid pixels) and the solver's message."""

    transforms: list
    groups: list
    anchors: list
    main_group: int
    pair_rms: dict
    message: str


def adjust_frames(frames: Sequence[Frame], results: Sequence[PairRegistration], model: str,
                  anchor: int | None, reference: int | None, excluded: Sequence[int],
                  require_connected: bool, grid: MosaicGrid) -> Solution:
    """Global adjustment over all accepted pairs, one fixed frame per connected group: the
    reference map's, else the anchor's, else the best-connected frame of each group."""
    n = len(frames)
    accepted = [r for r in results if r.accepted]
    constraints = [Constraint(r.i, r.j, r.points_i, r.points_j) for r in accepted]
    candidates = [k for k in range(n) if k not in excluded]
    groups = _groups(n, accepted, candidates, excluded)
    tied = reference if reference is not None else anchor
    main = next(gi for gi, g in enumerate(groups) if tied in g) if tied is not None else 0
    anchors = [_fixed_frame(g, reference, anchor, constraints) for g in groups]
    _report_disconnected(frames, [g for gi, g in enumerate(groups) if gi != main], reference, require_connected)
    centres = np.zeros((n, 2))
    scales = np.ones(n)
    for k, f in enumerate(frames):
        centres[k], scales[k] = frame_normalisation(corrected_bbox(f, grid, np.eye(3)))
    sol = adjust(n, constraints, model, {a: np.eye(3) for a in anchors}, centres, scales)
    transforms = list(sol.transforms)
    for k in candidates:
        if transforms[k] is None:
            transforms[k] = np.eye(3)
    for k in excluded:
        transforms[k] = None
    pair_rms = {(c.i, c.j): r for c, r in zip(constraints, sol.pair_rms)}
    return Solution(transforms, groups, anchors, main, pair_rms, sol.message)


def _groups(n: int, accepted, candidates, excluded) -> list[list[int]]:
    """Connected groups of the accepted pairs over the frames not excluded."""
    groups = [g for g in connected_groups(n, [(r.i, r.j) for r in accepted]) if g[0] not in excluded or len(g) > 1]
    groups = [[k for k in g if k in candidates] for g in groups]
    return [g for g in groups if g]


def _fixed_frame(group: Sequence[int], reference: int | None, anchor: int | None, constraints) -> int:
    if reference is not None and reference in group:
        return reference
    if anchor is not None and anchor in group:
        return anchor
    return best_connected(group, constraints)


def _report_disconnected(frames: Sequence[Frame], others, reference: int | None, require_connected: bool) -> None:
    """Fail (``require_connected``) or warn about groups not tied to the main one."""
    if not others:
        return
    names = "; ".join(", ".join(frames[k].name for k in g) for g in others)
    what = "the reference map" if reference is not None else "the anchor's group"
    if require_connected:
        raise RegistrationError(f"frames not connected to {what} by accepted pairs: {names} "
                                "(without require_connected they are mosaicked at their own georeferencing)")
    log.warning("frames not connected to %s: %s; each such group is kept at its own "
                "georeferencing", what, names)


def tone_gains(n: int, results: Sequence[PairRegistration], tone: str, anchors: Sequence[int]) -> np.ndarray:
    """Per-frame brightness gains (``tone`` "gain": matched across overlaps), or ones ("none")."""
    if tone == "none":
        return np.ones(n)
    means = [(r.i, r.j, r.means[0], r.means[1]) for r in results if r.accepted and r.means]
    return solve_gains(n, means, anchors)
