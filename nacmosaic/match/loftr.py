"""The model-independent LoFTR pipeline: prepare the images, pick the coarse matches in numpy, refine
them with the fine stage and turn cells plus fine offsets into pixels. The network stages come from
a back end (:mod:`nacmosaic.match.loftr_onnx` on ONNX Runtime; the torch adapter in training).

The two stages: coarse: two (1, 1, H, W) float32 images in [0, 1] -> the coarse cells' matching
features (:class:`~nacmosaic.match.dual_softmax.CoarseFeatures`) and the fine feature maps; fine:
the fine maps and the selected cell indices ``b_ids``, ``i_ids``, ``j_ids`` (M,) -> (M, 3): the
expected sub-cell offset (dx, dy) in [-1, 1] half-window units and its std. Between them numpy
computes the dual softmax (:mod:`~nacmosaic.match.dual_softmax`) and selects the coarse matches
(:mod:`~nacmosaic.match.coarse_selection`); padded and masked cells take part in the softmax and
the mutual-nearest test and are dropped after it, as in the model.

Coordinates: coarse cell (c, r) sits at ``coarse_stride * (c, r) + coarse_offset`` pixels of the
working image, (x, y) with (0, 0) the centre of the top-left pixel; the fine offset adds
``(dx, dy) * (fine_window // 2) * fine_stride`` pixels to the image1 point. Points are mapped back
to the full-resolution input with :meth:`~nacmosaic.match.base.Matches.scaled`.
"""

from __future__ import annotations

import copy
import time
from dataclasses import replace

import numpy as np

from nacbase.errors import ModelError, ParameterError
from nacmosaic.match.base import Matches, MatcherBase
from nacmosaic.match.coarse_selection import cell_centres, select_matches_from_features, spread_by_confidence
from nacmosaic.match.dual_softmax import DEFAULT_CHUNK, CoarseFeatures, coarse_confidence_rows
from nacmosaic.match.loftr_prepare import PreparedPair, prepare_pair, shift_pair
from nacmosaic.match.options import LoftrOptions

#: floor of the fine std in the two-way weights: keeps a degenerate one-hot heat map (std 0) from
#: taking all the weight
FINE_STD_FLOOR = 1e-3


