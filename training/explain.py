"""``nacmosaic explain``: where the coarse transformer looks in image B for one point of image A.

The figure shows, for the coarse cell of A nearest the query point, the **cross-attention row of
every cross layer** of the coarse transformer (A attending to B, linear attention written as its
exact normalised kernel product, mean over heads: see :mod:`training.attention`), layer by layer,
and the **coarse confidence row** ``conf[i, :]`` (the dual softmax of the final coarse features,
which is what matching uses). Each attention panel gives its row's spread, ``exp(entropy)``: the
number of cells a uniform row of the same entropy would cover. The weights come from a torch
checkpoint (``checkpoint``) or, without one, from the exported model (``model_path``, default the
bundled one): its torch model is rebuilt from the ONNX graphs (:func:`training.onnx_import.model_from_onnx`, no BatchNorm calibration), and
its confidence row is checked against ONNX Runtime's on the same pair before anything is drawn.
Without torch (the app installs without it), or for an exported model whose manifest holds no
model config, only the ONNX confidence row is shown, and the figure and the log say so.

Coordinates: the query point is (x, y) in full-resolution pixels of A, (0, 0) the centre of the
top-left pixel; it is snapped to the nearest coarse cell (the ``COARSE_STRIDE`` px grid of the
working image). Heat maps are drawn over image B with each cell centred on its grid pixel.

This module imports torch only when it rebuilds or loads a model.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nacbase.atomic import check_output_path
from nacbase.errors import ModelError, ParameterError
from nacmosaic.match.dual_softmax import coarse_confidence_rows
from nacmosaic.match.files import read_raster
from nacmosaic.match.loftr_onnx import LoftrOnnxMatcher
from nacmosaic.match.loftr_prepare import PreparedPair, prepare_pair
from nacmosaic.match.options import DEFAULT_MAX_SIZE, LoftrOptions
from training.explain_figure import draw_explain

log = logging.getLogger(__name__)

#: coarse cell size in working pixels: the app's copy of ``training.model.COARSE_STRIDE``, read
#: here without importing torch
COARSE_STRIDE = LoftrOnnxMatcher.coarse_stride
#: largest |torch - ONNX| accepted between the rebuilt model's confidence row and ONNX Runtime's
#: (confidences are in [0, 1]; float32 features through the same float64 dual softmax agree to
#: 1e-5 or better with the bundled model, 3e-6 on the sample frames; a misread weight moves them by
#: far more)
CONF_TOLERANCE = 1e-4
#: packages whose absence leaves explain with the ONNX confidence row only
TORCH_PACKAGES = ("torch", "kornia", "onnx")


@dataclass
class ExplainRows:
    """What one explain draws: ``maps`` ``(title, (L1,) values)`` in panel order, ``primary`` the
    index of the map whose top locations are reported (the last cross layer, else the confidence),
    ``weights`` one line saying which weights gave them, ``conf_difference`` max |torch - ONNX| of
    the confidence row (None when not compared) and ``seconds_rebuild`` (None when not rebuilt)."""

    maps: list[tuple[str, np.ndarray]] = field(default_factory=list)
    primary: int = 0
    weights: str = ""
    conf_difference: float | None = None
    seconds_rebuild: float | None = None

    @property
    def has_attention(self) -> bool:
        """Whether attention rows came with the confidence row (only the confidence: no torch)."""
        return len(self.maps) > 1


def query_cell(pair: PreparedPair, scale: tuple[float, float], point: tuple[float, float]) -> tuple[int, int]:
    """``(col, row)`` of the coarse cell of working image0 nearest ``point`` (x, y full-resolution
    pixels, centre convention); ``scale`` is the raster's full-resolution / read-image factor."""
    x, y = point
    sx, sy = scale[0] * pair.scale0[0], scale[1] * pair.scale0[1]
    xw, yw = (x + 0.5) / sx - 0.5, (y + 0.5) / sy - 0.5
    col = int(np.clip(round(xw / COARSE_STRIDE), 0, pair.extent0[1] - 1))
    row = int(np.clip(round(yw / COARSE_STRIDE), 0, pair.extent0[0] - 1))
    return col, row


def effective_cells(weights: np.ndarray) -> float:
    """``exp(entropy)`` of a row of weights that sums to 1: the number of cells a uniform row of the
    same spread would cover (1 = all weight on one cell, L = uniform over L cells)."""
    w = np.asarray(weights, np.float64)
    w = w[w > 0]
    return float(np.exp(-(w * np.log(w)).sum()))


def torch_rows(model, pair: PreparedPair, query: int) -> ExplainRows:
    """Attention rows of every cross layer and the confidence row of torch ``model`` for image0
    cell ``query``; the confidence goes through the app's dual softmax, as the ONNX row does."""
    import torch

    from training.attention import attention_rows

    rows, coarse = attention_rows(model, torch.from_numpy(pair.tensor0), torch.from_numpy(pair.tensor1), query)
    out = ExplainRows()
    for k, (idx, row) in enumerate(rows):
        out.maps.append((f"cross-attention {k + 1}/{len(rows)} (coarse layer {idx}, A->B)\nmean of "
                         f"{model.loftr_coarse.layers[idx].nhead} heads, spread {effective_cells(row):.0f}/"
                         f"{row.size} cells", row))
    out.primary = len(rows) - 1
    out.maps.append(("coarse confidence row (dual softmax)", coarse_confidence_rows(coarse, [query])[0]))
    return out


