"""LoFTR losses: focal loss on the coarse dual-softmax confidence and an inverse-std weighted L2
on the fine expected offset (the formulation of the LoFTR paper), plus an optional cross-entropy
of the fine heat map against the target's bilinear weights on the window grid.

Why the cross-entropy: the L2 on the expectation alone is satisfied by a flat heat map whose
centroid happens to land on the target, and the lite model learned exactly that; a flat heat
shrinks offsets toward the window centre and lets small appearance asymmetries (one image noisier,
lower sun) pull the centroid. The bilinear target is the peaked heat whose expectation is the
target itself, so the two terms agree at their optimum."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from nacbase.errors import InputError, ParameterError

#: fine targets and offsets are in half-window units: the window spans [-WINDOW_EDGE, WINDOW_EDGE],
#: and a target outside it cannot be learned from the window
WINDOW_EDGE = 1.0
#: floor of the predicted std before inverting it (a zero std would weigh a match infinitely)
STD_FLOOR = 1e-10


@dataclass(frozen=True)
class LossConfig:
    """Loss weights. ``alpha``/``gamma`` are the focal parameters; ``pos_weight``/``neg_weight``
    scale the mean positive and mean negative focal terms; ``fine_weight`` scales the fine loss;
    ``fine_ce_weight`` the fine heat-map cross-entropy (0 = off, the LoFTR paper's loss);
    ``max_fine_matches`` caps the ground-truth matches sent to the fine stage per batch."""

    alpha: float = 0.25
    gamma: float = 2.0
    pos_weight: float = 1.0
    neg_weight: float = 1.0
    fine_weight: float = 1.0
    fine_ce_weight: float = 0.0
    max_fine_matches: int = 512
    eps: float = 1e-6

    def validate(self) -> None:
        """Raise :class:`ParameterError` naming the first unusable field."""
        if not (self.fine_ce_weight >= 0 and math.isfinite(self.fine_ce_weight)):
            raise ParameterError("fine_ce_weight", f"must be a non-negative number (got {self.fine_ce_weight})")
        if self.max_fine_matches < 1:
            raise ParameterError("max_fine_matches", f"must be at least 1 (got {self.max_fine_matches})")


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
    inside = target.abs().amax(dim=1) < WINDOW_EDGE
    if not inside.any():
        return expec.sum() * 0.0
    e, t = expec[inside], target[inside]
    inv_std = 1.0 / torch.clamp(e[:, 2], min=STD_FLOOR)
    w = (inv_std / inv_std.mean()).detach()
    return (((t - e[:, :2]) ** 2).sum(-1) * w).mean()


def bilinear_window_target(target: Tensor, window: int) -> Tensor:
    """(M, 2) offsets (x, y) in [-1, 1] half-window units -> (M, window**2) bilinear weights on the
    window's cell grid (row-major, x fastest; cells at ``linspace(-1, 1, window)``). Each row sums
    to 1 and its expectation over the grid equals the offset."""
    pos = (target.clamp(-1.0, 1.0) + 1.0) * (window - 1) / 2.0       # cell units, 0 .. window-1
    lo = pos.floor().clamp(0, window - 2)
    frac = pos - lo
    lo = lo.long()
    out = target.new_zeros(target.shape[0], window, window)
    rows = torch.arange(target.shape[0], device=target.device)
    for dy in (0, 1):
        wy = frac[:, 1] if dy else 1.0 - frac[:, 1]
        for dx in (0, 1):
            wx = frac[:, 0] if dx else 1.0 - frac[:, 0]
            out[rows, lo[:, 1] + dy, lo[:, 0] + dx] += wx * wy
    return out.reshape(target.shape[0], window * window)


def fine_heat_ce_loss(logits: Tensor, target: Tensor) -> Tensor:
    """Mean cross-entropy ``-sum(q log softmax(logits))`` over matches whose target lies inside the
    window (max |target| < 1), ``q`` the target's bilinear weights (:func:`bilinear_window_target`).
    ``logits`` (M, W*W) with W odd; 0 when no match qualifies."""
    window = int(round(logits.shape[1] ** 0.5)) if logits.dim() == 2 else 0
    if logits.dim() != 2 or window * window != logits.shape[1] or target.shape != (logits.shape[0], 2):
        raise InputError(f"fine heat loss: expected (M, W*W) and (M, 2), got {tuple(logits.shape)} and "
                         f"{tuple(target.shape)}")
    inside = target.abs().amax(dim=1) < WINDOW_EDGE
    if not inside.any():
        return logits.sum() * 0.0
    q = bilinear_window_target(target[inside], window)
    return -(q * torch.log_softmax(logits[inside], dim=1)).sum(-1).mean()


def loftr_loss(conf: Tensor, gt_matrix: Tensor, expec: Tensor, target: Tensor,
               cfg: LossConfig = LossConfig(), fine_logits: Tensor | None = None) -> tuple[Tensor, dict[str, float]]:
    """Total loss ``coarse + fine_weight * fine + fine_ce_weight * fine_ce`` and its parts as floats
    (``fine_logits`` (M, W*W) is needed when ``fine_ce_weight`` > 0)."""
    lc = coarse_focal_loss(conf, gt_matrix, cfg.alpha, cfg.gamma, cfg.pos_weight, cfg.neg_weight, cfg.eps)
    lf = fine_l2_std_loss(expec, target) if expec.shape[0] else conf.sum() * 0.0
    total = lc + cfg.fine_weight * lf
    parts = {"coarse": float(lc.detach()), "fine": float(lf.detach())}
    if cfg.fine_ce_weight > 0:
        if fine_logits is None:
            raise InputError("fine heat loss: fine_ce_weight > 0 needs the fine logits")
        lce = fine_heat_ce_loss(fine_logits, target) if fine_logits.shape[0] else conf.sum() * 0.0
        total = total + cfg.fine_ce_weight * lce
        parts["fine_ce"] = float(lce.detach())
    return total, {"loss": float(total.detach()), **parts}
