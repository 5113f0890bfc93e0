"""``nacmosaic explain``: where the coarse transformer looks in image B for one point of image A.

kornia's LoFTR uses *linear* attention, which never forms an attention matrix. Its exact
equivalent is the normalised kernel product: with ``phi(x) = elu(x) + 1``, query ``q_i`` (from A)
and keys ``k_j`` (from B) of one head, the weight of location j is
``phi(q_i) . phi(k_j) / sum_j' phi(q_i) . phi(k_j')`` (linear attention is exactly this weighted
mean of the values). :func:`linear_attention_row` computes it for the **last cross-attention layer**
of the coarse transformer (A attending to B), averaged over heads. The figure also shows the
**coarse confidence row** ``conf[i, :]`` (the dual-softmax of the final coarse features, which is
what matching uses). Without a torch checkpoint only the confidence row is available (from the
ONNX model), and the figure says so.

Coordinates: the query point is (x, y) in full-resolution pixels of A, (0, 0) the centre of the
top-left pixel; it is snapped to the nearest coarse cell (the ``COARSE_STRIDE`` px grid of the
working image). Heat maps are drawn over image B with each cell centred on its grid pixel.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from nacbase.atomic import atomic_output, check_output_path
from nacbase.errors import InputError, ParameterError
from nacmosaic.match.files import read_raster
from nacmosaic.match.loftr_prepare import PreparedPair, prepare_pair
from nacmosaic.match.options import DEFAULT_MAX_SIZE
from training.model import COARSE_STRIDE

#: resolution of the figure (dots per inch), as the eval report's figures
FIGURE_DPI = 110

#: gamma of the heat maps' colour scale: a confident row is one hot cell among thousands near zero,
#: and a square-root scale keeps its neighbourhood visible (the colour bar still reads in the
#: map's own units)
HEAT_GAMMA = 0.5


def last_cross_layer(model) -> int:
    """Index of the last ``cross`` layer of the coarse transformer."""
    names = list(model.loftr_coarse.layer_names)
    if "cross" not in names:
        raise InputError("model has no cross-attention layer to explain")
    return len(names) - 1 - names[::-1].index("cross")


@torch.no_grad()
def linear_attention_row(model, t0: torch.Tensor, t1: torch.Tensor, query: int) -> tuple[np.ndarray, np.ndarray]:
    """``(attention (L,), conf (L,))`` for coarse cell ``query`` of image0 over the cells of image1.

    ``attention``: the normalised linear-attention kernel products of the last cross layer, mean over
    heads (sums to 1). ``conf``: the model's dual-softmax confidence row.
    """
    idx = last_cross_layer(model)
    layer = model.loftr_coarse.layers[idx]
    captured = []

    def grab(_module, args):
        if not captured:  # first call of the cross step: x = image0 tokens, source = image1 tokens
            captured.append((args[0].detach(), args[1].detach()))

    handle = layer.register_forward_pre_hook(grab)
    try:
        conf, _, _ = model.forward_coarse(t0, t1)
    finally:
        handle.remove()
    x, source = captured[0]
    attention = linear_attention_weights(layer, x, source, query).mean(dim=1)
    return attention.float().cpu().numpy(), conf[0, query].float().cpu().numpy()


def linear_attention_weights(layer, x: torch.Tensor, source: torch.Tensor, query: int) -> torch.Tensor:
    """(S, H) weights of every source token for token ``query`` of ``x`` (batch 0), per head, in one
    kornia ``LoFTREncoderLayer``: the message of head h is exactly ``sum_j w[j, h] * v_j``."""
    h, d = layer.nhead, layer.dim
    q = torch.nn.functional.elu(layer.q_proj(x[:1, query:query + 1]).unflatten(-1, (h, d))) + 1   # (1, 1, H, D)
    k = torch.nn.functional.elu(layer.k_proj(source[:1]).unflatten(-1, (h, d))) + 1                # (1, S, H, D)
    kernel = torch.einsum("nlhd,nshd->nsh", q, k)[0]                                                # (S, H)
    return kernel / kernel.sum(dim=0, keepdim=True)


def _draw(out: Path, image0: np.ndarray, image1: np.ndarray, query_xy, maps: list[tuple[str, np.ndarray]],
          grid: tuple[int, int], stride: int, extent1: tuple[int, int], top: int, caption: str) -> None:
    """Write the PNG ``out``: working image A with the query point (x, y working px), then one panel
    per map (``(title, (L,) values)`` over the ``grid`` of B's cells, cut to ``extent1`` rows and
    columns) over working image B, its ``top`` strongest cells circled and the strongest starred."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import PowerNorm

    fig, axes = plt.subplots(1, 1 + len(maps), figsize=(5.2 * (1 + len(maps)), 4.6))
    axes[0].imshow(image0, cmap="gray")
    axes[0].scatter([query_xy[0]], [query_xy[1]], s=120, marker="+", c="red", linewidths=2)
    axes[0].set_title("A: query point", fontsize=9)
    h1, w1 = image1.shape
    for ax, (title, values) in zip(axes[1:], maps):
        heat = values.reshape(grid)[: extent1[0], : extent1[1]]
        ax.imshow(image1, cmap="gray")
        # a cell centred on pixel stride*c covers [stride*c - stride/2, stride*c + stride/2]
        ext = (-stride / 2, heat.shape[1] * stride - stride / 2, heat.shape[0] * stride - stride / 2, -stride / 2)
        finite = heat[np.isfinite(heat)]
        vmax = float(finite.max()) if finite.size and finite.max() > 0 else 1.0
        im = ax.imshow(heat, cmap="jet", alpha=0.5, extent=ext, interpolation="nearest",
                       norm=PowerNorm(HEAT_GAMMA, vmin=0.0, vmax=vmax))
        flat = np.where(np.isfinite(heat), heat, -np.inf).ravel()
        best = np.argsort(flat)[::-1][:top]
        ys, xs = np.divmod(best, heat.shape[1])
        ax.scatter(xs * stride, ys * stride, s=14, facecolors="none", edgecolors="white", linewidths=0.8)
        ax.scatter(xs[:1] * stride, ys[:1] * stride, s=160, marker="*", facecolors="yellow", edgecolors="black",
                   linewidths=0.8)
        ax.set_xlim(-0.5, w1 - 0.5)
        ax.set_ylim(h1 - 0.5, -0.5)
        ax.set_title(f"B: {title} (top {len(best)} circled, peak {flat[best[0]]:.3g} starred)", fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.035)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(caption, fontsize=9)
    fig.tight_layout()
    with atomic_output(out, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=FIGURE_DPI, format="png")
    plt.close(fig)


