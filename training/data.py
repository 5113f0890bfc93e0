"""Training data for LoFTR: its settings, the batch of pairs a step consumes, and batch sampling
(the pair sources live in :mod:`training.sources`, the augmentation in :mod:`training.augment`).

Anchor/observation scheme: each pair is a crop of an *anchor* map (sun elevation 2 or 4 deg x
azimuth 0/90/180/270) and a crop of an *observation* map of the same DEM (elevation 0-4 x azimuth
0-330 step 30), the observation crop displaced by a random sub-pixel translation. Maps are rendered
once per DEM (``synth.pairs.render_map_stack``, cached as PNGs) and cropped in memory. Pairs can
also come from a ``synth`` pair dataset directory (ortho or perspective).

All images are float32 in [0, 1]; ``valid`` masks are True where a pixel is inside the data and not
in a large cast shadow (``synth.ground_truth.masked_shadow``). Points are ``(x, y)`` pixels, (0, 0) the
centre of the top-left pixel of the crop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from nacbase.errors import ParameterError
from training.augment import AugmentConfig
from training.model import COARSE_STRIDE
from training.supervision import Mapping

#: numpy mapping of one pair: (N, 2) crop0 points -> ((N, 2) crop1 points, (N,) bool valid)
PointMap = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]

#: smallest crop side in coarse cells: a smaller crop leaves too few cells to supervise
MIN_CROP_CELLS = 4
#: upper bound (exclusive) of ``max_offset``: crops shifted further barely overlap
MAX_OFFSET_LIMIT = 0.9
#: pixels by which a DEM side must exceed the crop, so the sub-pixel observation crop can move
DEM_MARGIN_PX = 2
#: the largest sun azimuth difference there is (opposite suns): a bound at it constrains nothing
WIDEST_AZIMUTH_DEG = 180.0
#: sun azimuth difference (deg) from which a training pair counts as hard (see ``hard_fraction``)
HARD_AZIMUTH_DEG = 90.0


@dataclass(frozen=True)
class DataConfig:
    """Training data settings.

    ``crop``: square crop side in pixels (multiple of 8). ``max_offset``: largest translation
    between the two crops, as a fraction of ``crop``. ``dem_shape``/``pixel_size``/``preset``/
    ``train_seeds``: procedural DEMs of the training pool (rows, cols; metres per pixel);
    ``val_seed``: the unseen DEM for validation. ``min_matches``: ground-truth coarse matches a pair
    needs (resampled otherwise). Suns are (azimuth, elevation) in degrees.
    """

    crop: int = 256
    max_offset: float = 0.35
    dem_shape: tuple[int, int] = (1024, 1024)
    pixel_size: float = 10.0
    preset: str = "highlands"
    train_seeds: tuple[int, ...] = (1, 2, 3, 4)
    val_seed: int = 1000
    anchor_suns: tuple[tuple[float, float], ...] = tuple((az, el) for el in (2, 4) for az in (0, 90, 180, 270))
    observation_suns: tuple[tuple[float, float], ...] = tuple((az, el) for el in range(0, 5)
                                                               for az in range(0, 360, 30))
    shadow_opening: int = 2
    min_matches: int = 16
    swap_prob: float = 0.5
    augment: AugmentConfig | None = field(default_factory=AugmentConfig)
    cache_dir: str | None = None

    def validate(self) -> None:
        """Raise :class:`ParameterError` naming the first unusable field."""
        if self.crop % COARSE_STRIDE or self.crop < MIN_CROP_CELLS * COARSE_STRIDE:
            raise ParameterError("crop", f"must be a multiple of {COARSE_STRIDE} and at least "
                                 f"{MIN_CROP_CELLS * COARSE_STRIDE} (got {self.crop})")
        if not 0.0 <= self.max_offset < MAX_OFFSET_LIMIT:
            raise ParameterError("max_offset", f"must be in [0, {MAX_OFFSET_LIMIT}) (got {self.max_offset})")
        if min(self.dem_shape) < self.crop + DEM_MARGIN_PX:
            raise ParameterError("dem_shape", f"{tuple(self.dem_shape)} is too small for the crop {self.crop} "
                                 f"(each side needs at least {self.crop + DEM_MARGIN_PX} pixels)")
        if not self.train_seeds:
            raise ParameterError("train_seeds", "needs at least one DEM seed")
        if self.val_seed in self.train_seeds:
            raise ParameterError("val_seed", f"{self.val_seed} is also a training seed; validation must be unseen")


@dataclass
class PairBatch:
    """A batch of B pairs: ``image0``/``image1`` (B, 1, S, S) float32 [0, 1]; ``valid0``/``valid1``
    (B, S, S) bool; ``point_maps`` one numpy mapping per pair (crop0 -> crop1 pixels); ``shift``
    (B, 2) pixels when every pair is a pure translation (else None); ``suns`` per pair
    ((az0, el0), (az1, el1)) degrees."""

    image0: Tensor
    image1: Tensor
    valid0: Tensor
    valid1: Tensor
    point_maps: list[PointMap]
    shift: Tensor | None
    suns: list[tuple[tuple[float, float], tuple[float, float]]]

    @property
    def mapping(self) -> Mapping:
        """Torch mapping (B, N, 2) -> (B, N, 2), NaN where a point has no correspondence."""
        if self.shift is not None:
            shift = self.shift

            def translate(points: Tensor) -> Tensor:
                return points + shift[:, None, :].to(points)

            return translate
        maps = self.point_maps

        def per_pair(points: Tensor) -> Tensor:
            out = torch.full_like(points, float("nan"))
            for b, fn in enumerate(maps):
                xy1, ok = fn(points[b].detach().cpu().numpy().astype(np.float64))
                xy1 = torch.as_tensor(np.asarray(xy1, np.float64), dtype=points.dtype)
                ok = torch.as_tensor(np.asarray(ok, bool))
                out[b][ok] = xy1[ok]
            return out

        return per_pair


def collate(samples: Sequence[dict]) -> PairBatch:
    """Stack pair dicts into a :class:`PairBatch`."""
    im0 = torch.from_numpy(np.stack([s["image0"] for s in samples]))[:, None].float()
    im1 = torch.from_numpy(np.stack([s["image1"] for s in samples]))[:, None].float()
    v0 = torch.from_numpy(np.stack([s["valid0"] for s in samples]))
    v1 = torch.from_numpy(np.stack([s["valid1"] for s in samples]))
    shifts = [s["shift"] for s in samples]
    shift = None if any(x is None for x in shifts) else torch.tensor(shifts, dtype=torch.float32)
    return PairBatch(im0, im1, v0, v1, [s["point_map"] for s in samples], shift, [s["suns"] for s in samples])




def sample_batch(source, rng: np.random.Generator, batch: int, augment: bool = True,
                 max_azimuth_difference: float = WIDEST_AZIMUTH_DEG, hard_fraction: float = 0.0) -> PairBatch:
    """``batch`` random pairs from ``source`` (a :class:`~training.sources.MapPairSource` or
    :class:`~training.sources.DatasetPairSource`),
    sun azimuths at most ``max_azimuth_difference`` deg apart. Each pair is drawn, with probability
    ``hard_fraction``, among observation maps at least :data:`HARD_AZIMUTH_DEG` from the anchor
    (ignored by dataset sources, whose pairs are fixed)."""
    samples = []
    for _ in range(batch):
        kw = {} if max_azimuth_difference >= WIDEST_AZIMUTH_DEG else {"max_azimuth_difference": max_azimuth_difference}
        # draw the coin only when it can matter, so runs without hard pairs keep their random stream
        if hard_fraction > 0.0 and rng.random() < hard_fraction:
            kw["min_azimuth_difference"] = min(HARD_AZIMUTH_DEG, max_azimuth_difference)
        samples.append(source.sample(rng, augment=augment, **kw))
    return collate(samples)


def validation_pairs(source, n: int, seed: int,
                     azimuth_difference: float | None = WIDEST_AZIMUTH_DEG) -> list[dict]:
    """A fixed list of ``n`` un-augmented pairs (deterministic by ``seed``), by default with a
    180 deg sun azimuth difference between the two images."""
    rng = np.random.default_rng(seed)
    return [source.sample(rng, azimuth_difference=azimuth_difference, augment=False) for _ in range(n)]


def chance_ra(crop: int, k: float = 5.0) -> float:
    """Fraction of a uniformly random point in a crop x crop image that falls within ``k`` px of a
    given point (the RA-k of a matcher that guesses)."""
    return min(1.0, math.pi * k * k / float(crop * crop))
