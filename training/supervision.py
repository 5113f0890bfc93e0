"""Ground-truth targets for LoFTR from a pixel mapping image0 -> image1.

A *mapping* is a callable taking points of image0 ``(B, N, 2)`` float pixel ``(x, y)`` (pixel-centre
convention, (0, 0) = centre of the top-left pixel) and returning their positions in image1
``(B, N, 2)``, NaN where a point has no correspondence (e.g. no depth). Ortho pairs are pure
translations (:func:`translation_mapping`); a perspective pair plugs in a depth + pose warp with the
same signature, and :func:`grid_mapping` wraps a dense precomputed correspondence field.

Coarse targets: cell ``i`` of image0 (anchor pixel ``8 * (col, row)``) matches the cell of image1
whose anchor is nearest to the mapped anchor, when both cells are valid (at least half of the 8 x 8
pixels around each anchor valid and not in shadow) and the mapped anchor lies inside image1.
Fine targets: the mapped anchor relative to the matched cell's anchor, in units of the half fine
window (4 pixels); the nearest-anchor rule puts a target in [-1, 1] along each axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from nacbase.errors import InputError
from training.model import COARSE_STRIDE, FINE_OFFSET_SCALE

Mapping = Callable[[Tensor], Tensor]

#: stands in for a NaN (unmapped) position: far outside any image, so the inside test drops it
_NOWHERE_PX = -1e6
#: default share of a cell's 8 x 8 pixels that must be valid for the cell to take part
MIN_VALID_FRACTION = 0.5


def translation_mapping(shift: Tensor) -> Mapping:
    """Mapping for ortho pairs: point (x, y) of image0 is (x + dx, y + dy) in image1; ``shift`` is
    (B, 2) pixels (dx, dy)."""
    shift = torch.as_tensor(shift, dtype=torch.float32)
    if shift.dim() != 2 or shift.shape[1] != 2:
        raise InputError(f"translation shift: expected shape (B, 2), got {tuple(shift.shape)}")

    def apply(points: Tensor) -> Tensor:
        return points + shift[:, None, :].to(points)

    return apply


def grid_mapping(grid: Tensor) -> Mapping:
    """Mapping from a dense field ``grid`` (B, H, W, 2): ``grid[b, row, col]`` is the image1 (x, y) of
    image0 pixel (col, row), NaN where there is none. Points are looked up at the nearest pixel."""
    if grid.dim() != 4 or grid.shape[-1] != 2:
        raise InputError(f"correspondence grid: expected shape (B, H, W, 2), got {tuple(grid.shape)}")

    def apply(points: Tensor) -> Tensor:
        b, h, w, _ = grid.shape
        col = points[..., 0].round().long()
        row = points[..., 1].round().long()
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        flat = (torch.arange(b)[:, None] * h * w + row.clamp(0, h - 1) * w + col.clamp(0, w - 1)).reshape(-1)
        out = grid.reshape(-1, 2)[flat].reshape(points.shape).to(points)
        return torch.where(inside[..., None], out, torch.full_like(out, float("nan")))

    return apply


@dataclass(frozen=True)
class CoarseTargets:
    """Ground-truth coarse matches of a batch.

    ``matrix`` (B, L, L) bool; ``b_ids``, ``i_ids``, ``j_ids`` (M,) int64 of its True entries;
    ``points1`` (M, 2) exact image1 pixel (x, y) of each image0 anchor; ``valid0``, ``valid1``
    (B, L) bool usable cells; ``grid`` (hc, wc) coarse grid size.
    """

    matrix: Tensor
    b_ids: Tensor
    i_ids: Tensor
    j_ids: Tensor
    points1: Tensor
    valid0: Tensor
    valid1: Tensor
    grid: tuple[int, int]


def cell_valid(valid: Tensor, min_fraction: float = MIN_VALID_FRACTION) -> Tensor:
    """(B, H, W) bool pixel validity -> (B, L) bool: at least ``min_fraction`` of the 8 x 8 pixels
    around each cell anchor ([8c - 4, 8c + 4) along each axis) are valid."""
    half = COARSE_STRIDE // 2
    x = F.pad(valid[:, None].float(), (half, half, half, half), mode="replicate")
    frac = F.avg_pool2d(x, COARSE_STRIDE, stride=COARSE_STRIDE)
    hc, wc = valid.shape[1] // COARSE_STRIDE, valid.shape[2] // COARSE_STRIDE
    return (frac[:, 0, :hc, :wc] >= min_fraction).reshape(valid.shape[0], hc * wc)


def coarse_targets(mapping: Mapping, image_hw: tuple[int, int], valid0: Tensor, valid1: Tensor,
                   min_valid_fraction: float = MIN_VALID_FRACTION) -> CoarseTargets:
    """Coarse ground truth for a batch of pairs of size ``image_hw`` = (H, W) pixels (multiples of 8).

    ``valid0``, ``valid1`` (B, H, W) bool: True where a pixel is usable (inside the data and not in
    cast shadow). When several image0 cells map to one image1 cell, the nearest one is kept.
    """
    h, w = image_hw
    if h % COARSE_STRIDE or w % COARSE_STRIDE:
        raise InputError(f"image size {h}x{w}: must be a multiple of {COARSE_STRIDE}")
    if valid0.shape[1:] != (h, w) or valid1.shape[1:] != (h, w) or valid0.shape[0] != valid1.shape[0]:
        raise InputError(f"validity masks {tuple(valid0.shape)}, {tuple(valid1.shape)} do not match image {h}x{w}")
    b = valid0.shape[0]
    hc, wc = h // COARSE_STRIDE, w // COARSE_STRIDE
    n = hc * wc
    cells = torch.arange(n)
    anchors = torch.stack([cells % wc, cells // wc], -1).float() * COARSE_STRIDE      # (L, 2) x, y
    p1 = mapping(anchors[None].expand(b, -1, -1).contiguous())                         # (B, L, 2)
    cv0, cv1 = cell_valid(valid0, min_valid_fraction), cell_valid(valid1, min_valid_fraction)
    finite = torch.isfinite(p1).all(-1)
    p1s = torch.nan_to_num(p1, nan=_NOWHERE_PX)
    inside = (p1s[..., 0] >= -0.5) & (p1s[..., 0] <= w - 0.5) & (p1s[..., 1] >= -0.5) & (p1s[..., 1] <= h - 0.5)
    cj = torch.round(p1s / COARSE_STRIDE).long()
    cj[..., 0].clamp_(0, wc - 1)
    cj[..., 1].clamp_(0, hc - 1)
    j = cj[..., 1] * wc + cj[..., 0]                                                   # (B, L)
    ok = finite & inside & cv0 & torch.gather(cv1, 1, j)
    b_ids, i_ids = torch.where(ok)
    j_ids = j[b_ids, i_ids]
    pts = p1s[b_ids, i_ids]
    if b_ids.numel():
        # one-to-one: keep the image0 cell whose mapped anchor is nearest to the image1 anchor
        dist = (pts - anchors[j_ids]).norm(dim=-1)
        key = b_ids * n + j_ids
        best = torch.full((b * n,), float("inf")).scatter_reduce(0, key, dist, reduce="amin")
        keep = dist <= best[key]
        b_ids, i_ids, j_ids, pts, key = b_ids[keep], i_ids[keep], j_ids[keep], pts[keep], key[keep]
        _, first = _first_unique(key)
        b_ids, i_ids, j_ids, pts = b_ids[first], i_ids[first], j_ids[first], pts[first]
    matrix = torch.zeros(b, n, n, dtype=torch.bool)
    matrix[b_ids, i_ids, j_ids] = True
    return CoarseTargets(matrix, b_ids, i_ids, j_ids, pts, cv0, cv1, (hc, wc))


def _first_unique(key: Tensor) -> tuple[Tensor, Tensor]:
    """Unique values of ``key`` and the index of the first occurrence of each."""
    uniq, inverse = torch.unique(key, return_inverse=True)
    pos = torch.arange(key.numel())
    first = torch.full((uniq.numel(),), key.numel(), dtype=torch.long).scatter_reduce(0, inverse, pos, reduce="amin")
    return uniq, first


def fine_targets(gt: CoarseTargets, max_matches: int | None = None,
                 generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Matches for the fine stage and their targets: (b_ids, i_ids, j_ids, offsets (M, 2)), offsets
    being ``(points1 - anchor_j) / 4`` (half fine windows). At most ``max_matches`` ground-truth
    matches, drawn at random with ``generator`` when there are more."""
    m = gt.b_ids.numel()
    sel = torch.arange(m)
    if max_matches is not None and m > max_matches:
        sel = torch.randperm(m, generator=generator)[:max_matches].sort().values
    wc = gt.grid[1]
    j = gt.j_ids[sel]
    anchor1 = torch.stack([j % wc, j // wc], -1).float() * COARSE_STRIDE
    offsets = (gt.points1[sel] - anchor1) / FINE_OFFSET_SCALE
    return gt.b_ids[sel], gt.i_ids[sel], j, offsets
