"""Photometric augmentation of training crops: black level, gain, gamma, blur and noise, drawn
independently for each image of a pair. Images are float32 in [0, 1]; sigmas are in pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class AugmentConfig:
    """Photometric augmentation applied independently to each image of a pair: a black level
    (``v -> o + (1 - o) v`` with ``o`` drawn from ``black_level``, with probability
    ``black_level_prob``), gain (multiplier), gamma (exponent on [0, 1] values), Gaussian blur
    (sigma in pixels, with probability ``blur_prob``) and additive Gaussian noise (std in [0, 1]
    units).

    Why the black level: rendered shadows are exactly 0, real ones are not (scattered light,
    noise floor, a resampling kernel's undershoot lifting the stretch), and a model that never saw
    grey shadows matched them poorly."""

    black_level: tuple[float, float] = (0.0, 0.1)
    black_level_prob: float = 0.5
    gain: tuple[float, float] = (0.6, 2.0)
    gamma: tuple[float, float] = (0.7, 1.4)
    blur_sigma: tuple[float, float] = (0.3, 1.2)
    blur_prob: float = 0.3
    noise_std: tuple[float, float] = (0.0, 0.02)


def augment_image(image: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig | None) -> np.ndarray:
    """Photometric augmentation of one float32 [0, 1] image (see :class:`AugmentConfig`)."""
    if cfg is None:
        return image
    out = image
    if rng.random() < cfg.black_level_prob:
        o = np.float32(rng.uniform(*cfg.black_level))
        out = o + (np.float32(1.0) - o) * out
    out = out * np.float32(rng.uniform(*cfg.gain))
    np.clip(out, 0.0, 1.0, out=out)
    out = out ** np.float32(rng.uniform(*cfg.gamma))
    if rng.random() < cfg.blur_prob:
        out = cv2.GaussianBlur(out, (0, 0), float(rng.uniform(*cfg.blur_sigma)))
    std = float(rng.uniform(*cfg.noise_std))
    if std > 0:
        out = out + rng.normal(0.0, std, out.shape).astype(np.float32)
    return np.clip(out, 0.0, 1.0).astype(np.float32, copy=False)
