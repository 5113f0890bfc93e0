"""On-the-fly training pairs for LoFTR from rendered lunar maps.

Anchor/observation scheme: each pair is a crop of an *anchor* map (sun elevation 2 or 4 deg x
azimuth 0/90/180/270) and a crop of an *observation* map of the same DEM (elevation 0-4 x azimuth
0-330 step 30), the observation crop displaced by a random sub-pixel translation. Maps are rendered
once per DEM (``synth.pairs.render_map_stack``, cached as PNGs) and cropped in memory. Pairs can
also come from a ``synth`` pair dataset directory (ortho or perspective).

All images are float32 in [0, 1]; ``valid`` masks are True where a pixel is inside the data and not
in a large cast shadow (``synth.dataset.masked_shadow``). Points are ``(x, y)`` pixels, (0, 0) the
centre of the top-left pixel of the crop.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import torch
from torch import Tensor

from nacbase.errors import DatasetError, InputError
from training.model import COARSE_STRIDE
from training.supervision import Mapping, coarse_targets

log = logging.getLogger(__name__)

#: numpy mapping of one pair: (N, 2) crop0 points -> ((N, 2) crop1 points, (N,) bool valid)
PointMap = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class AugmentConfig:
    """Photometric augmentation applied independently to each image of a pair: a black level
    (``v -> o + (1 - o) v`` with ``o`` drawn from ``black_level``, with probability
    ``black_level_prob``), gain (multiplier), gamma (exponent on [0, 1] values), Gaussian blur
    (sigma in pixels, with probability ``blur_prob``) and additive Gaussian noise (std in [0, 1]
    units).

    Why the black level: rendered shadows are exactly 0, real ones are not (scattered light,
    noise floor, a resampling kernel's undershoot lifting the stretch), and a model that never saw
    grey shadows matched them poorly (a bicubic-resampled crop against an unresampled one lost
    three quarters of its matches)."""

    black_level: tuple[float, float] = (0.0, 0.1)
    black_level_prob: float = 0.5
    gain: tuple[float, float] = (0.6, 2.0)
    gamma: tuple[float, float] = (0.7, 1.4)
    blur_sigma: tuple[float, float] = (0.3, 1.2)
    blur_prob: float = 0.3
    noise_std: tuple[float, float] = (0.0, 0.02)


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
        """Raise :class:`InputError` for unusable settings."""
        if self.crop % COARSE_STRIDE or self.crop < 4 * COARSE_STRIDE:
            raise InputError(f"--crop {self.crop}: must be a multiple of {COARSE_STRIDE} and at least "
                             f"{4 * COARSE_STRIDE}")
        if not 0.0 <= self.max_offset < 0.9:
            raise InputError(f"max_offset {self.max_offset}: must be in [0, 0.9)")
        if min(self.dem_shape) < self.crop + 2:
            raise InputError(f"DEM shape {self.dem_shape}: smaller than the crop {self.crop}")
        if not self.train_seeds:
            raise InputError("train_seeds: need at least one DEM seed")
        if self.val_seed in self.train_seeds:
            raise InputError(f"val_seed {self.val_seed} is also a training seed; validation must be unseen")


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


def _translation_map(dx: float, dy: float) -> PointMap:
    def apply(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        return xy + np.array([dx, dy]), np.ones(len(xy), bool)

    return apply


# --------------------------------------------------------------------------- augmentation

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


def crop_subpixel(image: np.ndarray, x0: float, y0: float, size: int) -> np.ndarray:
    """``size`` x ``size`` float32 crop whose pixel (0, 0) is at image pixel (x0, y0) (bilinear,
    sub-pixel; border pixels replicated)."""
    centre = (x0 + (size - 1) / 2.0, y0 + (size - 1) / 2.0)
    return cv2.getRectSubPix(np.ascontiguousarray(image, np.float32), (size, size), centre)


# --------------------------------------------------------------------------- map pool

@dataclass
class RenderedMaps:
    """Rendered maps of one DEM: ``images`` uint8 (K, H, W), ``valid`` bool (K, H, W), ``suns`` K
    (azimuth, elevation) degrees, ``anchor_ids``/``observation_ids`` indices into them."""

    images: np.ndarray
    valid: np.ndarray
    suns: list[tuple[float, float]]
    anchor_ids: list[int]
    observation_ids: list[int]
    name: str = ""


def render_maps(dem, cfg: DataConfig, name: str = "") -> RenderedMaps:
    """Render (or read from ``cfg.cache_dir``) the anchor and observation maps of ``dem`` (a
    :class:`synth.dem.Dem`)."""
    from synth.dataset import masked_shadow
    from synth.pairs import render_map_stack
    from synth.render import Sun

    suns = list(dict.fromkeys([*cfg.anchor_suns, *cfg.observation_suns]))
    stack = render_map_stack(dem, [Sun(az, el) for az, el in suns], cache_dir=cfg.cache_dir,
                             description=f"render maps {name}".strip())
    images = np.stack(stack.images)
    valid = np.stack([~masked_shadow(s, cfg.shadow_opening) for s in stack.shadows])
    if getattr(dem, "valid", None) is not None:
        valid &= np.asarray(dem.valid, bool)[None]
    index = {s: k for k, s in enumerate(suns)}
    return RenderedMaps(images, valid, suns, [index[s] for s in cfg.anchor_suns],
                        [index[s] for s in cfg.observation_suns], name)


def procedural_maps(seed: int, cfg: DataConfig) -> RenderedMaps:
    """Generate the procedural DEM of ``seed`` and render its maps."""
    from synth.dem import generate_dem

    dem = generate_dem(tuple(cfg.dem_shape), pixel_size=cfg.pixel_size, seed=int(seed), config=cfg.preset)
    return render_maps(dem, cfg, name=f"seed {seed}")


def dem_file_maps(path: str | os.PathLike, cfg: DataConfig) -> RenderedMaps:
    """Read a DEM file (GeoTIFF, PDS3, ISIS3) and render its maps."""
    from synth.dem_io import read_dem

    dem = read_dem(path)
    if min(dem.shape) < cfg.crop + 2:
        raise InputError(f"{path}: DEM {dem.shape} is smaller than the crop {cfg.crop}")
    return render_maps(dem, cfg, name=Path(path).name)


class MapPairSource:
    """Random anchor/observation crop pairs from one or more :class:`RenderedMaps`."""

    def __init__(self, maps: Sequence[RenderedMaps], cfg: DataConfig):
        if not maps:
            raise DatasetError("training data: no rendered maps")
        self.maps = list(maps)
        self.cfg = cfg

    def sample(self, rng: np.random.Generator, azimuth_difference: float | None = None,
               augment: bool = True, max_azimuth_difference: float = 180.0,
               min_azimuth_difference: float = 0.0) -> dict:
        """One pair as a dict (image0/1 float32 (S, S), valid0/1 bool, point_map, shift, suns, and
        origin0/1: the map pixel (x, y) of each crop's pixel (0, 0)).
        With ``azimuth_difference`` (deg) the observation map is the one whose azimuth differs from
        the anchor's by that much (any elevation); else one whose azimuth differs by
        ``min_azimuth_difference`` to ``max_azimuth_difference`` (each bound is dropped when no
        observation map meets it)."""
        cfg, s = self.cfg, self.cfg.crop
        for _ in range(50):
            m = self.maps[int(rng.integers(len(self.maps)))]
            a = m.anchor_ids[int(rng.integers(len(m.anchor_ids)))]
            obs = m.observation_ids
            if azimuth_difference is not None:
                want = (m.suns[a][0] + azimuth_difference) % 360.0
                obs = [k for k in obs if abs(m.suns[k][0] - want) < 1e-6] or obs
            else:
                if max_azimuth_difference < 180.0:
                    near = [k for k in obs if _az_diff(m.suns[k][0], m.suns[a][0]) <= max_azimuth_difference + 1e-6]
                    obs = near or obs
                if min_azimuth_difference > 0.0:
                    far = [k for k in obs if _az_diff(m.suns[k][0], m.suns[a][0]) >= min_azimuth_difference - 1e-6]
                    obs = far or obs
            o = obs[int(rng.integers(len(obs)))]
            h, w = m.images.shape[1:]
            x0 = int(rng.integers(0, w - s + 1))
            y0 = int(rng.integers(0, h - s + 1))
            lim = cfg.max_offset * s
            x1 = float(np.clip(x0 + rng.uniform(-lim, lim), 0, w - s))
            y1 = float(np.clip(y0 + rng.uniform(-lim, lim), 0, h - s))
            valid0 = m.valid[a, y0:y0 + s, x0:x0 + s]
            valid1 = crop_subpixel(m.valid[o].astype(np.float32), x1, y1, s) > 0.5
            # the shift must leave enough lit overlap for supervision
            dx, dy = x0 - x1, y0 - y1
            n = _count_matches(valid0, valid1, dx, dy)
            if n >= cfg.min_matches:
                break
        im0 = m.images[a, y0:y0 + s, x0:x0 + s].astype(np.float32) / 255.0
        im1 = crop_subpixel(m.images[o].astype(np.float32) / 255.0, x1, y1, s)
        sun0, sun1 = m.suns[a], m.suns[o]
        origins = ((x0, y0), (x1, y1))
        if augment:
            im0 = augment_image(im0, rng, cfg.augment)
            im1 = augment_image(im1, rng, cfg.augment)
            if rng.random() < cfg.swap_prob:
                im0, im1, valid0, valid1, sun0, sun1 = im1, im0, valid1, valid0, sun1, sun0
                dx, dy = -dx, -dy
                origins = origins[::-1]
        return {"image0": im0, "image1": im1, "valid0": valid0, "valid1": valid1,
                "point_map": _translation_map(dx, dy), "shift": (dx, dy), "suns": (sun0, sun1),
                "origin0": origins[0], "origin1": origins[1]}


def _az_diff(a: float, b: float) -> float:
    d = abs(a - b) % 360.0
    return min(d, 360.0 - d)


def _count_matches(valid0: np.ndarray, valid1: np.ndarray, dx: float, dy: float) -> int:
    gt = coarse_targets(lambda p: p + torch.tensor([dx, dy], dtype=p.dtype), valid0.shape,
                        torch.from_numpy(np.ascontiguousarray(valid0))[None],
                        torch.from_numpy(np.ascontiguousarray(valid1))[None])
    return int(gt.b_ids.numel())


class DatasetPairSource:
    """Random crops of the pairs of a ``synth`` pair dataset (ortho or perspective)."""

    def __init__(self, root: str | os.PathLike, cfg: DataConfig):
        from synth.dataset import load_dataset, masked_shadow

        self.ds = load_dataset(root)
        if len(self.ds) == 0:
            raise DatasetError(f"{root}: dataset holds no pairs")
        self.cfg = cfg
        self._masked_shadow = masked_shadow

    def sample(self, rng: np.random.Generator, azimuth_difference: float | None = None,
               augment: bool = True, max_azimuth_difference: float = 180.0,
               min_azimuth_difference: float = 0.0) -> dict:
        """One pair, as :meth:`MapPairSource.sample` (the azimuth options are ignored: the dataset
        fixes its pairs); the crops sit at random places in the dataset's images, the crop of
        image1 near the ground-truth position of crop0's centre."""
        cfg, s = self.cfg, self.cfg.crop
        p = self.ds[int(rng.integers(len(self.ds)))]
        h0, w0 = p.image0.shape
        h1, w1 = p.image1.shape
        if min(h0, w0, h1, w1) < s:
            raise DatasetError(f"{self.ds.root}: pair {p.index} images are smaller than the crop {s}")
        x0, y0 = int(rng.integers(0, w0 - s + 1)), int(rng.integers(0, h0 - s + 1))
        centre = np.array([[x0 + s / 2.0, y0 + s / 2.0]])
        c1, ok = p.map_points(centre)
        if bool(ok[0]):
            x1 = int(np.clip(round(c1[0, 0] - s / 2.0 + rng.uniform(-0.25, 0.25) * s), 0, w1 - s))
            y1 = int(np.clip(round(c1[0, 1] - s / 2.0 + rng.uniform(-0.25, 0.25) * s), 0, h1 - s))
        else:
            x1, y1 = int(rng.integers(0, w1 - s + 1)), int(rng.integers(0, h1 - s + 1))
        valid0 = ~self._masked_shadow(p.shadow0, cfg.shadow_opening)[y0:y0 + s, x0:x0 + s]
        valid1 = ~self._masked_shadow(p.shadow1, cfg.shadow_opening)[y1:y1 + s, x1:x1 + s]
        im0 = p.image0[y0:y0 + s, x0:x0 + s].astype(np.float32) / 255.0
        im1 = p.image1[y1:y1 + s, x1:x1 + s].astype(np.float32) / 255.0
        base = p.map_points

        def point_map(xy: np.ndarray, _x0=x0, _y0=y0, _x1=x1, _y1=y1) -> tuple[np.ndarray, np.ndarray]:
            xy = np.asarray(xy, np.float64).reshape(-1, 2) + np.array([_x0, _y0])
            out, valid = base(xy)
            out = np.asarray(out, np.float64) - np.array([_x1, _y1])
            inside = (out[:, 0] >= -0.5) & (out[:, 0] <= s - 0.5) & (out[:, 1] >= -0.5) & (out[:, 1] <= s - 0.5)
            return out, np.asarray(valid, bool) & inside

        shift = None
        if p.kind == "ortho":
            dx, dy = p.entry["offset"]
            shift = (x0 + float(dx) - x1, y0 + float(dy) - y1)
        if augment:
            im0 = augment_image(im0, rng, cfg.augment)
            im1 = augment_image(im1, rng, cfg.augment)
        sun0 = (p.sun0.azimuth_deg, p.sun0.elevation_deg)
        sun1 = (p.sun1.azimuth_deg, p.sun1.elevation_deg)
        return {"image0": im0, "image1": im1, "valid0": valid0, "valid1": valid1,
                "point_map": point_map, "shift": shift, "suns": (sun0, sun1), "origin0": (x0, y0),
                "origin1": (x1, y1), "pair_index": p.index}


def collate(samples: Sequence[dict]) -> PairBatch:
    """Stack pair dicts into a :class:`PairBatch`."""
    im0 = torch.from_numpy(np.stack([s["image0"] for s in samples]))[:, None].float()
    im1 = torch.from_numpy(np.stack([s["image1"] for s in samples]))[:, None].float()
    v0 = torch.from_numpy(np.stack([s["valid0"] for s in samples]))
    v1 = torch.from_numpy(np.stack([s["valid1"] for s in samples]))
    shifts = [s["shift"] for s in samples]
    shift = None if any(x is None for x in shifts) else torch.tensor(shifts, dtype=torch.float32)
    return PairBatch(im0, im1, v0, v1, [s["point_map"] for s in samples], shift, [s["suns"] for s in samples])


#: sun azimuth difference (deg) from which a training pair counts as hard (see ``hard_fraction``)
HARD_AZIMUTH_DEG = 90.0


def sample_batch(source, rng: np.random.Generator, batch: int, augment: bool = True,
                 max_azimuth_difference: float = 180.0, hard_fraction: float = 0.0) -> PairBatch:
    """``batch`` random pairs from ``source`` (a :class:`MapPairSource` or :class:`DatasetPairSource`),
    sun azimuths at most ``max_azimuth_difference`` deg apart. Each pair is drawn, with probability
    ``hard_fraction``, among observation maps at least :data:`HARD_AZIMUTH_DEG` from the anchor
    (ignored by dataset sources, whose pairs are fixed)."""
    samples = []
    for _ in range(batch):
        kw = {} if max_azimuth_difference >= 180.0 else {"max_azimuth_difference": max_azimuth_difference}
        # draw the coin only when it can matter, so runs without hard pairs keep their random stream
        if hard_fraction > 0.0 and rng.random() < hard_fraction:
            kw["min_azimuth_difference"] = min(HARD_AZIMUTH_DEG, max_azimuth_difference)
        samples.append(source.sample(rng, augment=augment, **kw))
    return collate(samples)


def validation_pairs(source, n: int, seed: int, azimuth_difference: float | None = 180.0) -> list[dict]:
    """A fixed list of ``n`` un-augmented pairs (deterministic by ``seed``), by default with a
    180 deg sun azimuth difference between the two images."""
    rng = np.random.default_rng(seed)
    return [source.sample(rng, azimuth_difference=azimuth_difference, augment=False) for _ in range(n)]


def build_source(cfg: DataConfig, data: str | os.PathLike | None = None,
                 dem: str | os.PathLike | None = None, seeds: Sequence[int] | None = None):
    """The training pair source: a dataset dir, a DEM file, or procedural DEMs of ``seeds``
    (default ``cfg.train_seeds``)."""
    cfg.validate()
    if data is not None and dem is not None:
        raise InputError("--data and --dem: give one of them, not both")
    if data is not None:
        if not Path(data).is_dir():
            raise DatasetError(f"--data {data}: not a dataset directory")
        return DatasetPairSource(data, cfg)
    if dem is not None:
        return MapPairSource([dem_file_maps(dem, cfg)], cfg)
    seeds = cfg.train_seeds if seeds is None else seeds
    return MapPairSource([procedural_maps(s, cfg) for s in seeds], cfg)


def chance_ra(crop: int, k: float = 5.0) -> float:
    """Fraction of a uniformly random point in a crop x crop image that falls within ``k`` px of a
    given point (the RA-k of a matcher that guesses)."""
    return min(1.0, math.pi * k * k / float(crop * crop))
