"""Validation during training: the fixed set of unseen pairs, the scores of a model on it, and the
single number by which the trainer keeps its best checkpoint.

Match errors are pixel distances in image1 between a predicted point and the ground-truth image
of its image0 point; points are ``(x, y)`` with (0, 0) the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from training.data import WIDEST_AZIMUTH_DEG, collate, validation_pairs
from training.sources import MapPairSource, procedural_maps
from training.train_config import TrainConfig

#: RA-1 and RA-5: a match is right within this many pixels
RA_TIGHT_PX = 1.0
RA_LOOSE_PX = 5.0
#: validation pairs are drawn from their own generator, so the set is the same in every run
VALIDATION_SEED = 12345
#: the validation pairs' sun azimuth difference: opposite suns, the hardest case
VALIDATION_AZIMUTH_DEG = WIDEST_AZIMUTH_DEG
#: matches per pair from which RA-5 counts fully in the best-checkpoint score, so that a handful
#: of lucky matches never wins
FULL_SCORE_MATCHES = 20.0


def default_validation(cfg: TrainConfig) -> list[dict]:
    """The fixed validation set: ``val_pairs`` pairs with opposite suns, of ``val_crop`` px, from the
    unseen DEM (``data_config.val_seed``)."""
    dcfg = replace(cfg.data_config, crop=cfg.val_crop)
    source = MapPairSource([procedural_maps(dcfg.val_seed, dcfg)], dcfg)
    return validation_pairs(source, cfg.val_pairs, seed=VALIDATION_SEED, azimuth_difference=VALIDATION_AZIMUTH_DEG)


@torch.no_grad()
def validate(model, pairs: list[dict], threshold: float | None = None) -> dict[str, float]:
    """RA-1/RA-5 (fraction of matches within 1 / 5 px of the ground truth, pooled over pairs) and
    mean match count per pair at the model's threshold (or ``threshold``); ``ra5_mnn`` and
    ``matches_mnn`` the same for every mutual nearest neighbour (threshold 0), which shows learning
    before the confidences pass the threshold."""
    was_training = model.training
    model.eval()
    dev = next(model.parameters()).device
    thr = model.config["match"]["thr"] if threshold is None else float(threshold)
    n_ok1 = n_ok5 = n_all = m_ok5 = m_all = 0
    for p in pairs:
        b = collate([p])
        out = model(b.image0.to(dev), b.image1.to(dev), threshold=0.0)
        p0 = out["points0"].cpu().numpy().astype(np.float64)
        p1 = out["points1"].cpu().numpy().astype(np.float64)
        conf = out["confidence"].cpu().numpy()
        if len(p0) == 0:
            continue
        gt1, ok = p["point_map"](p0)
        err = np.linalg.norm(gt1 - p1, axis=1)
        err[~ok] = np.inf
        m_all += len(p0)
        m_ok5 += int((err < RA_LOOSE_PX).sum())
        keep = conf > thr
        n_all += int(keep.sum())
        n_ok1 += int((err[keep] < RA_TIGHT_PX).sum())
        n_ok5 += int((err[keep] < RA_LOOSE_PX).sum())
    model.train(was_training)
    n = max(1, len(pairs))
    return {"ra1": n_ok1 / n_all if n_all else 0.0, "ra5": n_ok5 / n_all if n_all else 0.0,
            "matches": n_all / n, "ra5_mnn": m_ok5 / m_all if m_all else 0.0, "matches_mnn": m_all / n}


def best_score(scores: dict[str, float]) -> float:
    """The number the best checkpoint maximises: RA-5 times the share of
    :data:`FULL_SCORE_MATCHES` matches per pair reached (at most 1)."""
    return scores["ra5"] * min(1.0, scores["matches"] / FULL_SCORE_MATCHES)


def validation_row(step: int, scores: dict[str, float]) -> dict[str, str | int]:
    """The ``val.csv`` row of ``scores`` at ``step`` (fixed decimals)."""
    return {"step": step, "ra1": f"{scores['ra1']:.4f}", "ra5": f"{scores['ra5']:.4f}",
            "matches": f"{scores['matches']:.1f}", "ra5_mnn": f"{scores['ra5_mnn']:.4f}",
            "matches_mnn": f"{scores['matches_mnn']:.1f}"}
