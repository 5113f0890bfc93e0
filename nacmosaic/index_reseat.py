"""Re-seating index-placed frames on their registered pairs before the global adjustment.

An index prior is off by hundreds of metres and, from four corners rounded to 0.01 deg, by a few
per cent in scale and skew. The global adjustment (:mod:`nacmosaic.adjust`) regularises every
correction's non-translation terms towards identity, as suits map georeferencing that is right
but for a shift; from an index prior that pull would hold frames several pixels off their matches.
So each index-placed frame is first moved by the chain of its accepted pair fits (breadth first
from a georeferenced frame, else from the best-connected frame of its group): its placement
becomes prior-then-chain, its pair points move with it, and the adjustment then starts at and
corrects near identity. Georeferenced frames are never moved.

Transforms are 3x3 in mosaic-grid pixel-centre coordinates (docs/conventions.md); a pair's ``h``
maps where a ground point appears in frame i's placement to where it appears in frame j's.
"""

from __future__ import annotations

from collections import deque
from dataclasses import replace
from typing import Sequence

import numpy as np

from nacmosaic.frames import Frame
from nacmosaic.grid import MosaicGrid
from nacmosaic.register import PairRegistration
from nacmosaic.transforms import apply


def reseat(frames: Sequence[Frame], results: Sequence[PairRegistration],
           grid: MosaicGrid) -> tuple[list[Frame], list[PairRegistration], dict[int, np.ndarray]]:
    """``(frames, results, moves)`` with every index-placed frame reached by accepted pairs moved by
    its chained fit; ``moves``: frame index -> the 3x3 grid move applied (only moved frames)."""
    moves = _chain(frames, [r for r in results if r.accepted and r.h is not None])
    if not moves:
        return list(frames), list(results), {}
    out_frames = [(_moved(f, grid, moves[k]) if k in moves else f) for k, f in enumerate(frames)]
    out_results = [_moved_result(r, moves) for r in results]
    return out_frames, out_results, moves


def _chain(frames: Sequence[Frame], accepted: Sequence[PairRegistration]) -> dict[int, np.ndarray]:
    """Breadth-first chained moves for the index-placed frames, per connected group."""
    adj: dict[int, list[tuple[int, np.ndarray]]] = {}
    for r in accepted:
        adj.setdefault(r.i, []).append((r.j, np.linalg.inv(r.h)))  # H_j = H_i h^-1
        adj.setdefault(r.j, []).append((r.i, np.asarray(r.h, float)))  # H_i = H_j h
    known: dict[int, np.ndarray] = {}
    order = sorted(adj, key=lambda k: (frames[k].placement is not None, -len(adj[k]), k))
    for root in order:
        if root in known:
            continue
        known[root] = np.eye(3)
        queue = deque([root])
        while queue:
            a = queue.popleft()
            for b, m in adj[a]:
                if b not in known:
                    known[b] = known[a] @ m if frames[b].placement is not None else np.eye(3)
                    queue.append(b)
    return {k: h for k, h in known.items() if frames[k].placement is not None and not np.allclose(h, np.eye(3))}


def _moved(frame: Frame, grid: MosaicGrid, move: np.ndarray) -> Frame:
    """``frame`` with its placement's lattice moved by ``move`` (grid pixels)."""
    p = frame.placement
    nodes = p.node_map.reshape(-1, 2)
    gx, gy = grid.map_to_pixel(nodes[:, 0], nodes[:, 1])
    moved = apply(move, np.stack([gx, gy], 1))
    mx, my = grid.pixel_to_map(moved[:, 0], moved[:, 1])
    placement = replace(p, node_map=np.stack([mx, my], 1).reshape(p.node_map.shape),
                        reseat_grid_px=move, index_prior=p.index_prior or p)
    return replace(frame, placement=placement, transform=placement.affine())


def _moved_result(r: PairRegistration, moves: dict[int, np.ndarray]) -> PairRegistration:
    mi, mj = moves.get(r.i, np.eye(3)), moves.get(r.j, np.eye(3))
    if r.i not in moves and r.j not in moves:
        return r
    h = None if r.h is None else mj @ r.h @ np.linalg.inv(mi)
    pi = apply(mi, r.points_i) if len(r.points_i) else r.points_i
    pj = apply(mj, r.points_j) if len(r.points_j) else r.points_j
    return replace(r, h=h, points_i=pi, points_j=pj)


def moved_from_prior_m(frame: Frame, grid: MosaicGrid, correction: np.ndarray) -> float | None:
    """How far (m) the frame's centre moved from its index prior (before any re-seating) to its
    final place under ``correction`` (grid pixels); None for frames without an index prior."""
    p = frame.placement
    if p is None:
        return None
    prior = p.index_prior or p
    centre = np.array([[(frame.width - 1) / 2, (frame.height - 1) / 2]])
    m0 = prior.pixel_to_map(centre)[0]
    m1 = p.pixel_to_map(centre)[0]
    g = apply(correction, np.stack(grid.map_to_pixel(m1[:1], m1[1:]), 1))[0]
    return float(np.hypot(*(np.array(grid.pixel_to_map(g[0], g[1])) - m0)))