class LoftrPipeline(MatcherBase):
    """The model-independent part of LoFTR inference: prepare images, pick coarse matches in numpy,
    turn cells + fine offsets into pixels. Subclasses supply the two network stages:

    - ``_run_coarse(t0, t1) -> (CoarseFeatures, state)``;
    - ``_run_fine(state, i_ids, j_ids) -> (M, 3) ndarray`` of (dx, dy, std);
    - ``_swap_state(state) -> state`` with the roles of image0 and image1 exchanged.

    The settings are a :class:`~nacmosaic.match.options.LoftrOptions` (``options``, with the
    threshold and border resolved against the model); :meth:`with_options` gives the same model
    with others, :meth:`dense_variant` the dense recipe.

    ``two_way_fine`` (off by default; ``--two-way-fine``): refine every coarse match both ways
    and average the two displacements, weighting each by the inverse square of its predicted std.
    One way, the fine stage places image0's cell centre ``c0`` in image1's window around ``c1``: displacement
    ``c1 + h e01 - c0`` (``h`` = half window in pixels, ``e01`` the offset). The other way it places
    ``c1`` in image0's window: displacement ``c1 - (c0 + h e10)``. Their weighted mean gives
    ``point1 = c1 + h (w01 e01 - w10 e10) / (w01 + w10)`` for ``point0 = c0``, with
    ``w = 1 / std**2`` (``(e01 - e10) / 2`` for equal std). The two estimates come
    from different windows, so their errors partly cancel; both displacements are taken as equal,
    which holds to ``|J - I| * |h e10| / 2`` px where the local Jacobian ``J`` of the image0 -> image1
    mapping departs from the identity (0.1 px for a 3 deg rotation and a 4 px offset). It lowers
    the random part of each match's error, not the illumination-dependent bias (the bias flips
    sign with the images' roles, so the mean keeps it); ``build`` refines one way, since a mosaic
    averages many matches per pair.

    ``grid_shifts`` (1 by default; ``--grid-shifts``, eval's ``+dense`` = 4): match again with
    both images moved by half a coarse cell and pool the matches. One coarse cell gives at most one
    match, so the 8 px grid caps the count where little ground is lit in both images; the shifted
    grids sample the same ground between the cells (the network is not shift-invariant below its
    stride, so their matches are not copies: their points differ by half a cell). Four shifts give
    about four times the matches for four times the time; the coherence filter's neighbour counts
    scale with them (:meth:`~nacmosaic.match.coherence.CoherenceConfig.for_density`).

    ``max_fine_std`` (None by default; ``--max-fine-std``): drop every match whose fine std (sum of
    the x and y std of the fine heat map, half-window units: 1.41 for a flat 5 x 5 window;
    two-way, the larger of the two) exceeds it. A flat heat map means the fine stage could not
    place the point (:data:`~nacmosaic.match.options.DEFAULT_MAX_FINE_STD`).
    """

    name = "loftr"
    coarse_stride = 8
    fine_stride = 2
    fine_window = 5
    coarse_offset = 0.0
    fixed_hw: tuple[int, int] | None = None  # set by graphs exported with static input shapes
    refiner = None  # a PatchRefiner when the model has a full-resolution refinement stage
    chunk = DEFAULT_CHUNK  # similarity rows held at once by the numpy dual softmax

    def __init__(self, options: LoftrOptions, model_threshold: float, model_border_rm: int) -> None:
        """``options``: the matching settings; ``model_threshold`` / ``model_border_rm``: the model's
        own, taken where ``options`` leaves them None."""
        self.model_threshold, self.model_border_rm = float(model_threshold), int(model_border_rm)
        self.options = self._resolved(options)

    def _resolved(self, options: LoftrOptions) -> LoftrOptions:
        if options.max_size < self.coarse_stride:
            raise ParameterError("max_size", f"{options.max_size} is smaller than the model's stride "
                                 f"({self.coarse_stride} px)")
        return replace(options, threshold=self.model_threshold if options.threshold is None else options.threshold,
                       border_rm=self.model_border_rm if options.border_rm is None else options.border_rm)

    @property
    def grid_shifts(self) -> int:
        """The coarse-grid shifts pooled (:class:`~nacmosaic.match.base.Matcher`)."""
        return self.options.grid_shifts

    def with_options(self, options: LoftrOptions) -> "LoftrPipeline":
        """This matcher with other settings (None threshold / border: the model's): a shallow copy
        sharing the model."""
        other = copy.copy(self)
        other.options = self._resolved(options)
        return other

    def dense_variant(self) -> "LoftrPipeline | None":
        """This matcher with the dense recipe (:meth:`LoftrOptions.dense_variant
        <nacmosaic.match.options.LoftrOptions.dense_variant>`: eval's ``+dense+2way+sharp``), or None
        when it already matches on shifted grids. A shallow copy sharing the model."""
        if self.options.grid_shifts > 1:
            return None
        return self.with_options(self.options.dense_variant())

    def capped(self, max_matches: int) -> "LoftrPipeline":
        """This matcher refining at most ``max_matches`` coarse matches a call (``max_matches``
        of :class:`~nacmosaic.match.options.LoftrOptions`): a shallow copy sharing the model."""
        return self.with_options(replace(self.options, max_matches=max_matches))

    def _run_coarse(self, t0: np.ndarray, t1: np.ndarray):  # pragma: no cover - abstract
        raise NotImplementedError

    def _run_fine(self, state, i_ids: np.ndarray, j_ids: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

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
        with ``two_way_fine``: the inverse-variance mean of both ways and the larger std (see
        the class docstring)."""
        forward = self._fine_checked(state, i_ids, j_ids)
        std_f = self._fine_std(forward)
        if not self.options.two_way_fine:
            return forward[:, :2], std_f
        backward = self._fine_checked(self._swap_state(state), j_ids, i_ids)
        std_b = self._fine_std(backward)
        w_f = 1.0 / np.maximum(std_f, FINE_STD_FLOOR) ** 2
        w_b = 1.0 / np.maximum(std_b, FINE_STD_FLOOR) ** 2
        offsets = (w_f[:, None] * forward[:, :2] - w_b[:, None] * backward[:, :2]) / (w_f + w_b)[:, None]
        return offsets, np.maximum(std_f, std_b)

    def _fine_std(self, expec: np.ndarray) -> np.ndarray:
        # a fine stage that reports no std (only dx, dy) counts as equally sure of every match,
        # which cannot honour a std limit
        if expec.shape[1] > 2:
            return expec[:, 2]
        if self.options.max_fine_std is not None:
            raise ModelError("this model's fine stage returns no std, so a max_fine_std limit cannot be applied")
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
        return select_matches_from_features(coarse, grid, grid, self.options.threshold, self.options.border_rm,
                                     self._cell_valid(pair.valid0, grid), self._cell_valid(pair.valid1, grid),
                                            extent0=pair.extent0, extent1=pair.extent1, chunk=self.chunk)

    def match(self, image0, image1, mask0=None, mask1=None) -> Matches:
        """Match two single-band images of any dtype; points in the inputs' full-resolution pixels,
        (x, y) with (0, 0) the centre of the top-left pixel."""
        t_start = time.perf_counter()
        pair = prepare_pair(image0, image1, mask0, mask1, self.options.max_size, self.coarse_stride, self.fixed_hw)
        parts = [self._match_prepared(shift_pair(pair, s, self.coarse_stride), s) for s in self._shifts()]
        info = {"coarse_matches": sum(p[3]["coarse_matches"] for p in parts),
                "working_shape": tuple(pair.tensor0.shape[2:])}
        if self.options.max_fine_std is not None:
            info["fine_std_dropped"] = sum(p[3].get("fine_std_dropped", 0) for p in parts)
        refined = [p[3]["refined"] for p in parts if "refined" in p[3]]  # a grid without matches has none
        if refined:
            info["refined"] = sum(refined)
        if len(parts) > 1:
            info["grid_shifts"] = len(parts)
        info.update(seconds=time.perf_counter() - t_start,
                    seconds_coarse=sum(p[3]["seconds_coarse"] for p in parts))
        matches = Matches(np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
                          np.concatenate([p[2] for p in parts]), info)
        return matches.scaled(pair.scale0, pair.scale1)

    def _shifts(self) -> list[tuple[int, int]]:
        half = self.coarse_stride // 2
        return [(0, 0), (half, half), (half, 0), (0, half)][: self.options.grid_shifts]

    def _match_prepared(self, pair: PreparedPair, shift: tuple[int, int]):
        """``(points0, points1, confidence, info)`` of one prepared pair whose images were cropped by
        ``shift`` = (sx, sy) pixels at the left and top (:func:`shift_pair`): points (x, y) in the
        unshifted working images' pixels."""
        t_start = time.perf_counter()
        coarse, state = self._run_coarse(pair.tensor0, pair.tensor1)
        info = {"seconds_coarse": time.perf_counter() - t_start}
        i_ids, j_ids, mconf = self.coarse_matches(pair, coarse)
        info["coarse_matches"] = int(len(i_ids))
        if self.options.max_matches is not None:
            per_grid = -(-self.options.max_matches // self.options.grid_shifts)
            pick = spread_by_confidence(i_ids, mconf, pair.grid, per_grid)
            i_ids, j_ids, mconf = i_ids[pick], j_ids[pick], mconf[pick]
        if len(i_ids) == 0:
            empty = np.zeros((0, 2))
            return empty, empty, np.zeros(0), info
        offsets, fine_std = self.fine_refine(state, i_ids, j_ids)
        wc = pair.grid[1]
        p0 = cell_centres(i_ids, wc, self.coarse_stride, self.coarse_offset)
        half = (self.fine_window // 2) * self.fine_stride
        p1 = cell_centres(j_ids, wc, self.coarse_stride, self.coarse_offset) + offsets * half
        if self.refiner is not None and self.options.refine:
            refined = self.refiner.refine(pair.tensor0[0, 0], pair.tensor1[0, 0], p0, p1)
            p1 = refined.points1
            info["refined"] = int(np.count_nonzero(refined.accepted))
        keep = np.isfinite(p1).all(axis=1)
        xy = np.round(np.nan_to_num(p1)).astype(int)
        h, w = pair.valid1.shape
        inside = (xy[:, 0] >= 0) & (xy[:, 1] >= 0) & (xy[:, 0] < w) & (xy[:, 1] < h)
        ok = np.zeros(len(xy), bool)
        ok[inside] = pair.valid1[xy[inside, 1], xy[inside, 0]]
        keep &= ok
        if self.options.max_fine_std is not None:
            sharp = fine_std <= self.options.max_fine_std
            info["fine_std_dropped"] = int(np.count_nonzero(keep & ~sharp))
            keep &= sharp
        offset = np.asarray(shift, np.float64)
        return p0[keep] + offset, p1[keep] + offset, np.clip(mconf[keep], 0.0, 1.0), info
