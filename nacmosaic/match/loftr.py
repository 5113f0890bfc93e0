"""LoFTR matcher on ONNX Runtime: the app's learned matcher, no torch needed.

The exported model is two graphs described by a manifest (:mod:`nacmosaic.models`):

- coarse: ``image0``, ``image1`` float32 (1, 1, H, W) in [0, 1] -> ``feat_c0`` (1, L0, C),
  ``feat_c1`` (1, L1, C), the matching features of the coarse cells (row-major, L = (H/8) * (W/8)),
  and the fine feature maps ``feat_f0``, ``feat_f1`` (1, Cf, H/2, W/2) (any further outputs are
  passed on to the fine graph by name). The manifest marks this with ``"coarse_output":
  "features"`` and records ``coarse_temperature`` T: the similarity is ``S = feat_c0 feat_c1^T / T``
  and ``conf = softmax(S, axis=0) * softmax(S, axis=1)`` (normalised over image0's cells times
  over image1's), exactly as the model's ``forward_coarse``;
- fine: the fine feature maps and the selected cell indices ``b_ids``, ``i_ids``, ``j_ids`` (M,) ->
  (M, 3): the expected sub-cell offset (dx, dy) in [-1, 1] half-window units and its std.

Between them, numpy computes the dual softmax in row chunks, never holding the L0 x L1 matrix
(peak memory O(chunk * L1)): ``log conf_ij = 2 S_ij - lse_row_i - lse_col_j`` with the log-sum-exp
of each row and column. It selects the coarse matches exactly as the model does: the first maximum of
each confidence row, kept when it exceeds the threshold, is also its column's maximum (mutual
nearest neighbour) and both cells lie at least ``border_rm`` cells inside their image.

Preparation: any dtype is stretched to 8 bits (:func:`~nacmosaic.match.base.to_uint8`), each
image is resized so its longest side is at most ``max_size`` with sides multiples of 8, and the
two are zero-padded (bottom, right) to one shape, since the graphs take equal shapes; padded and
masked cells never match (as in the model, they take part in the softmax and the mutual-nearest
test, and are dropped after it).

Coordinates: coarse cell (c, r) sits at ``coarse_stride * (c, r) + coarse_offset`` pixels of the
working image, (x, y) with (0, 0) the centre of the top-left pixel; the fine offset adds
``(dx, dy) * (fine_window // 2) * fine_stride`` pixels to the image1 point. With
``symmetric_fine`` the fine graph runs both ways (image1's cell placed in image0's window too) and
the two displacements are averaged, each weighted by its inverse variance
(:meth:`LoftrPipeline.fine_refine`). ``max_fine_std`` drops the matches whose fine heat map is
flatter than that std (half-window units; the larger of the two ways' with ``symmetric_fine``).
``grid_shifts`` 2 or 4 repeats the whole match with both images moved by half a coarse cell
(4 px: diagonally for 2; right, down and diagonally for 4) and pools the matches; at 4 the coarse
grid samples the ground every 4 px (:func:`shift_pair`). Points are mapped back to the
full-resolution input with :meth:`Matches.scaled`.
"""

from __future__ import annotations

import copy
import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from nacbase.errors import InputError, ModelError
from nacmosaic.match.base import Matches, register_matcher, to_uint8
from nacmosaic.models import ModelManifest, find_manifest, read_manifest

log = logging.getLogger(__name__)

