"""LoFTR losses: focal loss on the coarse dual-softmax confidence and an inverse-std weighted L2
on the fine expected offset (the formulation of the LoFTR paper)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from nacmosaic.errors import InputError


@dataclass(frozen=True)
class LossConfig:
    """Loss weights. ``alpha``/``gamma`` are the focal parameters; ``pos_weight``/``neg_weight``
    scale the mean positive and mean negative focal terms; ``fine_weight`` scales the fine loss;
    ``max_fine_matches`` caps the ground-truth matches sent to the fine stage per batch."""

    alpha: float = 0.25
    gamma: float = 2.0
    pos_weight: float = 1.0
    neg_weight: float = 1.0
    fine_weight: float = 1.0
    max_fine_matches: int = 512
    eps: float = 1e-6


def coarse_focal_loss(conf: Tensor, gt: Tensor, alpha: float = 0.25, gamma: float = 2.0,
                      pos_weight: float = 1.0, neg_weight: float = 1.0, eps: float = 1e-6,
                      weight: Tensor | None = None) -> Tensor:
    """Focal loss on a confidence matrix ``conf`` (B, L, S) in [0, 1] against bool ``gt`` (B, L, S).

    ``pos_weight * mean_pos(-alpha (1 - c)^gamma log c) + neg_weight * mean_neg(-alpha c^gamma log(1 - c))``;
    entries where ``weight`` (B, L, S) is 0 are ignored. With no positive, the positive term is 0.
    """
    if conf.shape != gt.shape:
        raise InputError(f"focal loss: confidence {tuple(conf.shape)} and target {tuple(gt.shape)} differ")
    c = conf.clamp(eps, 1.0 - eps)
    pos = gt.bool()
    neg = ~pos
    if weight is not None:
        pos = pos & (weight > 0)
        neg = neg & (weight > 0)
    # dense masked sums: boolean indexing of an (L, S) matrix costs more than the arithmetic
    zero = c.new_zeros(())
    loss = c.new_zeros(())
    n_pos = int(pos.sum())
    if n_pos:
        lp = torch.where(pos, -alpha * (1.0 - c) ** gamma * torch.log(c), zero)
        loss = loss + pos_weight * lp.sum() / n_pos
    n_neg = int(neg.sum())
    if n_neg:
        ln = torch.where(neg, -alpha * c ** gamma * torch.log1p(-c), zero)
        loss = loss + neg_weight * ln.sum() / n_neg
    return loss


def fine_l2_std_loss(expec: Tensor, target: Tensor) -> Tensor:
    """Fine loss: ``mean(w * |target - expec[:, :2]|^2)`` over matches whose target lies inside the
    window (max |target| < 1), ``w = (1 / std) / mean(1 / std)`` from the predicted std
    ``expec[:, 2]`` with the gradient stopped (LoFTR). 0 when no match qualifies."""
    if expec.dim() != 2 or expec.shape[1] != 3 or target.shape != (expec.shape[0], 2):
        raise InputError(f"fine loss: expected (M, 3) and (M, 2), got {tuple(expec.shape)} and {tuple(target.shape)}")
    inside = target.abs().amax(dim=1) < 1.0
    if not inside.any():
        return expec.sum() * 0.0
    e, t = expec[inside], target[inside]
    inv_std = 1.0 / torch.clamp(e[:, 2], min=1e-10)
    w = (inv_std / inv_std.mean()).detach()
    return (((t - e[:, :2]) ** 2).sum(-1) * w).mean()


def loftr_loss(conf: Tensor, gt_matrix: Tensor, expec: Tensor, target: Tensor,
               cfg: LossConfig = LossConfig()) -> tuple[Tensor, dict[str, float]]:
    """Total loss ``coarse + fine_weight * fine`` and its parts as floats."""
    lc = coarse_focal_loss(conf, gt_matrix, cfg.alpha, cfg.gamma, cfg.pos_weight, cfg.neg_weight, cfg.eps)
    lf = fine_l2_std_loss(expec, target) if expec.shape[0] else conf.sum() * 0.0
    total = lc + cfg.fine_weight * lf
    return total, {"loss": float(total.detach()), "coarse": float(lc.detach()), "fine": float(lf.detach())}
