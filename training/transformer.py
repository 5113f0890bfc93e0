"""Transformer parts of LoFTR written for ONNX export: linear attention with shape-generic einsums
and a sine positional encoding computed at run time. Both give the same values as kornia's
modules, which :mod:`training.model` uses for every parameterised layer.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nacbase.errors import ModelError

#: wavelength base of the sine encoding (the Transformer paper's, as in LoFTR; the official weights
#: expect it)
FREQUENCY_BASE = 10000.0


class LinearAttention(nn.Module):
    """Linear attention (elu + 1 feature map) as in LoFTR, written with shape-generic einsums so the
    traced ONNX graph accepts any sequence length. Same function as kornia's; no parameters.

    queries (N, L, H, D), keys/values (N, S, H, D) -> (N, L, H, D)."""

    def __init__(self, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps

    def forward(self, queries: Tensor, keys: Tensor, values: Tensor, q_mask: Tensor | None = None,
                kv_mask: Tensor | None = None) -> Tensor:
        q = F.elu(queries) + 1.0
        k = F.elu(keys) + 1.0
        if q_mask is not None:
            q = q * q_mask[:, :, None, None]
        if kv_mask is not None:
            k = k * kv_mask[:, :, None, None]
            values = values * kv_mask[:, :, None, None]
        s = values.shape[1]
        kv = torch.einsum("nshd,nshv->nhdv", k, values / s)
        z = 1.0 / (torch.einsum("nlhd,nhd->nlh", q, k.sum(dim=1)) + self.eps)
        return torch.einsum("nlhd,nhdv->nlhv", q, kv) * z[..., None] * s


class SinePositionEncoding(nn.Module):
    """LoFTR's 2-D sine positional encoding, computed for the feature map's size at run time
    instead of sliced from a 256 x 256 table, so the ONNX graph carries no table (32 MB at
    d_model 128) and accepts any size. Same values as kornia's ``PositionEncodingSine``, including
    its ``temp_bug_fix=False`` frequencies that the official weights use; positions are 1-based.

    (B, C, H, W) -> (B, C, H, W) with the encoding added.
    """

    def __init__(self, d_model: int, temp_bug_fix: bool = True) -> None:
        super().__init__()
        if d_model % 4:
            raise ModelError(f"model config: coarse.d_model {d_model} must be a multiple of 4")
        self.d_model = d_model
        self.temp_bug_fix = temp_bug_fix
        if temp_bug_fix:
            self.rate = -math.log(FREQUENCY_BASE) / (d_model // 2)
        else:  # the reference implementation's operator precedence, kept for its weights
            self.rate = (-math.log(FREQUENCY_BASE) / d_model) // 2

    def encoding(self, h: int | Tensor, w: int | Tensor, like: Tensor) -> Tensor:
        """(1, C, h, w) encoding in the dtype and device of ``like``."""
        div = torch.exp(torch.arange(0, self.d_model // 2, 2, device=like.device, dtype=torch.float32) * self.rate)
        x = torch.arange(w, device=like.device, dtype=torch.float32) + 1.0
        y = torch.arange(h, device=like.device, dtype=torch.float32) + 1.0
        ax = x[None, :] * div[:, None]                                   # (C/4, w)
        ay = y[None, :] * div[:, None]                                   # (C/4, h)
        n = div.shape[0]
        sx, cx = torch.sin(ax)[:, None, :].expand(n, y.shape[0], x.shape[0]), \
            torch.cos(ax)[:, None, :].expand(n, y.shape[0], x.shape[0])
        sy, cy = torch.sin(ay)[:, :, None].expand(n, y.shape[0], x.shape[0]), \
            torch.cos(ay)[:, :, None].expand(n, y.shape[0], x.shape[0])
        pe = torch.stack([sx, cx, sy, cy], dim=1).reshape(1, 4 * n, y.shape[0], x.shape[0])
        return pe.to(like.dtype)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.encoding(x.shape[2], x.shape[3], x)


def use_traceable_attention(transformer: nn.Module) -> None:
    """Replace the attention of every layer of a kornia ``LocalFeatureTransformer`` by
    :class:`LinearAttention` (same function, traceable for any sequence length)."""
    for layer in transformer.layers:
        layer.attention = LinearAttention()
