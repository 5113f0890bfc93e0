"""LoFTR matcher on ONNX Runtime: the app's learned matcher, no torch needed.

The exported model is two graphs described by a manifest (:mod:`nacmosaic.models`):

- coarse: ``image0``, ``image1`` float32 (1, 1, H, W) in [0, 1] -> ``conf`` (1, L0, L1), the
  dual-softmax confidence between the coarse cells (row-major, L = (H/8) * (W/8)), and the fine
  feature maps ``feat_f0``, ``feat_f1`` (1, Cf, H/2, W/2) (any further outputs are passed on to the
  fine graph by name);
- fine: the fine feature maps and the selected cell indices ``b_ids``, ``i_ids``, ``j_ids`` (M,) ->
  (M, 3): the expected sub-cell offset (dx, dy) in [-1, 1] half-window units and its std.

Between them, numpy selects the coarse matches exactly as the model does: the first maximum of
each confidence row, kept when it exceeds the threshold, is also its column's maximum (mutual
nearest neighbour) and both cells lie at least ``border_rm`` cells inside their image.

Preparation: any dtype is stretched to 8 bits (:func:`~nacmosaic.match.base.to_uint8`), each
image is resized so its longest side is at most ``max_size`` with sides multiples of 8, and the
two are zero-padded (bottom, right) to one shape, since the graphs take equal shapes; padded and
masked cells never match.

Coordinates: coarse cell (c, r) sits at ``coarse_stride * (c, r) + coarse_offset`` pixels of the
working image, (x, y) with (0, 0) the centre of the top-left pixel; the fine offset adds
``(dx, dy) * (fine_window // 2) * fine_stride`` pixels to the image1 point. Points are mapped back to
the full-resolution input with :meth:`Matches.scaled`.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from nacmosaic.errors import InputError, ModelError
from nacmosaic.match.base import Matches, register_matcher, to_uint8
from nacmosaic.models import ModelManifest, find_manifest, read_manifest

log = logging.getLogger(__name__)

_CONF_NAMES = ("conf", "conf_matrix", "confidence")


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
    col_max = conf.max(axis=0)
    keep = (row_max > max(float(threshold), 0.0)) & (col_max[j_best] == row_max)
    keep &= _off_border(grid0, border_rm, extent0)
    keep &= _off_border(grid1, border_rm, extent1)[j_best]
    if valid0 is not None:
        keep &= np.asarray(valid0, bool).reshape(-1)
    if valid1 is not None:
        keep &= np.asarray(valid1, bool).reshape(-1)[j_best]
    i_ids = np.nonzero(keep)[0].astype(np.int64)
    return i_ids, j_best[i_ids].astype(np.int64), row_max[i_ids]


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

    - ``_run_coarse(t0, t1) -> (conf (L, L) ndarray, state)``;
    - ``_run_fine(state, i_ids, j_ids) -> (M, 3) ndarray`` of (dx, dy, std).
    """

    name = "loftr"
    coarse_stride = 8
    fine_stride = 2
    fine_window = 5
    coarse_offset = 0.0
    fixed_hw: tuple[int, int] | None = None  # set by graphs exported with static input shapes

    def __init__(self, max_size: int, threshold: float, border_rm: int) -> None:
        self.max_size = int(max_size)
        self.threshold = float(threshold)
        self.border_rm = int(border_rm)
        if self.max_size < self.coarse_stride:
            raise InputError(f"--max-size {self.max_size} is smaller than the model's stride ({self.coarse_stride} px)")
        if not 0.0 <= self.threshold < 1.0:
            raise InputError(f"--threshold {self.threshold} must lie in [0, 1)")

    def _run_coarse(self, t0: np.ndarray, t1: np.ndarray):  # pragma: no cover - abstract
        raise NotImplementedError

    def _run_fine(self, state, i_ids: np.ndarray, j_ids: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def _cell_valid(self, valid: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
        stride, off = self.coarse_stride, self.coarse_offset
        rows = np.clip(np.round(np.arange(grid[0]) * stride + off).astype(int), 0, valid.shape[0] - 1)
        cols = np.clip(np.round(np.arange(grid[1]) * stride + off).astype(int), 0, valid.shape[1] - 1)
        return valid[np.ix_(rows, cols)].reshape(-1)

    def coarse_confidence(self, pair: PreparedPair) -> np.ndarray:
        """(L, L) dual-softmax confidence of a prepared pair (rows: image0 cells, row-major over
        ``pair.grid``)."""
        return self._run_coarse(pair.tensor0, pair.tensor1)[0]

    def coarse_matches(self, pair: PreparedPair, conf: np.ndarray):
        """(i_ids, j_ids, confidence) of the coarse matches of a prepared pair."""
        grid = pair.grid
        return select_coarse_matches(conf, grid, grid, self.threshold, self.border_rm,
                                     self._cell_valid(pair.valid0, grid), self._cell_valid(pair.valid1, grid),
                                     extent0=pair.extent0, extent1=pair.extent1)

    def match(self, image0, image1, mask0=None, mask1=None) -> Matches:
        """Match two single-band images of any dtype; points in the inputs' full-resolution pixels,
        (x, y) with (0, 0) the centre of the top-left pixel."""
        t_start = time.perf_counter()
        pair = prepare_pair(image0, image1, mask0, mask1, self.max_size, self.coarse_stride, self.fixed_hw)
        conf, state = self._run_coarse(pair.tensor0, pair.tensor1)
        t_coarse = time.perf_counter()
        i_ids, j_ids, mconf = self.coarse_matches(pair, conf)
        info = {"coarse_matches": int(len(i_ids)), "working_shape": tuple(pair.tensor0.shape[2:])}
        if len(i_ids) == 0:
            info.update(seconds=time.perf_counter() - t_start, seconds_coarse=t_coarse - t_start)
            return Matches.empty(**info)
        expec = np.asarray(self._run_fine(state, i_ids, j_ids), np.float64)
        if expec.ndim != 2 or expec.shape[0] != len(i_ids) or expec.shape[1] < 2:
            raise ModelError(f"fine stage returned shape {expec.shape} for {len(i_ids)} matches")
        wc = pair.grid[1]
        p0 = cell_centres(i_ids, wc, self.coarse_stride, self.coarse_offset)
        half = (self.fine_window // 2) * self.fine_stride
        p1 = cell_centres(j_ids, wc, self.coarse_stride, self.coarse_offset) + expec[:, :2] * half
        keep = np.isfinite(p1).all(axis=1)
        xy = np.round(np.nan_to_num(p1)).astype(int)
        h, w = pair.valid1.shape
        inside = (xy[:, 0] >= 0) & (xy[:, 1] >= 0) & (xy[:, 0] < w) & (xy[:, 1] < h)
        ok = np.zeros(len(xy), bool)
        ok[inside] = pair.valid1[xy[inside, 1], xy[inside, 0]]
        keep &= ok
        info.update(seconds=time.perf_counter() - t_start, seconds_coarse=t_coarse - t_start)
        matches = Matches(p0[keep], p1[keep], np.clip(mconf[keep], 0.0, 1.0), info)
        return matches.scaled(pair.scale0, pair.scale1)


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
                 border_rm: int | None = None) -> None:
        import onnxruntime as ort

        self.manifest: ModelManifest = read_manifest(find_manifest(model_path))
        self.manifest.verify()
        m = self.manifest
        self.coarse_stride, self.fine_stride = m.coarse_stride, m.fine_stride
        self.fine_window, self.coarse_offset = m.fine_window, m.coarse_offset
        super().__init__(max_size, m.threshold if threshold is None else threshold,
                         m.border_rm if border_rm is None else border_rm)
        providers = list(providers) if providers else ["CPUExecutionProvider"]
        self._coarse = self._session(ort, m.coarse, providers)
        self._fine = self._session(ort, m.fine, providers)
        self._coarse_in = [i.name for i in self._coarse.get_inputs()]
        self._coarse_out = [o.name for o in self._coarse.get_outputs()]
        self._fine_inputs = {i.name: i.type for i in self._fine.get_inputs()}
        if len(self._coarse_in) != 2 or len(self._coarse_out) < 3:
            raise ModelError(f"{m.coarse}: expected a coarse graph with 2 inputs and at least 3 outputs")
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
        conf_name = next((n for n in _CONF_NAMES if n in state), self._coarse_out[0])
        # Graphs that name their fine maps differently still feed the fine graph by position.
        for k, canonical in enumerate(("feat_f0", "feat_f1")):
            if canonical not in state:
                state[canonical] = outs[k + 1]
        conf = state[conf_name]
        if conf.ndim != 3 or conf.shape[0] != 1:
            raise ModelError(f"{self.manifest.coarse}: coarse graph returned confidence of shape {conf.shape}")
        return conf[0], state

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


@register_matcher("loftr")
def _make_loftr(**options) -> LoftrOnnxMatcher:
    allowed = ("model_path", "max_size", "threshold", "providers", "border_rm")
    return LoftrOnnxMatcher(**{k: v for k, v in options.items() if k in allowed and v is not None})
