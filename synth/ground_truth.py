"""Ground truth of a pair: where a point of image0 lies in image1, and the sampled
correspondences that a dataset stores with each pair.

Conventions (docs/conventions.md): image points are (x, y) pixels with (0, 0) the centre of the
top-left pixel; correspondences are rows ``(x0, y0, x1, y1)``.

* **ortho** -- ``entry["offset"] = (dx, dy)``: point ``(x, y)`` of image0 is ``(x + dx, y + dy)``
  in image1 (both windows of maps rendered on the same grid, so the offset is a whole number of
  pixels).
* **perspective** -- per camera ``K`` (3x3, pixel-centre origin), ``R`` (3x3, world -> camera) and
  ``position`` (metres, world X east, Y north, Z up); a camera point is ``R @ (X - position)``, its
  +z the viewing direction, and depth files hold that camera-z depth in metres (NaN = no terrain).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import cv2
import numpy as np

# Candidate pool of sample_correspondences: this many candidates per wanted point (and at least
# _MIN_POOL), so points lost to occlusion, image edges or masks are replaced.
_POOL_PER_POINT = 20
_MIN_POOL = 256
# Decimals of a camera in the manifest: K to 1e-10 px, R to 1e-12, position to a micrometre,
# far below what changes a mapped point.
_K_DECIMALS = 10
_R_DECIMALS = 12
_POSITION_DECIMALS = 6


def masked_shadow(shadow: np.ndarray, opening: int = 2) -> np.ndarray:
    """Shadow pixels where correspondences are not sampled: the shadow mask after a binary opening
    with a (2*opening+1)-pixel square, i.e. shadow areas at least that wide ("large" shadows);
    thin slivers and isolated shadow pixels stay usable. ``opening=0`` masks every shadow pixel."""
    mask = np.asarray(shadow, dtype=bool)
    if opening <= 0:
        return mask.copy()
    size = 2 * int(opening) + 1
    kernel = np.ones((size, size), np.uint8)
    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, kernel).astype(bool)


def sample_correspondences(
    map_points: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    shape0: tuple[int, int],
    n: int,
    rng: np.random.Generator,
    exclude0: np.ndarray | None = None,
    exclude1: np.ndarray | None = None,
    shape1: tuple[int, int] | None = None,
) -> np.ndarray:
    """Sample up to ``n`` ground-truth correspondences ``(N, 4)`` rows ``x0, y0, x1, y1``.

    Candidates are pixel centres of image0 (shape ``(H0, W0)``) not in ``exclude0``; each is mapped
    with ``map_points(xy0) -> (xy1, valid)``; kept if valid, inside image1 and its nearest pixel
    of image1 is not in ``exclude1`` (bool (H1, W1), True = masked, e.g. :func:`masked_shadow`).
    """
    h0, w0 = shape0
    h1, w1 = shape1 if shape1 is not None else (exclude1.shape if exclude1 is not None else shape0)
    free = np.ones(h0 * w0, bool) if exclude0 is None else ~np.asarray(exclude0, bool).ravel()
    candidates = np.flatnonzero(free)
    if n <= 0 or candidates.size == 0:
        return np.zeros((0, 4), np.float64)
    pool_size = min(candidates.size, max(_POOL_PER_POINT * n, _MIN_POOL))
    pool = rng.choice(candidates, size=pool_size, replace=False)
    xy0 = np.stack([pool % w0, pool // w0], axis=1).astype(np.float64)
    xy1, valid = map_points(xy0)
    xy1 = np.asarray(xy1, np.float64)
    valid = np.asarray(valid, bool) & np.all(np.isfinite(xy1), axis=1)
    col = np.rint(np.where(valid, xy1[:, 0], 0)).astype(np.int64)
    row = np.rint(np.where(valid, xy1[:, 1], 0)).astype(np.int64)
    valid &= (col >= 0) & (col < w1) & (row >= 0) & (row < h1)
    if exclude1 is not None:
        ex1 = np.asarray(exclude1, bool)
        valid &= ~ex1[np.clip(row, 0, h1 - 1), np.clip(col, 0, w1 - 1)]
    keep = np.flatnonzero(valid)[:n]
    return np.concatenate([xy0[keep], xy1[keep]], axis=1)


@dataclass(frozen=True)
class OrthoMapping:
    """Ortho pair: point (x, y) of image0 is (x + dx, y + dy) of image1 (pixels); valid while it
    lies on image1, whose pixel edges are at -0.5 and size - 0.5."""

    dx: float
    dy: float
    shape1: tuple[int, int]

    def __call__(self, xy0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy0 = np.asarray(xy0, np.float64).reshape(-1, 2)
        xy1 = xy0 + np.array([self.dx, self.dy])
        h1, w1 = self.shape1
        valid = ((xy1[:, 0] >= -0.5) & (xy1[:, 0] < w1 - 0.5)
                 & (xy1[:, 1] >= -0.5) & (xy1[:, 1] < h1 - 0.5))
        return xy1, valid


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera as a manifest stores it: ``K`` (3x3, pixel-centre origin), ``R``
    world->camera, ``position`` (m), image ``width`` x ``height`` px."""

    K: np.ndarray
    R: np.ndarray
    position: np.ndarray
    width: int
    height: int

    @classmethod
    def from_json(cls, d: dict) -> "CameraModel":
        return cls(np.asarray(d["K"], np.float64), np.asarray(d["R"], np.float64),
                   np.asarray(d["position"], np.float64), int(d["width"]), int(d["height"]))

    @classmethod
    def from_camera(cls, camera: Any) -> "CameraModel":
        """From any object with ``K``, ``R``, ``position``, ``width``, ``height``."""
        return cls(np.asarray(camera.K, np.float64), np.asarray(camera.R, np.float64),
                   np.asarray(camera.position, np.float64), int(camera.width), int(camera.height))

    def to_json(self) -> dict:
        return {"K": np.round(self.K, _K_DECIMALS).tolist(), "R": np.round(self.R, _R_DECIMALS).tolist(),
                "position": np.round(self.position, _POSITION_DECIMALS).tolist(),
                "width": self.width, "height": self.height}

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) m -> image points (N, 2) and camera-z depth (N,) m."""
        pc = (np.asarray(points, np.float64).reshape(-1, 3) - self.position) @ self.R.T
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = pc @ self.K.T
            xy = uvw[:, :2] / uvw[:, 2:3]
        return xy, z

    def unproject(self, xy: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Image points (N, 2) with camera-z depth (N,) m -> world points (N, 3) m."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ np.linalg.inv(self.K).T
        pc = rays * np.asarray(depth, np.float64).reshape(-1, 1)
        return pc @ self.R + self.position


def bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Sample ``image`` (H, W) at (x, y) points (pixel-centre origin) bilinearly; NaN outside or
    where any of the four neighbours is NaN."""
    img = np.asarray(image, np.float64)
    h, w = img.shape
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    x, y = xy[:, 0], xy[:, 1]
    out = np.full(len(xy), np.nan)
    inside = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (y >= 0) & (x <= w - 1) & (y <= h - 1)
    xi, yi = x[inside], y[inside]
    x0 = np.minimum(np.floor(xi).astype(np.int64), w - 2 if w > 1 else 0)
    y0 = np.minimum(np.floor(yi).astype(np.int64), h - 2 if h > 1 else 0)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = xi - x0, yi - y0
    out[inside] = (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x1] * fx * (1 - fy)
                   + img[y1, x0] * (1 - fx) * fy + img[y1, x1] * fx * fy)
    return out


