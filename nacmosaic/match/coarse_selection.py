"""LoFTR's coarse match selection, as the model does it: the first maximum of each confidence row,
kept when it exceeds the threshold, is also its column's maximum (mutual nearest neighbour) and
both cells lie at least ``border_rm`` cells inside their image.

Cells are row-major over each image's coarse grid (rows, cols); cell (c, r) sits at
``stride * (c, r) + offset`` pixels, (x, y) with (0, 0) the centre of the top-left pixel.
"""

from __future__ import annotations

import numpy as np

from nacbase.errors import ModelError, ParameterError
from nacmosaic.match.dual_softmax import DEFAULT_CHUNK, CoarseFeatures, dual_softmax_best


def select_coarse_matches(conf: np.ndarray, grid0: tuple[int, int], grid1: tuple[int, int],
                          threshold: float, border_rm: int,
                          valid0: np.ndarray | None = None, valid1: np.ndarray | None = None,
                          extent0: tuple[int, int] | None = None, extent1: tuple[int, int] | None = None):
    """Mutual-nearest coarse matches from one pair's confidence matrix.

    ``conf``: (L0, L1) dual-softmax confidence, cells row-major over grids ``grid0 = (h0, w0)`` and
    ``grid1``. ``valid0`` / ``valid1``: optional bool (L0,) / (L1,) cells allowed to match.
    Returns ``(i_ids, j_ids, mconf)``: cell indices (int64) and their confidence, in raster order of
    image0's cells. Ties take the first column of a row, as ``torch.max`` does. ``extent0`` /
    ``extent1``: (rows, cols) of each grid covered by the image (the rest is padding); the border
    is measured from them, default the whole grid.
    """
    conf = np.asarray(conf)
    l0, l1 = conf.shape
    if l0 != grid0[0] * grid0[1] or l1 != grid1[0] * grid1[1]:
        raise ModelError(f"coarse confidence of shape {conf.shape} does not fit grids {grid0} and {grid1}")
    j_best = conf.argmax(axis=1)
    row_max = conf[np.arange(l0), j_best]
    return _select(j_best, row_max, conf.max(axis=0), row_max, grid0, grid1, max(float(threshold), 0.0), border_rm,
                   valid0, valid1, extent0, extent1)


def select_matches_from_features(coarse: CoarseFeatures, grid0: tuple[int, int], grid1: tuple[int, int],
                                 threshold: float, border_rm: int,
                                 valid0: np.ndarray | None = None, valid1: np.ndarray | None = None,
                                 extent0: tuple[int, int] | None = None, extent1: tuple[int, int] | None = None,
                                 chunk: int = DEFAULT_CHUNK):
    """:func:`select_coarse_matches` on the confidence implied by ``coarse`` features, computed
    ``chunk`` rows at a time (memory O(chunk * L1)). Mutuality is tested on the log confidence, so
    two cells whose confidences differ only below float32 resolution stay distinct."""
    l0, l1 = coarse.feat0.shape[0], coarse.feat1.shape[0]
    if l0 != grid0[0] * grid0[1] or l1 != grid1[0] * grid1[1]:
        raise ModelError(f"coarse features of {l0} and {l1} cells do not fit grids {grid0} and {grid1}")
    j_best, row_max, col_max = dual_softmax_best(coarse, chunk)
    return _select(j_best, row_max, col_max, np.exp(row_max.astype(np.float64)), grid0, grid1,
                   np.log(threshold) if threshold > 0 else -np.inf, border_rm, valid0, valid1, extent0, extent1)


def _select(j_best, row_max, col_max, row_conf, grid0, grid1, threshold, border_rm, valid0, valid1, extent0, extent1):
    # ``threshold`` is in the units of row_max (confidence or log confidence); ``row_conf`` is
    # what the matches report
    keep = (row_max > threshold) & (col_max[j_best] == row_max)
    keep &= _off_border(grid0, border_rm, extent0)
    keep &= _off_border(grid1, border_rm, extent1)[j_best]
    if valid0 is not None:
        keep &= np.asarray(valid0, bool).reshape(-1)
    if valid1 is not None:
        keep &= np.asarray(valid1, bool).reshape(-1)[j_best]
    i_ids = np.nonzero(keep)[0].astype(np.int64)
    return i_ids, j_best[i_ids].astype(np.int64), row_conf[i_ids]


def _off_border(grid: tuple[int, int], border: int, extent: tuple[int, int] | None = None) -> np.ndarray:
    h, w = grid
    eh, ew = extent or grid
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    if border <= 0:
        return ((rows < eh) & (cols < ew)).reshape(-1)
    ok = (rows >= border) & (cols >= border) & (rows < eh - border) & (cols < ew - border)
    return ok.reshape(-1)


def spread_by_confidence(i_ids: np.ndarray, conf: np.ndarray, grid: tuple[int, int], max_matches: int) -> np.ndarray:
    """Indices into ``i_ids`` (row-major cells of image0's coarse ``grid`` = (rows, cols)) of at
    most ``max_matches`` matches spread over the image: the grid is cut into square blocks of
    cells, as small as leaves no more blocks than ``max_matches``, and each block keeps its most
    confident match (``conf``; ties the first). All of them, in their order, when there are no
    more than ``max_matches``; otherwise the picks in raster order of image0's cells."""
    i_ids = np.asarray(i_ids, np.int64)
    if max_matches < 1:
        raise ParameterError("max_matches", f"must be at least 1 (got {max_matches})")
    if len(i_ids) <= max_matches:
        return np.arange(len(i_ids))
    rows, cols = grid
    side = max(1, int(np.ceil(np.sqrt(rows * cols / max_matches))))
    while int(np.ceil(rows / side)) * int(np.ceil(cols / side)) > max_matches:
        side += 1
    per_row = int(np.ceil(cols / side))
    block = (i_ids // cols // side) * per_row + (i_ids % cols) // side
    # most confident first within each block, then the first of each block
    order = np.lexsort((-np.asarray(conf, np.float64), block))
    first = np.ones(len(order), bool)
    first[1:] = block[order][1:] != block[order][:-1]
    return np.sort(order[first])


def cell_centres(ids: np.ndarray, grid_width: int, stride: int, offset: float = 0.0) -> np.ndarray:
    """(x, y) pixel positions (pixel-centre origin) of row-major coarse cell indices, float64 (N, 2)."""
    ids = np.asarray(ids, np.int64)
    return np.stack([ids % grid_width, ids // grid_width], axis=1).astype(np.float64) * stride + offset
