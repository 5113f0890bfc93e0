"""Training patches for the refinement stage (:mod:`training.refine_model`), cut from the same
rendered anchor and observation maps LoFTR trains on (:mod:`training.sources`).

One draw: a region of an anchor map and the same region of an observation map of the same DEM
(the maps are orthographic and aligned, so a ground point has one pixel position in both), each
region augmented on its own (:func:`training.augment.augment_image`), then ``per_region`` points:
``patch0`` centred on an integer pixel ``p`` of region 0 (LoFTR's image0 points are cell centres,
whole pixels), ``patch1`` centred on ``p + e`` of region 1, where ``e`` stands for the error LoFTR's
fine stage leaves (a mix of a narrow Gaussian and a wide uniform, pixels). The target is ``-e``:
the correction that brings the image1 point back onto ``p``. With probability
``view_change_prob`` patch1 is sampled through a random rotation and scale about its centre (the
frames of a real pair are never exactly aligned); the correction is unchanged by it. Images are
float32 in [0, 1]; points (x, y) pixels, (0, 0) the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nacmosaic.match.patches import extract_patches
from training.augment import NAC_AUGMENT, AugmentConfig, augment_image
from training.refine_model import PATCH
from training.sources import RenderedMaps

#: pixels kept free between the points and the region's edge: a patch, an error and a rotation
EDGE_PX = PATCH


@dataclass(frozen=True)
class RefineDataConfig:
    """Patch sampling settings. ``region``: side of the augmented region (px). ``error_sigma``:
    std (px) of the Gaussian part of the simulated fine-stage error; ``error_wide``: half-width
    (px) of its uniform part, drawn with probability ``wide_prob``. ``same_sun_prob``: share of
    draws whose observation map is the anchor's own sun (only the augmentation differs), so the
    stage learns the exact alignment of look-alike patches. ``lit_prob``: share of points required
    to lie on ground lit in both maps (the rest anywhere, so shadowed patches teach a large
    scale). ``rotation_deg`` / ``scale``: range of the view change of patch1."""

    region: int = 160
    error_sigma: float = 0.7
    error_wide: float = 3.5
    wide_prob: float = 0.4
    same_sun_prob: float = 0.15
    lit_prob: float = 0.85
    view_change_prob: float = 0.3
    rotation_deg: float = 4.0
    scale: tuple[float, float] = (0.95, 1.05)
    augment: AugmentConfig | None = NAC_AUGMENT


def _view_jacobians(rng: np.random.Generator, n: int, cfg: RefineDataConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(turned (n,) bool, jacobians (n, 2, 2))``: which patches get a view change, and its matrix
    (the identity for the others)."""
    turned = rng.random(n) < cfg.view_change_prob
    angle = np.deg2rad(rng.uniform(-cfg.rotation_deg, cfg.rotation_deg, n)) * turned
    scale = 1.0 + (rng.uniform(*cfg.scale, n) - 1.0) * turned
    c, s = np.cos(angle) * scale, np.sin(angle) * scale
    return turned, np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _patches1(image: np.ndarray, points: np.ndarray, turned: np.ndarray, jac: np.ndarray) -> np.ndarray:
    # the unturned majority takes the axis-aligned sampler, several times faster than the general one
    out = extract_patches(image, points, PATCH)
    if turned.any():
        out[turned] = extract_patches(image, points[turned], PATCH, jac[turned])
    return out


def _errors(rng: np.random.Generator, n: int, cfg: RefineDataConfig) -> np.ndarray:
    narrow = rng.normal(0.0, cfg.error_sigma, (n, 2))
    wide = rng.uniform(-cfg.error_wide, cfg.error_wide, (n, 2))
    return np.where(rng.random((n, 1)) < cfg.wide_prob, wide, narrow)


class RefinePatchSource:
    """Random (patch0, patch1, correction) triples from rendered maps (see the module docstring)."""

    def __init__(self, maps: list[RenderedMaps], cfg: RefineDataConfig = RefineDataConfig()) -> None:
        if not maps:
            raise ValueError("refinement patches need at least one rendered map stack")
        self.maps, self.cfg = list(maps), cfg

    def _region_pair(self, rng: np.random.Generator, augment: bool):
        m = self.maps[int(rng.integers(len(self.maps)))]
        a = m.anchor_ids[int(rng.integers(len(m.anchor_ids)))]
        o = a if rng.random() < self.cfg.same_sun_prob else m.observation_ids[int(rng.integers(len(m.observation_ids)))]
        r = self.cfg.region
        h, w = m.images.shape[1:]
        y0, x0 = int(rng.integers(0, h - r + 1)), int(rng.integers(0, w - r + 1))
        im0 = m.images[a, y0:y0 + r, x0:x0 + r].astype(np.float32) / 255.0
        im1 = m.images[o, y0:y0 + r, x0:x0 + r].astype(np.float32) / 255.0
        lit = m.valid[a, y0:y0 + r, x0:x0 + r] & m.valid[o, y0:y0 + r, x0:x0 + r]
        if augment and self.cfg.augment is not None:
            im0, im1 = augment_image(im0, rng, self.cfg.augment), augment_image(im1, rng, self.cfg.augment)
        if rng.random() < 0.5:
            im0, im1 = im1, im0
        return im0, im1, lit

    def _points(self, rng: np.random.Generator, lit: np.ndarray, n: int) -> np.ndarray:
        r = lit.shape[0]
        inner = lit[EDGE_PX:r - EDGE_PX, EDGE_PX:r - EDGE_PX]
        ys, xs = np.nonzero(inner)
        pts = rng.integers(EDGE_PX, r - EDGE_PX, (n, 2)).astype(np.float64)
        if len(xs):
            want = rng.random(n) < self.cfg.lit_prob
            pick = rng.integers(0, len(xs), int(want.sum()))
            pts[want] = np.stack([xs[pick], ys[pick]], -1) + EDGE_PX
        return pts

    def sample(self, rng: np.random.Generator, regions: int, per_region: int,
               augment: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """``(patches (N, 2, P, P) float32, corrections (N, 2) float32 px)``, N = regions * per_region;
        patches not yet normalised."""
        patches, targets = [], []
        for _ in range(regions):
            im0, im1, lit = self._region_pair(rng, augment)
            p = self._points(rng, lit, per_region)
            err = _errors(rng, per_region, self.cfg)
            turned, jac = _view_jacobians(rng, per_region, self.cfg)
            patches.append(np.stack([extract_patches(im0, p, PATCH), _patches1(im1, p + err, turned, jac)], 1))
            targets.append(-err)
        return np.concatenate(patches).astype(np.float32), np.concatenate(targets).astype(np.float32)