#: manifest marker of a coarse graph that returns matching features (older exports returned the
#: full confidence matrix, which needs gigabytes at 1024 px and is no longer accepted)
COARSE_OUTPUT_FEATURES = "features"
#: rows of the similarity matrix held at once: 1024 x 16384 float32 cells is 64 MB per temporary
DEFAULT_CHUNK = 1024
#: chunks processed at once (numpy's elementwise exp runs on one core and releases the GIL); peak
#: memory of the dual softmax is about 3 * workers * chunk * L1 * 4 bytes
DEFAULT_WORKERS = max(1, min(2, os.cpu_count() or 1))
#: the ``max_fine_std`` of ``--max-fine-std`` / eval's ``+sharp`` (half-window units), chosen on the
#: seen ortho set and both perspective sets: with two-way refinement and the coherence filter it
#: raised RA-1 beyond 90 deg by 2-4 points for 4-7 % fewer matches; 0.8 gained 1-2 points more but
#: cost the seen set both of its cells on target (too few matches); 1.0 gained about half as much
DEFAULT_MAX_FINE_STD = 0.9
#: the ``max_fine_std`` of eval's ``+dense+sharp`` (``--grid-shifts 4``), chosen the same way from
#: 0.5-1.0 with four grid shifts: there the count no longer binds, and 0.65-0.7 put the most cells on
#: target (seen 11 of 15 against 10 at 0.9, persp-B 6 of 6 against 4); 0.7 keeps more matches
DENSE_MAX_FINE_STD = 0.7
#: the coarse-grid shifts of the dense variant (eval's ``+dense``, build's retry): a 4 px grid
DENSE_GRID_SHIFTS = 4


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
        raise InputError(f"chunk {chunk} must be at least 1 row")
    spans = [(k, min(k + chunk, n_rows)) for k in range(0, n_rows, chunk)]
    if workers <= 1 or len(spans) < 2:
        return [fn(a, b) for a, b in spans]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(lambda span: fn(*span), spans))


def dual_softmax_lse(coarse: CoarseFeatures, chunk: int = DEFAULT_CHUNK,
                     workers: int = DEFAULT_WORKERS) -> tuple[np.ndarray, np.ndarray]:
    """Per-row and per-column log-sum-exp of the similarity, float64 (L0,) and (L1,), computed
    ``chunk`` rows at a time (columns accumulated with ``logaddexp``)."""
    def one(start, stop):
        s = _similarity(coarse, start, stop)
        work = np.empty_like(s)
        return _logsumexp(s, 1, work), _logsumexp(s, 0, work)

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


def working_size(height: int, width: int, max_size: int, stride: int = 8) -> tuple[int, int]:
    """(height, width) of the working image: the longest side at most ``max_size`` pixels, both
    sides rounded down to a multiple of ``stride``, the aspect ratio kept otherwise.

    Raises :class:`InputError` when a side would be smaller than one stride.
    """
    if max_size < stride:
        raise InputError(f"--max-size {max_size} is smaller than the model's stride ({stride} px)")
    scale = min(1.0, max_size / max(height, width))
    h = int(np.floor(height * scale / stride)) * stride
    w = int(np.floor(width * scale / stride)) * stride
    if h < stride or w < stride:
        raise InputError(f"image of {width}x{height} pixels is smaller than the model's stride ({stride} px)")
    return h, w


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


