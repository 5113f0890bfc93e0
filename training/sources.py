"""Training pair sources: rendered map pools of procedural DEMs or a DEM file, and ``synth`` pair
datasets, each drawing one random crop pair at a time (see :mod:`training.data` for the scheme).

Images are float32 in [0, 1]; points are ``(x, y)`` pixels, (0, 0) the centre of the top-left
pixel of the crop; suns are (azimuth, elevation) in degrees.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch

from nacbase.errors import DatasetError, InputError, ParameterError
from training.augment import augment_image
from training.data import DEM_MARGIN_PX, WIDEST_AZIMUTH_DEG, DataConfig, PointMap
from training.supervision import coarse_targets

#: draws of position and shift per pair before the last one is kept despite too few matches
MAX_DRAWS = 50
#: slack (deg) when comparing sun azimuths taken from the config tuples
AZIMUTH_TOL_DEG = 1e-6
#: a pixel of a resampled validity mask is valid when more than this share of its weight is
VALID_SHARE = 0.5
#: dataset pairs: image1's crop sits this fraction of the crop side at most from crop0's mapped
#: centre (so most of crop0 stays in view)
DATASET_JITTER = 0.25


def _translation_map(dx: float, dy: float) -> PointMap:
    def apply(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        return xy + np.array([dx, dy]), np.ones(len(xy), bool)

    return apply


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
    from synth.ground_truth import masked_shadow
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
    if min(dem.shape) < cfg.crop + DEM_MARGIN_PX:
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
               augment: bool = True, max_azimuth_difference: float = WIDEST_AZIMUTH_DEG,
               min_azimuth_difference: float = 0.0) -> dict:
        """One pair as a dict (image0/1 float32 (S, S), valid0/1 bool, point_map, shift, suns, and
        origin0/1: the map pixel (x, y) of each crop's pixel (0, 0)).
        With ``azimuth_difference`` (deg) the observation map is the one whose azimuth differs from
        the anchor's by that much (any elevation); else one whose azimuth differs by
        ``min_azimuth_difference`` to ``max_azimuth_difference`` (each bound is dropped when no
        observation map meets it)."""
        cfg, s = self.cfg, self.cfg.crop
        for _ in range(MAX_DRAWS):
            m = self.maps[int(rng.integers(len(self.maps)))]
            a = m.anchor_ids[int(rng.integers(len(m.anchor_ids)))]
            obs = _observations(m, a, azimuth_difference, min_azimuth_difference, max_azimuth_difference)
            o = obs[int(rng.integers(len(obs)))]
            h, w = m.images.shape[1:]
            x0 = int(rng.integers(0, w - s + 1))
            y0 = int(rng.integers(0, h - s + 1))
            lim = cfg.max_offset * s
            x1 = float(np.clip(x0 + rng.uniform(-lim, lim), 0, w - s))
            y1 = float(np.clip(y0 + rng.uniform(-lim, lim), 0, h - s))
            valid0 = m.valid[a, y0:y0 + s, x0:x0 + s]
            valid1 = crop_subpixel(m.valid[o].astype(np.float32), x1, y1, s) > VALID_SHARE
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


def _observations(m: RenderedMaps, anchor: int, azimuth_difference: float | None, min_difference: float,
                  max_difference: float) -> list[int]:
    """Observation maps of ``m`` that may pair with map ``anchor`` (see :meth:`MapPairSource.sample`)."""
    obs = m.observation_ids
    az = m.suns[anchor][0]
    if azimuth_difference is not None:
        want = (az + azimuth_difference) % 360.0
        return [k for k in obs if abs(m.suns[k][0] - want) < AZIMUTH_TOL_DEG] or obs
    if max_difference < WIDEST_AZIMUTH_DEG:
        obs = [k for k in obs if _az_diff(m.suns[k][0], az) <= max_difference + AZIMUTH_TOL_DEG] or obs
    if min_difference > 0.0:
        obs = [k for k in obs if _az_diff(m.suns[k][0], az) >= min_difference - AZIMUTH_TOL_DEG] or obs
    return obs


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
        from synth.dataset import load_dataset
        from synth.ground_truth import masked_shadow

        self.ds = load_dataset(root)
        if len(self.ds) == 0:
            raise DatasetError(f"{root}: dataset holds no pairs")
        self.cfg = cfg
        self._masked_shadow = masked_shadow

    def sample(self, rng: np.random.Generator, azimuth_difference: float | None = None,
               augment: bool = True, max_azimuth_difference: float = WIDEST_AZIMUTH_DEG,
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
            x1 = int(np.clip(round(c1[0, 0] - s / 2.0 + rng.uniform(-DATASET_JITTER, DATASET_JITTER) * s),
                             0, w1 - s))
            y1 = int(np.clip(round(c1[0, 1] - s / 2.0 + rng.uniform(-DATASET_JITTER, DATASET_JITTER) * s),
                             0, h1 - s))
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


def build_source(cfg: DataConfig, data: str | os.PathLike | None = None,
                 dem: str | os.PathLike | None = None, seeds: Sequence[int] | None = None):
    """The training pair source: a dataset dir, a DEM file, or procedural DEMs of ``seeds``
    (default ``cfg.train_seeds``)."""
    cfg.validate()
    if data is not None and dem is not None:
        raise ParameterError("dem", "cannot be combined with data: train on a dataset or on a DEM, not both")
    if data is not None:
        if not Path(data).is_dir():
            raise ParameterError("data", f"{data} is not a dataset directory")
        return DatasetPairSource(data, cfg)
    if dem is not None:
        return MapPairSource([dem_file_maps(dem, cfg)], cfg)
    seeds = cfg.train_seeds if seeds is None else seeds
    return MapPairSource([procedural_maps(s, cfg) for s in seeds], cfg)