def _onnx_rows(pair: PreparedPair, query: int, matcher: LoftrOnnxMatcher) -> ExplainRows:
    """Rows for an exported model: rebuilt in torch when torch is there and the manifest holds a
    config (its confidence row checked against ONNX Runtime's), else the ONNX confidence row only."""
    name = matcher.manifest.path.name
    onnx_conf = matcher.coarse_confidence(pair, query)
    reason = None if matcher.manifest.config else "its manifest holds no model config to rebuild"
    if reason is None:
        try:
            from training.attention import rebuild_from_onnx

            model, seconds = rebuild_from_onnx(matcher.manifest.path)  # the manifest the ONNX row came from
        except ImportError as err:
            package = (err.name or "").split(".")[0]
            if package not in TORCH_PACKAGES:
                raise
            reason = f"{package} is not installed (pip install -e '.[train]' for the attention)"
    if reason is not None:
        return ExplainRows([("coarse confidence row (dual softmax)", onnx_conf)],
                           weights=f"{name} (ONNX): confidence only, {reason}")
    rows = torch_rows(model, pair, query)
    diff = float(np.abs(rows.maps[-1][1] - onnx_conf).max())
    if diff > CONF_TOLERANCE:
        raise ModelError(f"{matcher.manifest.path}: the torch model rebuilt from its ONNX graphs gives a confidence "
                         f"row {diff:.2g} away from ONNX Runtime's (tolerance {CONF_TOLERANCE:g})")
    rows.conf_difference, rows.seconds_rebuild = diff, seconds
    rows.weights = (f"{name} ({matcher.manifest.name}) rebuilt in torch from its ONNX graphs in {seconds:.1f} s; "
                    f"torch confidence row = ONNX's to {diff:.1g}")
    return rows


def _checkpoint_rows(pair: PreparedPair, query: int, checkpoint) -> ExplainRows:
    """Rows of the torch checkpoint ``checkpoint``, as it is (no ONNX to compare with)."""
    from training.checkpoint import load_checkpoint

    model, _ = load_checkpoint(checkpoint)
    rows = torch_rows(model, pair, query)
    rows.weights = f"{Path(checkpoint).name} (torch checkpoint)"
    return rows


def explain(path0: str | os.PathLike, path1: str | os.PathLike, point: tuple[float, float],
            out: str | os.PathLike, checkpoint: str | os.PathLike | None = None, model_path=None,
            max_size: int = DEFAULT_MAX_SIZE, top: int = 50, overwrite: bool = False) -> dict:
    """Write the attention figure for ``point`` (x, y full-resolution pixels of ``path0``).

    With ``checkpoint`` (a torch checkpoint) its weights are explained; without, the exported model
    ``model_path`` (None: the bundled one) rebuilt in torch, or only its ONNX confidence row when
    torch is missing (see the module docstring). ``max_size`` defaults to ``nacmosaic match``'s, so
    the figure shows the working image that matching used. Returns the query cell (col, row), its
    working-image position, the top locations in ``path1`` (full-resolution (x, y) pixels) and
    values of the last cross layer's attention (else of the confidence), ``rows`` {title: (L1,)
    values over the padded grid}, ``grid``, ``weights`` (the line the figure shows),
    ``conf_difference`` and ``seconds_rebuild``."""
    out = check_output_path(out, [path0, path1], overwrite)
    if top < 1:
        raise ParameterError("top", f"must be at least 1 (got {top})")
    a = read_raster(path0, max_size=max_size)
    b = read_raster(path1, max_size=max_size)
    x, y = point
    h0, w0 = a.full_shape
    if not (-0.5 <= x < w0 - 0.5 and -0.5 <= y < h0 - 0.5):
        raise ParameterError("point", f"{x:g},{y:g} lies outside {Path(path0).name} ({w0}x{h0} pixels)")
    stride = COARSE_STRIDE
    matcher = None if checkpoint is not None else LoftrOnnxMatcher(model_path, LoftrOptions(max_size=max_size))
    pair = prepare_pair(a.data, b.data, a.mask, b.mask, max_size=max_size, stride=stride,
                        fixed_hw=None if matcher is None else matcher.fixed_hw)
    col, row = query_cell(pair, a.scale, point)
    query = row * pair.grid[1] + col
    rows = (_checkpoint_rows(pair, query, checkpoint) if matcher is None
            else _onnx_rows(pair, query, matcher))
    log.log(logging.INFO if rows.has_attention else logging.WARNING, "explain: weights %s", rows.weights)
    img0 = pair.tensor0[0, 0, : pair.extent0[0] * stride, : pair.extent0[1] * stride]
    img1 = pair.tensor1[0, 0, : pair.extent1[0] * stride, : pair.extent1[1] * stride]
    caption = f"{Path(path0).name} ({x:g}, {y:g}) -> {Path(path1).name}\nweights: {rows.weights}"
    draw_explain(out, img0, img1, (col * stride, row * stride), rows.maps, pair.grid, stride, pair.extent1, top,
                 caption)
    first = rows.maps[rows.primary][1].reshape(pair.grid)[: pair.extent1[0], : pair.extent1[1]]
    best = np.argsort(first.ravel())[::-1][:top]
    rr, cc = np.divmod(best, first.shape[1])
    bx, by = b.scale[0] * pair.scale1[0], b.scale[1] * pair.scale1[1]
    locations = np.stack([(cc * stride + 0.5) * bx - 0.5, (rr * stride + 0.5) * by - 0.5], axis=1)
    return {"query_cell": (col, row), "query_working_xy": (col * stride, row * stride),
            "top_locations": locations, "top_values": first.ravel()[best], "maps": [m[0] for m in rows.maps],
            "rows": dict(rows.maps), "grid": pair.grid, "weights": rows.weights,
            "conf_difference": rows.conf_difference, "seconds_rebuild": rows.seconds_rebuild}