def cell_centres(ids: np.ndarray, grid_width: int, stride: int, offset: float = 0.0) -> np.ndarray:
    """(x, y) pixel positions (pixel-centre origin) of row-major coarse cell indices, float64 (N, 2)."""
    ids = np.asarray(ids, np.int64)
    return np.stack([ids % grid_width, ids // grid_width], axis=1).astype(np.float64) * stride + offset


@dataclass(frozen=True)
class PreparedPair:
    """Two images at working size, padded to one common shape (the model takes equal shapes).

    ``tensor0``, ``tensor1``: float32 (1, 1, H, W) in [0, 1], zero-padded at the bottom and right.
    ``valid0``, ``valid1``: bool (H, W), False on padding and masked pixels. ``extent0``,
    ``extent1``: (rows, cols) of coarse cells covered by each image (border removal is measured from
    them). ``scale0``, ``scale1``: (sx, sy) = original / working size, for :meth:`Matches.scaled`.
    """

    tensor0: np.ndarray
    tensor1: np.ndarray
    valid0: np.ndarray
    valid1: np.ndarray
    extent0: tuple[int, int]
    extent1: tuple[int, int]
    scale0: tuple[float, float]
    scale1: tuple[float, float]
    grid: tuple[int, int]  # (rows, cols) of the padded coarse grid; cell indices are row-major over it


def _resize_one(image, mask, which: str, size_hw: tuple[int, int] | None, max_size: int, stride: int):
    img = np.asarray(image)
    if img.ndim != 2:
        raise InputError(f"{which}: expected a single-band 2-D image, got shape {img.shape}")
    h, w = img.shape
    if h < stride or w < stride:
        raise InputError(f"{which}: image of {w}x{h} pixels is smaller than the model's stride ({stride} px)")
    hw, ww = size_hw or working_size(h, w, max_size, stride)
    m = None
    if mask is not None:
        m = np.asarray(mask, bool)
        if m.shape != (h, w):
            raise InputError(f"{which}: mask shape {m.shape} differs from the image's {(h, w)}")
    img8 = to_uint8(img, m)
    valid = np.ones((hw, ww), bool) if m is None else m
    if (hw, ww) != (h, w):
        interp = cv2.INTER_AREA if hw * ww < h * w else cv2.INTER_LINEAR
        img8 = cv2.resize(img8, (ww, hw), interpolation=interp)
        if m is not None:
            valid = cv2.resize(m.astype(np.uint8), (ww, hw), interpolation=cv2.INTER_NEAREST).astype(bool)
    return img8, valid, (w / ww, h / hw)


def prepare_pair(image0, image1, mask0=None, mask1=None, max_size: int = 1024, stride: int = 8,
                 fixed_hw: tuple[int, int] | None = None) -> PreparedPair:
    """Normalise (any dtype -> [0, 1] via :func:`to_uint8`), resize to the working size and pad two
    single-band images to one shape. ``fixed_hw``: resize both to exactly this (H, W) instead (for
    graphs exported with static shapes)."""
    a, va, sa = _resize_one(image0, mask0, "image0", fixed_hw, max_size, stride)
    b, vb, sb = _resize_one(image1, mask1, "image1", fixed_hw, max_size, stride)
    h, w = max(a.shape[0], b.shape[0]), max(a.shape[1], b.shape[1])

    def pad(img8, valid):
        t = np.zeros((1, 1, h, w), np.float32)
        t[0, 0, : img8.shape[0], : img8.shape[1]] = img8.astype(np.float32) / 255.0
        v = np.zeros((h, w), bool)
        v[: valid.shape[0], : valid.shape[1]] = valid
        return t, v

    t0, v0 = pad(a, va)
    t1, v1 = pad(b, vb)
    ext0 = (a.shape[0] // stride, a.shape[1] // stride)
    ext1 = (b.shape[0] // stride, b.shape[1] // stride)
    return PreparedPair(t0, t1, v0, v1, ext0, ext1, sa, sb, (h // stride, w // stride))


class LoftrPipeline:
    """The model-independent part of LoFTR inference: prepare images, pick coarse matches in numpy,
    turn cells + fine offsets into pixels. Subclasses supply the two network stages:

    - ``_run_coarse(t0, t1) -> (CoarseFeatures, state)``;
    - ``_run_fine(state, i_ids, j_ids) -> (M, 3) ndarray`` of (dx, dy, std);
    - ``_swap_state(state) -> state`` with the roles of image0 and image1 exchanged.

    ``symmetric_fine`` (off by default; ``--two-way-fine``): refine every coarse match both ways
    and average the two displacements, weighting each by the inverse square of its predicted std
    (on the seen ortho and perspective sets 0.1-0.3 points of RA-1 above the plain mean; the two
    ways' std are alike, so 90 % of the weights lie between 0.37 and 0.63). One way, the fine stage
    places image0's cell centre ``c0`` in image1's window around ``c1``: displacement
    ``c1 + h e01 - c0`` (``h`` = half window in pixels, ``e01`` the offset). The other way it places
    ``c1`` in image0's window: displacement ``c1 - (c0 + h e10)``. Their weighted mean gives
    ``point1 = c1 + h (w01 e01 - w10 e10) / (w01 + w10)`` for ``point0 = c0``, with
    ``w = 1 / std**2`` (``(e01 - e10) / 2`` for equal std). The two estimates come
    from different windows, so their errors partly cancel; both displacements are taken as equal,
    which holds to ``|J - I| * |h e10| / 2`` px where the local Jacobian ``J`` of the image0 -> image1
    mapping departs from the identity (0.1 px for a 3 deg rotation and a 4 px offset). It lowers
    the random part of each match's error, not the illumination-dependent bias (the bias flips
    sign with the images' roles, so the mean keeps it); a mosaic averages thousands of matches per
    pair, so ``build`` gains nothing from it (measured on the samples) and refines one way.

    ``grid_shifts`` (1 by default; ``--grid-shifts``, eval's ``+dense`` = 4): match again with
    both images moved by half a coarse cell and pool the matches. One coarse cell gives at most one
    match, so the 8 px grid caps the count where little ground is lit in both images; the shifted
    grids sample the same ground between the cells (the network is not shift-invariant below its
    stride, so their matches are not copies: their points differ by 4 px and their errors are as
    good, RA-1 47.2 % against 46.4 % on the seen ortho set beyond 90 deg). Four shifts give about
    four times the matches for four times the time; the coherence filter's neighbour counts
    scale with them (:meth:`~nacmosaic.match.coherence.CoherenceConfig.for_density`).

    ``max_fine_std`` (None by default; ``--max-fine-std``): drop every match whose fine std (sum of
    the x and y std of the fine heat map, half-window units: 1.41 for a flat 5 x 5 window, about
    0.55 for a typical match; two-way, the larger of the two) exceeds it. A flat heat map means the
    fine stage could not place the point: above 0.9 lie 10 % of the matches but a third of those
    off by 5 px or more, and 2-3 % of those within 1 px (:data:`DEFAULT_MAX_FINE_STD`).
    """

    name = "loftr"
    coarse_stride = 8
    fine_stride = 2
    fine_window = 5
    coarse_offset = 0.0
    fixed_hw: tuple[int, int] | None = None  # set by graphs exported with static input shapes
    chunk = DEFAULT_CHUNK  # similarity rows held at once by the numpy dual softmax

    def __init__(self, max_size: int, threshold: float, border_rm: int, symmetric_fine: bool = False,
                 max_fine_std: float | None = None, grid_shifts: int = 1) -> None:
        self.max_size = int(max_size)
        self.grid_shifts = int(grid_shifts)
        if self.grid_shifts not in (1, 2, 4):
            raise InputError(f"--grid-shifts {grid_shifts} must be 1, 2 or 4")
        self.threshold = float(threshold)
        self.border_rm = int(border_rm)
        self.symmetric_fine = bool(symmetric_fine)
        self.max_fine_std = None if max_fine_std is None else float(max_fine_std)
        if self.max_fine_std is not None and not self.max_fine_std > 0:
            raise InputError(f"--max-fine-std {self.max_fine_std} must be positive (half-window units)")
        if self.max_size < self.coarse_stride:
            raise InputError(f"--max-size {self.max_size} is smaller than the model's stride ({self.coarse_stride} px)")
        if not 0.0 <= self.threshold < 1.0:
            raise InputError(f"--threshold {self.threshold} must lie in [0, 1)")

    def _run_coarse(self, t0: np.ndarray, t1: np.ndarray):  # pragma: no cover - abstract
        raise NotImplementedError

    def _run_fine(self, state, i_ids: np.ndarray, j_ids: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def dense_variant(self) -> "LoftrPipeline":
        """This matcher with the settings of eval's ``+dense+2way+sharp`` (``match --grid-shifts 4
        --two-way-fine --max-fine-std 0.7``): the coarse grid at 4 half-cell shifts, two-way
        refinement, matches with a flat fine heat map dropped. A shallow copy sharing the model."""
        other = copy.copy(self)
        other.grid_shifts, other.symmetric_fine, other.max_fine_std = DENSE_GRID_SHIFTS, True, DENSE_MAX_FINE_STD
        return other

    def _swap_state(self, state):  # pragma: no cover - abstract
        raise NotImplementedError

    def _fine_checked(self, state, i_ids: np.ndarray, j_ids: np.ndarray) -> np.ndarray:
        expec = np.asarray(self._run_fine(state, i_ids, j_ids), np.float64)
        if expec.ndim != 2 or expec.shape[0] != len(i_ids) or expec.shape[1] < 2:
            raise ModelError(f"fine stage returned shape {expec.shape} for {len(i_ids)} matches")
        return expec

    def fine_refine(self, state, i_ids: np.ndarray, j_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(offsets (M, 2), std (M,))``: the offset (dx, dy) of each match's image1 point from its
        cell ``c1`` and the fine stage's std, both in half-window units (multiply by
        ``(fine_window // 2) * fine_stride`` for pixels). One way: the fine expectation and its std;
        with ``symmetric_fine``: the inverse-variance mean of both ways and the larger std (see
        the class docstring)."""
        forward = self._fine_checked(state, i_ids, j_ids)
        std_f = self._fine_std(forward)
        if not self.symmetric_fine:
            return forward[:, :2], std_f
        backward = self._fine_checked(self._swap_state(state), j_ids, i_ids)
        std_b = self._fine_std(backward)
        # the std floor keeps a degenerate one-hot heat map (std 0) from taking all the weight
        w_f = 1.0 / np.maximum(std_f, 1e-3) ** 2
        w_b = 1.0 / np.maximum(std_b, 1e-3) ** 2
        offsets = (w_f[:, None] * forward[:, :2] - w_b[:, None] * backward[:, :2]) / (w_f + w_b)[:, None]
        return offsets, np.maximum(std_f, std_b)

    def _fine_std(self, expec: np.ndarray) -> np.ndarray:
        # a fine stage that reports no std (only dx, dy) counts as equally sure of every match,
        # which cannot honour a std limit
        if expec.shape[1] > 2:
            return expec[:, 2]
        if self.max_fine_std is not None:
            raise ModelError("this model's fine stage returns no std, so --max-fine-std cannot be applied")
        return np.ones(len(expec))

    def _cell_valid(self, valid: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
        stride, off = self.coarse_stride, self.coarse_offset
        rows = np.clip(np.round(np.arange(grid[0]) * stride + off).astype(int), 0, valid.shape[0] - 1)
        cols = np.clip(np.round(np.arange(grid[1]) * stride + off).astype(int), 0, valid.shape[1] - 1)
        return valid[np.ix_(rows, cols)].reshape(-1)

    def coarse_confidence(self, pair: PreparedPair, rows=None) -> np.ndarray:
        """Dual-softmax confidence of a prepared pair for image0 cells ``rows`` (int or int array,
        row-major over ``pair.grid``): (L,) for one int, (len(rows), L) for an array, the full
        (L, L) matrix for None (small grids only)."""
        coarse = self._run_coarse(pair.tensor0, pair.tensor1)[0]
        if rows is None:
            return coarse_confidence_rows(coarse, None, self.chunk)
        conf = coarse_confidence_rows(coarse, np.atleast_1d(rows), self.chunk)
        return conf[0] if np.ndim(rows) == 0 else conf

    def coarse_matches(self, pair: PreparedPair, coarse: CoarseFeatures):
        """(i_ids, j_ids, confidence) of the coarse matches of a prepared pair."""
        grid = pair.grid
        return select_matches_from_features(coarse, grid, grid, self.threshold, self.border_rm,
                                     self._cell_valid(pair.valid0, grid), self._cell_valid(pair.valid1, grid),
                                            extent0=pair.extent0, extent1=pair.extent1, chunk=self.chunk)

    def match(self, image0, image1, mask0=None, mask1=None) -> Matches:
        """Match two single-band images of any dtype; points in the inputs' full-resolution pixels,
        (x, y) with (0, 0) the centre of the top-left pixel."""
        t_start = time.perf_counter()
        pair = prepare_pair(image0, image1, mask0, mask1, self.max_size, self.coarse_stride, self.fixed_hw)
        parts = [self._match_prepared(shift_pair(pair, s, self.coarse_stride), s) for s in self._shifts()]
        info = {"coarse_matches": sum(p[3]["coarse_matches"] for p in parts),
                "working_shape": tuple(pair.tensor0.shape[2:])}
        if self.max_fine_std is not None:
            info["fine_std_dropped"] = sum(p[3].get("fine_std_dropped", 0) for p in parts)
        if len(parts) > 1:
            info["grid_shifts"] = len(parts)
        info.update(seconds=time.perf_counter() - t_start,
                    seconds_coarse=sum(p[3]["seconds_coarse"] for p in parts))
        matches = Matches(np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
                          np.concatenate([p[2] for p in parts]), info)
        return matches.scaled(pair.scale0, pair.scale1)

    def _shifts(self) -> list[tuple[int, int]]:
        half = self.coarse_stride // 2
        return [(0, 0), (half, half), (half, 0), (0, half)][: self.grid_shifts]

    def _match_prepared(self, pair: PreparedPair, shift: tuple[int, int]):
        """``(points0, points1, confidence, info)`` of one prepared pair whose images were cropped by
        ``shift`` = (sx, sy) pixels at the left and top (:func:`shift_pair`): points (x, y) in the
        unshifted working images' pixels."""
        t_start = time.perf_counter()
        coarse, state = self._run_coarse(pair.tensor0, pair.tensor1)
        info = {"seconds_coarse": time.perf_counter() - t_start}
        i_ids, j_ids, mconf = self.coarse_matches(pair, coarse)
        info["coarse_matches"] = int(len(i_ids))
        if len(i_ids) == 0:
            empty = np.zeros((0, 2))
            return empty, empty, np.zeros(0), info
        offsets, fine_std = self.fine_refine(state, i_ids, j_ids)
        wc = pair.grid[1]
        p0 = cell_centres(i_ids, wc, self.coarse_stride, self.coarse_offset)
        half = (self.fine_window // 2) * self.fine_stride
        p1 = cell_centres(j_ids, wc, self.coarse_stride, self.coarse_offset) + offsets * half
        keep = np.isfinite(p1).all(axis=1)
        xy = np.round(np.nan_to_num(p1)).astype(int)
        h, w = pair.valid1.shape
        inside = (xy[:, 0] >= 0) & (xy[:, 1] >= 0) & (xy[:, 0] < w) & (xy[:, 1] < h)
        ok = np.zeros(len(xy), bool)
        ok[inside] = pair.valid1[xy[inside, 1], xy[inside, 0]]
        keep &= ok
        if self.max_fine_std is not None:
            sharp = fine_std <= self.max_fine_std
            info["fine_std_dropped"] = int(np.count_nonzero(keep & ~sharp))
            keep &= sharp
        offset = np.asarray(shift, np.float64)
        return p0[keep] + offset, p1[keep] + offset, np.clip(mconf[keep], 0.0, 1.0), info


def shift_pair(pair: PreparedPair, shift: tuple[int, int], stride: int = 8) -> PreparedPair:
    """``pair`` with both images cropped by ``shift`` = (sx, sy) pixels at the left and top and
    zero-padded back to the same shape, so the coarse grid samples both sx px further right and sy
    px further down (a point (x, y) of the result is (x + sx, y + sy) of ``pair``'s images; the
    uncovered strip is padding, never matched). (0, 0) returns ``pair``."""
    sx, sy = shift
    if sx == 0 and sy == 0:
        return pair

    def crop(t, v):
        t2 = np.zeros_like(t)
        t2[..., : t.shape[2] - sy, : t.shape[3] - sx] = t[..., sy:, sx:]
        v2 = np.zeros_like(v)
        v2[: v.shape[0] - sy, : v.shape[1] - sx] = v[sy:, sx:]
        return t2, v2

    def extent(ext):
        # cells still wholly inside the image once the shifted-out pixels are gone
        return ((ext[0] * stride - sy) // stride, (ext[1] * stride - sx) // stride)

    t0, v0 = crop(pair.tensor0, pair.valid0)
    t1, v1 = crop(pair.tensor1, pair.valid1)
    return PreparedPair(t0, t1, v0, v1, extent(pair.extent0), extent(pair.extent1), pair.scale0, pair.scale1,
                        pair.grid)


class LoftrOnnxMatcher(LoftrPipeline):
    """LoFTR (coarse + fine ONNX graphs) on ONNX Runtime.

    ``model_path``: an exported model (manifest ``*.json``, one of its graphs, or its folder); None
    picks the bundled model. Every graph is sha256-verified against its manifest before loading.
    ``max_size``: longest working side in pixels (images are resized down, never up, to sides that are
    multiples of the coarse stride). ``threshold``: coarse confidence threshold, None = the manifest's.
    ``providers``: ONNX Runtime execution providers (default CPU).
    """

    def __init__(self, model_path: str | os.PathLike | None = None, max_size: int = 1024,
                 threshold: float | None = None, providers: list[str] | None = None,
                 border_rm: int | None = None, symmetric_fine: bool = False,
                 max_fine_std: float | None = None, grid_shifts: int = 1) -> None:
        import onnxruntime as ort

        self.manifest: ModelManifest = read_manifest(find_manifest(model_path))
        self.manifest.verify()
        m = self.manifest
        self.coarse_stride, self.fine_stride = m.coarse_stride, m.fine_stride
        self.fine_window, self.coarse_offset = m.fine_window, m.coarse_offset
        super().__init__(max_size, m.threshold if threshold is None else threshold,
                         m.border_rm if border_rm is None else border_rm, symmetric_fine, max_fine_std,
                         grid_shifts)
        providers = list(providers) if providers else ["CPUExecutionProvider"]
        self._coarse = self._session(ort, m.coarse, providers)
        self._fine = self._session(ort, m.fine, providers)
        self._coarse_in = [i.name for i in self._coarse.get_inputs()]
        self._coarse_out = [o.name for o in self._coarse.get_outputs()]
        self._fine_inputs = {i.name: i.type for i in self._fine.get_inputs()}
        if m.meta.get("coarse_output") != COARSE_OUTPUT_FEATURES:
            raise ModelError(f"{m.path}: model exported in the old format (coarse graph returns the full "
                             "confidence matrix); re-export it with `nacmosaic export CHECKPOINT -o STEM`")
        try:
            self.temperature = float(m.meta["coarse_temperature"])
        except (KeyError, TypeError, ValueError):
            raise ModelError(f"{m.path}: manifest lacks a numeric coarse_temperature") from None
        if not self.temperature > 0:
            raise ModelError(f"{m.path}: coarse_temperature {self.temperature} must be positive")
        if len(self._coarse_in) != 2 or len(self._coarse_out) < 4:
            raise ModelError(f"{m.coarse}: expected a coarse graph with 2 inputs and at least 4 outputs")
        # A graph exported with static shapes only runs at that size; resize both images to it.
        shape = self._coarse.get_inputs()[0].shape
        if len(shape) == 4 and all(isinstance(d, int) and d > 0 for d in shape[2:]):
            self.fixed_hw = (int(shape[2]), int(shape[3]))

    @staticmethod
    def _session(ort, path: Path, providers: list[str]):
        try:
            return ort.InferenceSession(str(path), providers=providers)
        except Exception as err:  # onnxruntime raises its own untyped errors for bad protobufs
            raise ModelError(f"{path}: not a loadable ONNX graph ({str(err).splitlines()[0][:160]})") from None

    def _run_coarse(self, t0, t1):
        outs = self._coarse.run(None, {self._coarse_in[0]: t0, self._coarse_in[1]: t1})
        state = dict(zip(self._coarse_out, outs))
        # Graphs that name their outputs differently still work by position.
        for k, canonical in enumerate(("feat_c0", "feat_c1", "feat_f0", "feat_f1")):
            if canonical not in state:
                state[canonical] = outs[k]
        f0, f1 = state.pop("feat_c0"), state.pop("feat_c1")
        if f0.ndim != 3 or f0.shape[0] != 1 or f1.ndim != 3 or f1.shape[0] != 1 or f0.shape[2] != f1.shape[2]:
            raise ModelError(f"{self.manifest.coarse}: coarse graph returned features of shapes {f0.shape}, {f1.shape}")
        coarse = CoarseFeatures(np.ascontiguousarray(f0[0], np.float32), np.ascontiguousarray(f1[0], np.float32),
                                self.temperature)
        return coarse, state

    def _run_fine(self, state, i_ids, j_ids):
        ids = {"b_ids": np.zeros_like(i_ids), "i_ids": i_ids, "j_ids": j_ids}
        feeds = {}
        for name, type_str in self._fine_inputs.items():
            if name in ids:
                feeds[name] = ids[name].astype(np.int32 if "int32" in type_str else np.int64)
            elif name in state:
                feeds[name] = state[name]
            else:
                raise ModelError(f"{self.manifest.fine}: fine graph input {name!r} is not produced by the coarse graph")
        return self._fine.run(None, feeds)[0]

    def _swap_state(self, state):
        # the fine graph's per-image inputs come in pairs named ...0 / ...1 (feat_f0, feat_f1)
        swapped = dict(state)
        for name in state:
            if name.endswith("0") and name[:-1] + "1" in state:
                swapped[name], swapped[name[:-1] + "1"] = state[name[:-1] + "1"], state[name]
        return swapped


@register_matcher("loftr")
def _make_loftr(**options) -> LoftrOnnxMatcher:
    allowed = ("model_path", "max_size", "threshold", "providers", "border_rm", "symmetric_fine", "max_fine_std",
               "grid_shifts")
    return LoftrOnnxMatcher(**{k: v for k, v in options.items() if k in allowed and v is not None})
