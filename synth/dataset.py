"""Loading a pair dataset: :func:`load_dataset` opens a directory written by :mod:`synth.pairs` or
:mod:`synth.persp_pairs` and yields :class:`PairSample` objects lazily.

The format is :mod:`synth.dataset_manifest`'s; the ground-truth mapping of each pair is
:mod:`synth.ground_truth`'s. Image points are (x, y) pixels with (0, 0) the centre of the top-left
pixel; sun angles are degrees.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from nacbase.errors import DatasetError, NacMosaicError
from synth.array_files import read_npy, read_png
from synth.dataset_manifest import MANIFEST, read_dataset_manifest, read_meta, sun_from_json
from synth.ground_truth import CameraModel, OrthoMapping, PerspectiveMapping
from synth.render import Sun


def _angle_diffs(sun0: Sun, sun1: Sun) -> tuple[float, float]:
    daz = abs(sun0.azimuth_deg - sun1.azimuth_deg) % 360.0
    return min(daz, 360.0 - daz), abs(sun0.elevation_deg - sun1.elevation_deg)


@dataclass(frozen=True)
class PairSample:
    """One pair: uint8 images (H, W), bool shadow masks (True = cast shadow), sun angles, sampled
    correspondences (N, 4) ``x0, y0, x1, y1`` and the ground-truth mapping of image0 points."""

    index: int
    kind: str
    image0: np.ndarray
    image1: np.ndarray
    shadow0: np.ndarray
    shadow1: np.ndarray
    sun0: Sun
    sun1: Sun
    correspondences: np.ndarray
    mapping: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] = field(repr=False)
    entry: dict = field(repr=False, default_factory=dict)

    def map_points(self, xy0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth location in image1 of image0 points: ``(xy1 (N, 2), valid (N,) bool)``;
        invalid where the point leaves image1 (or, for perspective, is occluded / off terrain)."""
        return self.mapping(xy0)

    @property
    def azimuth_difference_deg(self) -> float:
        """Absolute sun azimuth difference, wrapped to 0-180 deg."""
        return _angle_diffs(self.sun0, self.sun1)[0]

    @property
    def elevation_difference_deg(self) -> float:
        """Absolute sun elevation difference (deg)."""
        return _angle_diffs(self.sun0, self.sun1)[1]


class PairDataset:
    """A pair dataset directory read through its manifest; ``ds[i]`` loads pair ``i`` lazily."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.meta = read_meta(self.root)
        self.kind: str = self.meta["kind"]
        self.entries: list[dict] = read_dataset_manifest(self.root / MANIFEST)

    def __len__(self) -> int:
        return len(self.entries)

    def __repr__(self) -> str:
        return f"PairDataset({str(self.root)!r}, kind={self.kind!r}, pairs={len(self)})"

    def _file(self, entry: dict, key: str) -> Path:
        rel = entry.get(key)
        if not isinstance(rel, str) or Path(rel).is_absolute() or ".." in Path(rel).parts:
            raise DatasetError(f"{self.root / MANIFEST}: entry {entry.get('index')} has a bad {key!r} path")
        return self.root / rel

    def _mapping(self, e: dict, shape1: tuple[int, int]) -> Callable:
        if self.kind == "ortho":
            dx, dy = e["offset"]
            return OrthoMapping(float(dx), float(dy), shape1)
        return PerspectiveMapping(
            CameraModel.from_json(e["camera0"]), CameraModel.from_json(e["camera1"]),
            read_npy(self._file(e, "depth0")), read_npy(self._file(e, "depth1")))

    def __getitem__(self, i: int) -> PairSample:
        if not -len(self) <= i < len(self):
            raise IndexError(f"pair {i} out of range for {len(self)} pairs")
        e = self.entries[i]
        try:
            image0, image1 = read_png(self._file(e, "image0")), read_png(self._file(e, "image1"))
            shadow0 = read_png(self._file(e, "shadow0")) > 0
            shadow1 = read_png(self._file(e, "shadow1")) > 0
            sun0, sun1 = sun_from_json(e["sun0"]), sun_from_json(e["sun1"])
            corr = np.asarray(e.get("correspondences", []), np.float64).reshape(-1, 4)
            mapping = self._mapping(e, image1.shape[:2])
        except (KeyError, TypeError, ValueError) as err:
            if isinstance(err, NacMosaicError):
                raise
            raise DatasetError(f"{self.root / MANIFEST}: entry {e.get('index')} is malformed ({err!r})") from None
        return PairSample(int(e["index"]), self.kind, image0, image1, shadow0, shadow1, sun0, sun1,
                          corr, mapping, e)


def load_dataset(path: str | os.PathLike) -> PairDataset:
    """Open a pair dataset directory written by :mod:`synth.pairs` or :mod:`synth.persp_pairs`."""
    return PairDataset(path)
