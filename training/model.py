"""LoFTR matcher split into an ONNX-friendly coarse stage and fine stage.

Configs (``MODEL_CONFIGS``):

- ``full``: the published LoFTR dimensions, built from kornia's LoFTR modules with the same
  parameter names, so an official LoFTR checkpoint (``matcher.`` prefix or not) loads unchanged.
- ``lite``: a thin stride-2/4/8 ResNet-FPN designed for 2 CPU cores (16 channels at 1/2 resolution,
  32 at 1/4, 96 at 1/8), a 128-wide 4-layer coarse transformer and a 32-wide fine transformer.
- ``tiny``: the lite architecture at toy widths, for unit tests.

Coordinate convention (what :meth:`LoFTRMatcher.forward` returns and what the ONNX glue must
mirror): image points are ``(x, y)`` pixels with ``(0, 0)`` the centre of the top-left pixel.
Every stride-2 convolution has a centred odd kernel, so coarse cell ``(col, row)`` (row-major
index ``i = row * (W / 8) + col``) sits on pixel ``(8 col, 8 row)`` and fine cell ``(u, v)`` on
pixel ``(2 u, 2 v)``. The fine window of a coarse cell is the 5 x 5 block of fine cells centred on
fine cell ``(4 col, 4 row)``; its normalised grid runs from -1 to 1 over 2 fine cells = 4 pixels
each way. Hence::

    point0 = (8 * col0, 8 * row0) + coarse_offset
    point1 = (8 * col1 + 4 * dx, 8 * row1 + 4 * dy) + coarse_offset   # (dx, dy) = forward_fine(...)[:, :2]

with ``(col, row) = (i % (W / 8), i // (W / 8))`` for ``i_ids`` in image0 and ``j_ids`` in
image1; ``4 = FINE_STRIDE * (FINE_WINDOW // 2)``. ``coarse_offset`` (:attr:`LoFTRMatcher.coarse_offset`,
recorded in the export sidecar) is 0 for weights trained here and -0.5 for official LoFTR weights.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
import torch.nn.functional as F
from kornia.feature.loftr.backbone.resnet_fpn import ResNetFPN_8_2
from kornia.feature.loftr.loftr_module import FinePreprocess, LocalFeatureTransformer
from torch import Tensor, nn

from nacbase.errors import InputError, ModelError, ParameterError
from training.backbone import LiteFPN
from training.transformer import SinePositionEncoding, use_traceable_attention

COARSE_STRIDE = 8
FINE_STRIDE = 2
FINE_WINDOW = 5
#: pixels per unit of the fine offset: FINE_STRIDE * (FINE_WINDOW // 2)
FINE_OFFSET_SCALE = FINE_STRIDE * (FINE_WINDOW // 2)
#: smallest fine-heat variance (half-window units squared) under the square root: sqrt's gradient
#: is infinite at 0, so the value is clamped and the gradient stops below the floor
VARIANCE_FLOOR = 1e-10

_SELF_CROSS_4 = ["self", "cross", "self", "cross"]

MODEL_CONFIGS: dict[str, dict] = {
    "full": {
        "backbone": "resnetfpn",
        "resnetfpn": {"initial_dim": 128, "block_dims": [128, 196, 256]},
        "coarse": {"d_model": 256, "nhead": 8, "layer_names": ["self", "cross"] * 4,
                   "attention": "linear", "temp_bug_fix": False},
        "fine": {"d_model": 128, "nhead": 8, "layer_names": ["self", "cross"], "attention": "linear"},
        "match": {"thr": 0.2, "border_rm": 2, "temperature": 0.1},
    },
    "lite": {
        "backbone": "lite",
        "lite": {"dims": [16, 32, 96], "fine_dim": 32},
        "coarse": {"d_model": 128, "nhead": 8, "layer_names": _SELF_CROSS_4,
                   "attention": "linear", "temp_bug_fix": True},
        "fine": {"d_model": 32, "nhead": 4, "layer_names": ["self", "cross"], "attention": "linear"},
        "match": {"thr": 0.2, "border_rm": 1, "temperature": 0.1},
    },
    "tiny": {
        "backbone": "lite",
        "lite": {"dims": [8, 16, 32], "fine_dim": 16},
        "coarse": {"d_model": 32, "nhead": 4, "layer_names": ["self", "cross"],
                   "attention": "linear", "temp_bug_fix": True},
        "fine": {"d_model": 16, "nhead": 2, "layer_names": ["self", "cross"], "attention": "linear"},
        "match": {"thr": 0.2, "border_rm": 1, "temperature": 0.1},
    },
}


def _kornia_fine_cfg(config: dict) -> dict:
    return {"fine_concat_coarse_feat": True, "fine_window_size": FINE_WINDOW,
            "coarse": {"d_model": config["coarse"]["d_model"]},
            "fine": {"d_model": config["fine"]["d_model"]}}


def validate_config(config: dict) -> None:
    """Raise :class:`ModelError` when a config dict lacks a key or has inconsistent widths."""
    try:
        for part in ("coarse", "fine"):
            d, h = config[part]["d_model"], config[part]["nhead"]
            if d % h:
                raise ModelError(f"model config: {part}.d_model {d} is not divisible by nhead {h}")
            if not config[part]["layer_names"] or set(config[part]["layer_names"]) - {"self", "cross"}:
                raise ModelError(f"model config: {part}.layer_names must be a list of 'self'/'cross'")
        if config["backbone"] == "lite":
            if len(config["lite"]["dims"]) != 3:
                raise ModelError("model config: lite.dims must list 3 widths (1/2, 1/4, 1/8)")
            if config["lite"]["fine_dim"] != config["fine"]["d_model"]:
                raise ModelError("model config: lite.fine_dim must equal fine.d_model")
        elif config["backbone"] == "resnetfpn":
            if config["resnetfpn"]["block_dims"][2] != config["coarse"]["d_model"]:
                raise ModelError("model config: resnetfpn.block_dims[2] must equal coarse.d_model")
            if config["resnetfpn"]["block_dims"][0] != config["fine"]["d_model"]:
                raise ModelError("model config: resnetfpn.block_dims[0] must equal fine.d_model")
        else:
            raise ModelError(f"model config: unknown backbone {config['backbone']!r}")
        float(config["match"]["thr"]), int(config["match"]["border_rm"]), float(config["match"]["temperature"])
    except (KeyError, TypeError, IndexError) as err:
        raise ModelError(f"model config: missing or malformed entry ({err})") from None


class LoFTRMatcher(nn.Module):
    """LoFTR: shared backbone, sine positional encoding, linear-attention coarse transformer,
    dual-softmax coarse matching, fine windows + fine transformer + expectation refinement.

    Images are ``(B, 1, H, W)`` float32 in [0, 1] with H and W multiples of 8. See the module
    docstring for how cells and fine offsets become pixel coordinates.
    """

    def __init__(self, config: dict, config_name: str = "custom") -> None:
        super().__init__()
        validate_config(config)
        self.config = copy.deepcopy(config)
        self.config_name = config_name
        #: pixel-centre coordinate of coarse cell (0, 0) along x and y: 0 for our weights (the
        #: supervision puts cell (c, r) on pixel 8 (c, r)); -0.5 for official LoFTR weights, whose
        #: reference frame puts pixel centres at +0.5 (see kornia's LoFTR docs)
        self.coarse_offset = 0.0
        cc, fc = self.config["coarse"], self.config["fine"]
        if self.config["backbone"] == "resnetfpn":
            self.backbone: nn.Module = ResNetFPN_8_2(self.config["resnetfpn"])
        else:
            lite = self.config["lite"]
            self.backbone = LiteFPN(lite["dims"], lite["fine_dim"], cc["d_model"])
        self.pos_encoding = SinePositionEncoding(cc["d_model"], temp_bug_fix=cc["temp_bug_fix"])
        self.loftr_coarse = LocalFeatureTransformer(dict(cc))
        # kornia's FinePreprocess only for its parameters (down_proj, merge_feat): the window gather is
        # done here so that it exports to ONNX with index tensors.
        self.fine_preprocess = FinePreprocess(_kornia_fine_cfg(self.config))
        self.loftr_fine = LocalFeatureTransformer(dict(fc))
        use_traceable_attention(self.loftr_coarse)
        use_traceable_attention(self.loftr_fine)

    # ------------------------------------------------------------------ coarse
    def _check_images(self, image0: Tensor, image1: Tensor) -> None:
        for name, im in (("image0", image0), ("image1", image1)):
            if im.dim() != 4 or im.shape[1] != 1:
                raise InputError(f"{name}: expected shape (B, 1, H, W), got {tuple(im.shape)}")
            if im.shape[2] % COARSE_STRIDE or im.shape[3] % COARSE_STRIDE or im.shape[2] < 2 * COARSE_STRIDE \
                    or im.shape[3] < 2 * COARSE_STRIDE:
                raise InputError(f"{name}: height and width must be multiples of {COARSE_STRIDE} and at least "
                                 f"{2 * COARSE_STRIDE}, got {tuple(im.shape[2:])}")
        if image0.shape != image1.shape:
            raise InputError(f"image0 {tuple(image0.shape)} and image1 {tuple(image1.shape)} differ in shape")

    def forward_coarse_features(self, image0: Tensor, image1: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Coarse stage up to the matching features (what the ONNX coarse graph returns).

        Returns ``feat_c0`` (B, L, C) and ``feat_c1`` (B, L, C): the transformed coarse features of
        the row-major 1/8 cells of image0 and image1 (L = H/8 * W/8), already divided by
        ``sqrt(C)``, so that the similarity is ``S = feat_c0 @ feat_c1^T / temperature`` with
        ``temperature = config["match"]["temperature"]``; and ``feat_f0``, ``feat_f1``
        (B, 2 Cf, H/2, W/2): the fine feature map (first Cf channels) followed by the transformed
        coarse feature of the covering coarse cell, projected to Cf (next Cf channels).
        :meth:`forward_fine` consumes them. No cell is masked: padding takes part in the softmax.
        """
        if not torch.jit.is_tracing() and not torch.onnx.is_in_onnx_export():
            self._check_images(image0, image1)
        b = image0.shape[0]
        feat_c, feat_f = self.backbone(torch.cat([image0, image1], dim=0))
        feat_c = self.pos_encoding(feat_c)
        hc, wc = feat_c.shape[2], feat_c.shape[3]
        tokens = feat_c.flatten(2).transpose(1, 2).contiguous()          # (2B, L, C), row-major cells
        t0, t1 = self.loftr_coarse(tokens[:b], tokens[b:])
        ctx = self.fine_preprocess.down_proj(torch.cat([t0, t1], dim=0))   # (2B, L, Cf)
        ctx = ctx.transpose(1, 2).reshape(2 * b, -1, hc, wc)
        ctx = ctx.repeat_interleave(COARSE_STRIDE // FINE_STRIDE, dim=2)
        ctx = ctx.repeat_interleave(COARSE_STRIDE // FINE_STRIDE, dim=3)
        ctx = ctx[..., : feat_f.shape[2], : feat_f.shape[3]]
        fine = torch.cat([feat_f, ctx], dim=1)
        # LoFTR divides the similarity by C * temperature; splitting sqrt(C) onto each side leaves
        # the numpy glue a single scalar (the temperature) and keeps feature magnitudes moderate
        scale = t0.shape[2] ** -0.5
        return t0 * scale, t1 * scale, fine[:b], fine[b:]

    def forward_coarse(self, image0: Tensor, image1: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Coarse stage with the dual-softmax confidence (training and torch inference).

        Returns ``conf`` (B, L, L) = softmax over image0 cells * softmax over image1 cells of
        ``S = feat_c0 @ feat_c1^T / temperature`` (see :meth:`forward_coarse_features`; rows are
        image0's row-major 1/8 cells, columns image1's), and ``feat_f0``, ``feat_f1``.
        """
        fc0, fc1, ff0, ff1 = self.forward_coarse_features(image0, image1)
        return self.coarse_confidence(fc0, fc1), ff0, ff1

    def coarse_confidence(self, feat_c0: Tensor, feat_c1: Tensor) -> Tensor:
        """Dual-softmax confidence (B, L, L) of the coarse matching features (B, L, C) of
        :meth:`forward_coarse_features`."""
        sim = torch.einsum("blc,bsc->bls", feat_c0, feat_c1) / self.config["match"]["temperature"]
        return F.softmax(sim, dim=1) * F.softmax(sim, dim=2)

    # ------------------------------------------------------------------ fine
    def _windows(self, feat: Tensor, b_ids: Tensor, ids: Tensor) -> Tensor:
        """(B, C, Hf, Wf) -> (M, FINE_WINDOW**2, C): the window centred on fine cell 4 * (col, row) of
        coarse cell ``ids``, zero outside the map, row-major inside the window."""
        pad = FINE_WINDOW // 2
        step = COARSE_STRIDE // FINE_STRIDE
        padded = F.pad(feat, (pad, pad, pad, pad))
        bsz, ch, hp, wp = padded.shape
        wc = feat.shape[3] // step
        offs = torch.arange(FINE_WINDOW, device=feat.device, dtype=ids.dtype)
        rows = (ids // wc * step)[:, None] + offs                           # (M, W)
        cols = (ids % wc * step)[:, None] + offs
        flat = (b_ids[:, None, None] * (hp * wp) + rows[:, :, None] * wp + cols[:, None, :]).reshape(-1)
        table = padded.permute(0, 2, 3, 1).reshape(bsz * hp * wp, ch)
        return table.index_select(0, flat).reshape(ids.shape[0], FINE_WINDOW * FINE_WINDOW, ch)

    def fine_logits(self, feat_f0: Tensor, feat_f1: Tensor, b_ids: Tensor, i_ids: Tensor, j_ids: Tensor) -> Tensor:
        """(M, FINE_WINDOW**2) similarity of image0's window centre to each cell of image1's window
        (row-major, x fastest) for M coarse matches: the logits whose softmax is the fine heat map."""
        cf = self.config["fine"]["d_model"]
        w0 = self._windows(feat_f0, b_ids, i_ids)
        w1 = self._windows(feat_f1, b_ids, j_ids)
        centre = FINE_WINDOW * FINE_WINDOW // 2
        merge = self.fine_preprocess.merge_feat
        w0 = merge(torch.cat([w0[..., :cf], w0[:, centre:centre + 1, cf:].expand(-1, w0.shape[1], -1)], -1))
        w1 = merge(torch.cat([w1[..., :cf], w1[:, centre:centre + 1, cf:].expand(-1, w1.shape[1], -1)], -1))
        w0, w1 = self.loftr_fine(w0, w1)
        return torch.einsum("mc,mrc->mr", w0[:, centre], w1) / cf ** 0.5

    def forward_fine(self, feat_f0: Tensor, feat_f1: Tensor, b_ids: Tensor, i_ids: Tensor, j_ids: Tensor) -> Tensor:
        """Fine stage for M coarse matches (int64 ``b_ids``, ``i_ids``, ``j_ids``, shape (M,)).

        Returns (M, 3): the expected position ``(dx, dy)`` of image0's window centre inside image1's
        5 x 5 window, in [-1, 1] units of the half window (4 pixels), and its standard deviation
        (sum of the x and y std, same units), as LoFTR's FineMatching.
        """
        return fine_expectation(self.fine_logits(feat_f0, feat_f1, b_ids, i_ids, j_ids))

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def forward(self, image0: Tensor, image1: Tensor, threshold: float | None = None) -> dict:
        """Match two image batches (inference).

        Returns ``points0``, ``points1`` (M, 2) float pixel (x, y) at input resolution, (0, 0) the
        centre of the top-left pixel; ``confidence`` (M,) the coarse dual-softmax score; and
        ``batch_ids`` (M,). A match is a mutual nearest neighbour of ``conf`` above ``threshold``
        (config ``match.thr`` by default) with both cells at least ``match.border_rm`` cells from
        the edge.
        """
        thr = self.config["match"]["thr"] if threshold is None else float(threshold)
        conf, ff0, ff1 = self.forward_coarse(image0, image1)
        hc, wc = image0.shape[2] // COARSE_STRIDE, image0.shape[3] // COARSE_STRIDE
        b_ids, i_ids, j_ids, mconf = coarse_matches(conf, hc, wc, thr, self.config["match"]["border_rm"])
        if b_ids.numel():
            expec = self.forward_fine(ff0, ff1, b_ids, i_ids, j_ids)
        else:
            expec = conf.new_zeros((0, 3))
        p0 = cell_to_pixel(i_ids, wc).to(conf.dtype) + self.coarse_offset
        p1 = cell_to_pixel(j_ids, wc).to(conf.dtype) + expec[:, :2] * FINE_OFFSET_SCALE + self.coarse_offset
        return {"points0": p0, "points1": p1, "confidence": mconf, "batch_ids": b_ids, "fine_std": expec[:, 2]}


def fine_grid(like: Tensor) -> Tensor:
    """(FINE_WINDOW**2, 2) (x, y) of each fine-window cell in half-window units, row-major."""
    g = torch.linspace(-1.0, 1.0, FINE_WINDOW, device=like.device, dtype=like.dtype)
    return torch.stack([g.repeat(FINE_WINDOW), g.repeat_interleave(FINE_WINDOW)], dim=-1)


def fine_expectation(logits: Tensor) -> Tensor:
    """(M, FINE_WINDOW**2) fine logits -> (M, 3): softmax expectation (dx, dy) and std (sum of the x
    and y std), half-window units."""
    heat = F.softmax(logits, dim=1)
    grid = fine_grid(heat)
    mean = heat @ grid
    var = heat @ (grid ** 2) - mean ** 2
    std = torch.sqrt(torch.clamp(var, min=VARIANCE_FLOOR)).sum(-1, keepdim=True)
    return torch.cat([mean, std], dim=-1)


def cell_to_pixel(ids: Tensor, wc: int) -> Tensor:
    """Row-major coarse cell index -> (x, y) pixel of the cell's anchor: ``8 * (i % wc, i // wc)``."""
    return torch.stack([ids % wc, ids // wc], dim=-1) * COARSE_STRIDE


def coarse_matches(conf: Tensor, hc: int, wc: int, thr: float, border: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Mutual nearest neighbours of ``conf`` (B, L, L) above ``thr`` whose cells (row, col) are at
    least ``border`` cells from every edge of the ``hc`` x ``wc`` grid. Returns (b_ids, i_ids, j_ids,
    confidence)."""
    row_max, j_best = conf.max(dim=2)
    col_max = conf.amax(dim=1)
    mutual = torch.gather(col_max, 1, j_best) == row_max
    cells = torch.arange(hc * wc, device=conf.device)
    r, c = cells // wc, cells % wc
    inside = (r >= border) & (r < hc - border) & (c >= border) & (c < wc - border)
    keep = (row_max > thr) & mutual & inside[None, :] & inside[j_best]
    b_ids, i_ids = torch.where(keep)
    j_ids = j_best[b_ids, i_ids]
    return b_ids, i_ids, j_ids, row_max[b_ids, i_ids]


def build_model(name_or_config: str | dict) -> LoFTRMatcher:
    """A fresh model from a config name (``full``, ``lite``, ``tiny``) or a config dict."""
    if isinstance(name_or_config, str):
        if name_or_config not in MODEL_CONFIGS:
            raise ParameterError("name_or_config", f"{name_or_config!r} is not a model config (choose from "
                                 f"{', '.join(MODEL_CONFIGS)})")
        return LoFTRMatcher(MODEL_CONFIGS[name_or_config], name_or_config)
    if not isinstance(name_or_config, dict):
        raise ModelError(f"model config must be a name or a dict, got {type(name_or_config).__name__}")
    name = next((k for k, v in MODEL_CONFIGS.items() if v == name_or_config), "custom")
    return LoFTRMatcher(name_or_config, name)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def config_summary(model: LoFTRMatcher) -> dict[str, Any]:
    """Plain-value description of a model for sidecars and model cards."""
    return {"config_name": model.config_name, "config": copy.deepcopy(model.config),
            "coarse_stride": COARSE_STRIDE, "fine_stride": FINE_STRIDE, "fine_window": FINE_WINDOW,
            "fine_offset_scale_px": FINE_OFFSET_SCALE, "parameters": count_parameters(model)}