@dataclass(frozen=True)
class PerspectiveMapping:
    """Perspective pair: lift image0 points with depth0, project into camera 1, and reject points
    that fall outside image1 or behind terrain seen in depth1 (occlusion check with tolerance
    ``max(abs_tol_m, rel_tol * depth)``)."""

    camera0: CameraModel
    camera1: CameraModel
    depth0: np.ndarray
    depth1: np.ndarray
    # Occlusion tolerance: 1 % of the depth, or 5 m where that is less, the scale of the depth
    # interpolation error on rough terrain at the dataset's ground sampling.
    rel_tol: float = 0.01
    abs_tol_m: float = 5.0

    def __call__(self, xy0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy0 = np.asarray(xy0, np.float64).reshape(-1, 2)
        d0 = bilinear(self.depth0, xy0)
        ok = np.isfinite(d0) & (d0 > 0)
        world = self.camera0.unproject(xy0, np.where(ok, d0, 1.0))
        xy1, z1 = self.camera1.project(world)
        ok &= z1 > 0
        d1 = bilinear(self.depth1, np.where(ok[:, None], xy1, np.nan))
        ok &= np.isfinite(d1) & (np.abs(d1 - z1) <= np.maximum(self.abs_tol_m, self.rel_tol * np.abs(z1)))
        xy1 = np.where(ok[:, None], xy1, np.nan)
        return xy1, ok
