"""Torch side of ``nacmosaic explain``: the coarse transformer's cross-attention rows, and the torch
model rebuilt from an exported (ONNX) model when no checkpoint is given.

kornia's LoFTR uses *linear* attention, which never forms an attention matrix. Its exact
equivalent is the normalised kernel product: with ``phi(x) = elu(x) + 1``, query ``q_i`` (from A)
and keys ``k_j`` (from B) of one head, the weight of location j is
``phi(q_i) . phi(k_j) / sum_j' phi(q_i) . phi(k_j')`` (linear attention is exactly this weighted
mean of the values). :func:`attention_rows` computes it for **every cross-attention layer** of the
coarse transformer (A attending to B), averaged over heads, in one forward pass.

Cells are the row-major coarse cells (``COARSE_STRIDE`` px) of the padded working images.
"""

from __future__ import annotations

import logging
import os
import time

import numpy as np
import torch

from nacbase.errors import InputError
from nacmosaic.match.dual_softmax import CoarseFeatures

log = logging.getLogger(__name__)


def cross_layers(model) -> list[int]:
    """Indices of the ``cross`` layers of the coarse transformer, in forward order."""
    found = [k for k, name in enumerate(model.loftr_coarse.layer_names) if name == "cross"]
    if not found:
        raise InputError("model has no cross-attention layer to explain")
    return found


def last_cross_layer(model) -> int:
    """Index of the last ``cross`` layer of the coarse transformer."""
    return cross_layers(model)[-1]


def linear_attention_weights(layer, x: torch.Tensor, source: torch.Tensor, query: int) -> torch.Tensor:
    """(S, H) weights of every source token for token ``query`` of ``x`` (batch 0), per head, in one
    kornia ``LoFTREncoderLayer``: the message of head h is exactly ``sum_j w[j, h] * v_j``."""
    h, d = layer.nhead, layer.dim
    q = torch.nn.functional.elu(layer.q_proj(x[:1, query:query + 1]).unflatten(-1, (h, d))) + 1   # (1, 1, H, D)
    k = torch.nn.functional.elu(layer.k_proj(source[:1]).unflatten(-1, (h, d))) + 1                # (1, S, H, D)
    kernel = torch.einsum("nlhd,nshd->nsh", q, k)[0]                                                # (S, H)
    return kernel / kernel.sum(dim=0, keepdim=True)


@torch.no_grad()
def attention_rows(model, t0: torch.Tensor, t1: torch.Tensor, query: int) -> tuple[list[tuple[int, np.ndarray]], CoarseFeatures]:
    """``([(layer index, attention (L1,)), ...], coarse features)`` for coarse cell ``query`` of
    image0 (row-major over image0's cells) against image1's cells.

    One row per cross layer, in forward order: the normalised linear-attention weights of that
    layer's A->B step, mean over heads (each row sums to 1 over all of image1's cells, padding
    included). The coarse features are the model's matching features (what the ONNX coarse graph
    returns), for the app's own dual softmax. ``t0``, ``t1``: (1, 1, H, W) float32 [0, 1].
    """
    layers = cross_layers(model)
    captured: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
    handles = []
    for idx in layers:
        def grab(_module, args, idx=idx):
            # first call of a cross step: x = image0 tokens, source = image1 tokens (the second
            # call is B attending to A)
            captured.setdefault(idx, (args[0].detach(), args[1].detach()))
        handles.append(model.loftr_coarse.layers[idx].register_forward_pre_hook(grab))
    try:
        fc0, fc1, _, _ = model.forward_coarse_features(t0, t1)
    finally:
        for h in handles:
            h.remove()
    rows = []
    for idx in layers:
        x, source = captured[idx]
        weights = linear_attention_weights(model.loftr_coarse.layers[idx], x, source, query)
        rows.append((idx, weights.mean(dim=1).double().cpu().numpy()))
    coarse = CoarseFeatures(np.ascontiguousarray(fc0[0].float().cpu().numpy()),
                            np.ascontiguousarray(fc1[0].float().cpu().numpy()),
                            float(model.config["match"]["temperature"]))
    return rows, coarse


def rebuild_from_onnx(model_path: str | os.PathLike | None):
    """``(model, seconds)``: the torch model (eval mode) with the weights of the exported model
    ``model_path`` (None: the bundled one), rebuilt by :func:`training.onnx_import.model_from_onnx`
    without BatchNorm calibration (inference only; the eval-mode network is exact), and the
    wall-clock seconds the rebuild took (it includes model_from_onnx's own parity check)."""
    from training.onnx_import import BUNDLED, model_from_onnx

    start = time.perf_counter()
    model = model_from_onnx(BUNDLED if model_path is None else model_path, calibration=None)
    seconds = time.perf_counter() - start
    log.debug("rebuilt the torch model from ONNX in %.2f s", seconds)
    return model, seconds
