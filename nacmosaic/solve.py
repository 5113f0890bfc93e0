"""Build's adjustment stage: from the accepted pairs to one correction per frame (3x3, grid
pixels, see :mod:`nacmosaic.adjust`) plus, for strips, an along-track displacement
(:mod:`nacmosaic.alongtrack`), one fixed frame per connected group, and tone gains.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from nacbase.errors import RegistrationError
from nacmosaic.adjust import Constraint, adjust, best_connected, frame_normalisation, solve_gains
from nacmosaic.adjust_alongtrack import AlongTrack
from nacmosaic.alongtrack import DEFAULT_KNOT_SPACING_LINES, is_strip
from nacmosaic.compose import corrected_bbox
from nacmosaic.frames import Frame
from nacmosaic.grid import MosaicGrid, frame_to_grid, grid_to_frame
from nacmosaic.overlap import connected_groups
from nacmosaic.register import PairRegistration

log = logging.getLogger(__name__)

TONES = ("none", "gain")


@dataclass
class Solution:
    """Corrections per frame (None = excluded), the connected groups (lists of frame indices,
    largest first), each group's fixed frame, the index of the group tied to the anchor or
    reference, each accepted pair's RMS after adjustment (grid pixels), the solver's message and
    per frame its along-track displacement (None = none; empty = no frame has one)."""

    transforms: list
    groups: list
    anchors: list
    main_group: int
    pair_rms: dict
    message: str
    displacements: list = field(default_factory=list)


def adjust_frames(frames: Sequence[Frame], results: Sequence[PairRegistration], model: str,
                  anchor: int | None, reference: int | None, excluded: Sequence[int],
                  require_connected: bool, grid: MosaicGrid, along_track: str = "auto",
                  knot_spacing: float = DEFAULT_KNOT_SPACING_LINES, ground: Sequence[int] = ()) -> Solution:
    """Global adjustment over all accepted pairs, one fixed frame per connected group: the
    reference map's, else the anchor's, else the best-connected frame of each group. Frames that
    ``along_track`` picks (:func:`nacmosaic.alongtrack.is_strip`; never a fixed one) also get a
    displacement along their lines with knots ``knot_spacing`` lines apart."""
    n = len(frames)
    accepted = [r for r in results if r.accepted]
    constraints = [Constraint(r.i, r.j, r.points_i, r.points_j) for r in accepted]
    candidates = [k for k in range(n) if k not in excluded]
    groups = _groups(n, accepted, candidates, excluded)
    tied = reference if reference is not None else anchor
    main = next(gi for gi, g in enumerate(groups) if tied in g) if tied is not None else 0
    # ``ground``: DEM renders (nacmosaic.dem_tie), each fixed at identity; one stands as its group's anchor
    # a frame without georeferencing has no position of its own to lend its group
    placed = {k for k, f in enumerate(frames) if f.placed}
    anchors = [_fixed_frame(g, reference, anchor, constraints, ground, placed) for g in groups]
    _report_disconnected(frames, [g for gi, g in enumerate(groups) if gi != main and not set(g) & set(ground)],
                         reference, require_connected)  # a group tied to the DEM is on the ground
    centres = np.zeros((n, 2))
    scales = np.ones(n)
    for k, f in enumerate(frames):
        centres[k], scales[k] = frame_normalisation(corrected_bbox(f, grid, np.eye(3)))
    fixed = {a: np.eye(3) for a in [*anchors, *(r for r in ground if r in candidates)]}
    strips = _strips(frames, grid, [k for k in candidates if k not in fixed], along_track, knot_spacing)
    if strips:
        constraints = [_with_lines(c, frames, grid, strips) for c in constraints]
    sol = adjust(n, constraints, model, fixed, centres, scales, along_track=strips)
    transforms = list(sol.transforms)
    for k in candidates:
        if transforms[k] is None:
            transforms[k] = np.eye(3)
    for k in excluded:
        transforms[k] = None
    pair_rms = {(c.i, c.j): r for c, r in zip(constraints, sol.pair_rms)}
    return Solution(transforms, groups, anchors, main, pair_rms, sol.message, list(sol.displacements))


def _strips(frames: Sequence[Frame], grid: MosaicGrid, free: Sequence[int], mode: str,
            spacing: float) -> dict[int, AlongTrack]:
    """The along-track model of each frame of ``free`` that ``mode`` picks, with its line
    direction in the grid (the grid step of one line down the frame's centre column)."""
    out = {}
    for k in free:
        f = frames[k]
        if not is_strip(f.width, f.height, mode):
            continue
        c = np.array([[(f.width - 1) / 2, (f.height - 1) / 2], [(f.width - 1) / 2, (f.height + 1) / 2]])
        g = frame_to_grid(f, grid, c)
        u = (g[1] - g[0]) / np.linalg.norm(g[1] - g[0])
        out[k] = AlongTrack(f.height, float(spacing), (float(u[0]), float(u[1])))
    return out


def _with_lines(c: Constraint, frames: Sequence[Frame], grid: MosaicGrid, strips) -> Constraint:
    """``c`` with each strip side's frame lines (rows under the input georeferencing)."""
    def lines(f, pts):
        return grid_to_frame(frames[f], grid, pts[:, 0], pts[:, 1])[1] if f in strips else None

    return Constraint(c.i, c.j, c.points_i, c.points_j, lines(c.i, c.points_i), lines(c.j, c.points_j))


def _groups(n: int, accepted, candidates, excluded) -> list[list[int]]:
    """Connected groups of the accepted pairs over the frames not excluded."""
    groups = [g for g in connected_groups(n, [(r.i, r.j) for r in accepted]) if g[0] not in excluded or len(g) > 1]
    groups = [[k for k in g if k in candidates] for g in groups]
    return [g for g in groups if g]


def _fixed_frame(group: Sequence[int], reference: int | None, anchor: int | None, constraints,
                 ground: Sequence[int] = (), placed: set[int] | None = None) -> int:
    """The frame that keeps its correction in ``group``: the reference map, a DEM render, the
    anchor, else the best-connected frame among those with a placement of their own (``placed``)."""
    if reference is not None and reference in group:
        return reference
    if any(r in group for r in ground):
        return next(r for r in ground if r in group)
    if anchor is not None and anchor in group:
        return anchor
    own = [k for k in group if placed is None or k in placed]
    return best_connected(own or group, constraints)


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


def tone_gains(n: int, results: Sequence[PairRegistration], tone: str, anchors: Sequence[int],
               unit_factors: np.ndarray | None = None) -> np.ndarray:
    """Per-frame brightness gains (``tone`` "gain": matched across overlaps), or ones ("none"),
    applied on top of ``unit_factors`` (n,; :mod:`nacmosaic.units`, None = all ones): the
    overlaps' means are compared once in one unit, and the returned gains include the factors."""
    factors = np.ones(n) if unit_factors is None else np.asarray(unit_factors, float)
    if tone == "none":
        return factors.copy()
    means = [(r.i, r.j, r.means[0] * factors[r.i], r.means[1] * factors[r.j])
             for r in results if r.accepted and r.means]
    return factors * solve_gains(n, means, anchors)