def query_cell(pair: PreparedPair, scale: tuple[float, float], point: tuple[float, float]) -> tuple[int, int]:
    """``(col, row)`` of the coarse cell of working image0 nearest ``point`` (x, y full-resolution
    pixels, centre convention); ``scale`` is the raster's full-resolution / read-image factor."""
    x, y = point
    sx, sy = scale[0] * pair.scale0[0], scale[1] * pair.scale0[1]
    xw, yw = (x + 0.5) / sx - 0.5, (y + 0.5) / sy - 0.5
    col = int(np.clip(round(xw / COARSE_STRIDE), 0, pair.extent0[1] - 1))
    row = int(np.clip(round(yw / COARSE_STRIDE), 0, pair.extent0[0] - 1))
    return col, row


def _maps(pair: PreparedPair, query: int, checkpoint, model_path, max_size: int):
    """``(maps, source)``: the (title, (L,) values) rows to draw for image0 cell ``query`` and what
    they come from (the checkpoint's file name or the ONNX model's)."""
    maps: list[tuple[str, np.ndarray]] = []
    if checkpoint is not None:
        from training.checkpoint import load_checkpoint

        model, _ = load_checkpoint(checkpoint)
        attention, conf = linear_attention_row(model, torch.from_numpy(pair.tensor0), torch.from_numpy(pair.tensor1),
                                               query)
        maps.append((f"cross-attention, layer {last_cross_layer(model)}", attention))
        source = Path(checkpoint).name
    else:
        from nacmosaic.match.loftr_onnx import LoftrOnnxMatcher
        from nacmosaic.match.options import LoftrOptions

        matcher = LoftrOnnxMatcher(model_path, LoftrOptions(max_size=max_size))
        conf = matcher.coarse_confidence(pair, query)
        source = matcher.manifest.path.name + " (no checkpoint: confidence only)"
    maps.append(("coarse confidence row", conf))
    return maps, source


def explain(path0: str | os.PathLike, path1: str | os.PathLike, point: tuple[float, float],
            out: str | os.PathLike, checkpoint: str | os.PathLike | None = None, model_path=None,
            max_size: int = DEFAULT_MAX_SIZE, top: int = 50, overwrite: bool = False) -> dict:
    """Write the attention figure for ``point`` (x, y full-resolution pixels of ``path0``).

    With ``checkpoint`` (a torch checkpoint): linear-attention weights of the last coarse cross layer
    and the confidence row; without: the confidence row of the ONNX model (``model_path`` or the
    bundled one). Returns the query cell, its working-image position and the top locations in
    ``path1`` (full-resolution pixels). ``max_size`` defaults to ``nacmosaic match``'s, so the figure
    shows the working image that matching used."""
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
    pair = prepare_pair(a.data, b.data, a.mask, b.mask, max_size=max_size, stride=stride)
    col, row = query_cell(pair, a.scale, point)
    maps, source = _maps(pair, row * pair.grid[1] + col, checkpoint, model_path, max_size)
    img0 = pair.tensor0[0, 0, : pair.extent0[0] * stride, : pair.extent0[1] * stride]
    img1 = pair.tensor1[0, 0, : pair.extent1[0] * stride, : pair.extent1[1] * stride]
    caption = f"{Path(path0).name} ({x:g}, {y:g}) -> {Path(path1).name}; {source}"
    _draw(out, img0, img1, (col * stride, row * stride), maps, pair.grid, stride, pair.extent1, top, caption)
    first = maps[0][1].reshape(pair.grid)[: pair.extent1[0], : pair.extent1[1]]
    best = np.argsort(first.ravel())[::-1][:top]
    rr, cc = np.divmod(best, first.shape[1])
    bx, by = b.scale[0] * pair.scale1[0], b.scale[1] * pair.scale1[1]
    locations = np.stack([(cc * stride + 0.5) * bx - 0.5, (rr * stride + 0.5) * by - 0.5], axis=1)
    return {"query_cell": (col, row), "query_working_xy": (col * stride, row * stride),
            "top_locations": locations, "top_values": first.ravel()[best], "maps": [m[0] for m in maps]}
