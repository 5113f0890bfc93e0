"""The dual-softmax coarse confidence of LoFTR, computed in row chunks from the two images' coarse
matching features, never holding the L0 x L1 matrix (peak memory O(chunk * L1)).

The similarity is ``S = feat0 feat1^T / T`` and ``conf = softmax(S, axis=0) * softmax(S, axis=1)``
(normalised over image0's cells times over image1's), exactly as the model's ``forward_coarse``;
here ``log conf_ij = 2 S_ij - lse_row_i - lse_col_j`` with the log-sum-exp of each row and column.
Cells are row-major over each image's coarse grid.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from nacbase.errors import ParameterError

#: rows of the similarity matrix held at once: 1024 x 16384 float32 cells is 64 MB per temporary
DEFAULT_CHUNK = 1024
#: a column sum (relative to the chunk's largest row maximum) below this is recomputed directly:
#: far above float32's smallest normal (1e-38), so the products that formed it kept their digits
_COLUMN_SUM_FLOOR = 1e-20
#: chunks processed at once (numpy's elementwise exp runs on one core and releases the GIL); peak
#: memory of the dual softmax is about 3 * workers * chunk * L1 * 4 bytes
DEFAULT_WORKERS = max(1, min(2, os.cpu_count() or 1))


@dataclass(frozen=True)
class CoarseFeatures:
    """Matching features of one pair's coarse cells: ``feat0`` (L0, C), ``feat1`` (L1, C) float32,
    rows are row-major cells; similarity ``S = feat0 @ feat1.T / temperature``."""

    feat0: np.ndarray
    feat1: np.ndarray
    temperature: float


def _similarity(coarse: CoarseFeatures, start: int, stop: int, dtype=np.float32) -> np.ndarray:
    s = coarse.feat0[start:stop].astype(dtype, copy=False) @ coarse.feat1.astype(dtype, copy=False).T
    s *= dtype(1.0 / coarse.temperature)
    return s


def _logsumexp(s: np.ndarray, axis: int, work: np.ndarray) -> np.ndarray:
    # ``work`` (s's shape) is reused across calls: fresh chunk-sized arrays cost page faults
    m = s.max(axis=axis)
    np.subtract(s, np.expand_dims(m, axis), out=work)
    np.exp(work, out=work)
    return m.astype(np.float64) + np.log(work.sum(axis=axis, dtype=np.float64))


def _map_chunks(fn, n_rows: int, chunk: int, workers: int):
    """``fn(start, stop)`` for consecutive row chunks, results in chunk order (so the reductions
    over chunks, and hence the results, do not depend on ``workers``)."""
    if chunk < 1:
        raise ParameterError("chunk", f"must be at least 1 row (got {chunk})")
    spans = [(k, min(k + chunk, n_rows)) for k in range(0, n_rows, chunk)]
    if workers <= 1 or len(spans) < 2:
        return [fn(a, b) for a, b in spans]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(lambda span: fn(*span), spans))


def _row_and_column_lse(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row and column log-sum-exp of one chunk from one exponential: with ``e = exp(S - m_row)``
    the column sums are ``sum_i e_ij exp(m_i - M)`` (``M`` the chunk's largest row maximum), one
    matrix-vector product. Columns whose sum that way falls below :data:`_COLUMN_SUM_FLOOR`
    (every entry far below the chunk's maximum, where float32 would lose them) are summed
    directly."""
    work = np.empty_like(s)
    m = s.max(axis=1)
    np.subtract(s, m[:, None], out=work)
    np.exp(work, out=work)
    lse_row = m.astype(np.float64) + np.log(work.sum(axis=1, dtype=np.float64))
    top = float(m.max())
    weights = np.exp(m.astype(np.float64) - top)
    col_sum = weights.astype(np.float32) @ work
    with np.errstate(divide="ignore"):  # a zero sum is one of the columns recomputed below
        lse_col = top + np.log(col_sum.astype(np.float64))
    low = np.flatnonzero(~(col_sum >= _COLUMN_SUM_FLOOR))
    if len(low):
        lse_col[low] = _logsumexp(s[:, low], 0, np.empty((s.shape[0], len(low)), s.dtype))
    return lse_row, lse_col


def dual_softmax_lse(coarse: CoarseFeatures, chunk: int = DEFAULT_CHUNK,
                     workers: int = DEFAULT_WORKERS) -> tuple[np.ndarray, np.ndarray]:
    """Per-row and per-column log-sum-exp of the similarity, float64 (L0,) and (L1,), computed
    ``chunk`` rows at a time (columns accumulated with ``logaddexp``)."""
    def one(start, stop):
        return _row_and_column_lse(_similarity(coarse, start, stop))

    parts = _map_chunks(one, coarse.feat0.shape[0], chunk, workers)
    lse_col = np.full(coarse.feat1.shape[0], -np.inf, np.float64)
    for _, col in parts:
        np.logaddexp(lse_col, col, out=lse_col)
    return np.concatenate([row for row, _ in parts]), lse_col


def _log_conf(coarse: CoarseFeatures, start: int, stop: int, lse_row: np.ndarray, lse_col: np.ndarray,
              dtype=np.float32):
    # conf = softmax over image0 cells (lse_col) * softmax over image1 cells (lse_row) of one S;
    # the two log-softmax terms are formed separately, each <= 0, to keep the rounding at S's
    s = _similarity(coarse, start, stop, dtype)
    a = s - lse_row[start:stop, None].astype(dtype)
    np.subtract(s, lse_col[None, :].astype(dtype), out=s)
    np.add(s, a, out=s)
    return s


def coarse_confidence_rows(coarse: CoarseFeatures, rows=None, chunk: int = DEFAULT_CHUNK) -> np.ndarray:
    """Dual-softmax confidence (len(rows), L1), float64, for image0 cells ``rows`` (int array), or
    the full (L0, L1) matrix when ``rows`` is None (small grids only: that is L0 * L1 floats)."""
    lse_row, lse_col = dual_softmax_lse(coarse, chunk)
    if rows is None:
        rows = np.arange(coarse.feat0.shape[0])
    rows = np.asarray(rows, np.int64).reshape(-1)
    sub = CoarseFeatures(coarse.feat0[rows], coarse.feat1, coarse.temperature)
    # few rows: float64 costs nothing and reports the confidence to the accuracy of the lse
    return np.concatenate([np.exp(_log_conf(sub, k, k + chunk, lse_row[rows], lse_col, np.float64))
                           for k in range(0, len(rows), chunk)] or [np.zeros((0, len(lse_col)))])


def dual_softmax_best(coarse: CoarseFeatures, chunk: int = DEFAULT_CHUNK, workers: int = DEFAULT_WORKERS):
    """Row maxima of the dual-softmax confidence without the full matrix: ``(j_best (L0,) int64,
    row_max (L0,), col_max (L1,))``, the maxima as log confidence (float32). ``j_best`` is the first
    maximal column of each row, as ``torch.max``."""
    lse_row, lse_col = dual_softmax_lse(coarse, chunk, workers)

    def one(start, stop):
        lc = _log_conf(coarse, start, stop, lse_row, lse_col)
        j = lc.argmax(axis=1)
        return j, lc[np.arange(len(j)), j], lc.max(axis=0)

    parts = _map_chunks(one, coarse.feat0.shape[0], chunk, workers)
    col_max = np.full(coarse.feat1.shape[0], -np.inf, np.float32)
    for _, _, col in parts:
        np.maximum(col_max, col, out=col_max)
    return (np.concatenate([j for j, _, _ in parts]).astype(np.int64),
            np.concatenate([r for _, r, _ in parts]), col_max)
