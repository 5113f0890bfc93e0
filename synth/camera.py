"""Pinhole camera over a DEM: intrinsics, pose from attitude angles, projection and view rays.

World frame of a DEM (metres): X east = ``col * pixel_size``, Y north = ``-row * pixel_size``,
Z up = height. Camera frame (OpenCV): x right, y down, z forward along the optical axis; ``depth``
is camera z in metres. Image points are ``(x, y)`` pixels with (0, 0) the centre of the top-left
pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nacbase.errors import InputError

# World ENU -> NED (north, east, down) and body (forward, right, down) -> camera (x, y, z).
_ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_BODY_TO_CAM = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
# R R^T may differ from the identity by this much (round-off of a composed or stored rotation).
_ROTATION_ATOL = 1e-6


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """Pinhole camera. ``K`` 3x3 intrinsics (pixel-centre convention, principal point
    ``((W-1)/2, (H-1)/2)`` for :meth:`from_pose`), ``R`` 3x3 rotation world -> camera,
    ``position`` (3,) camera centre in world metres; a world point X maps to camera
    ``R @ (X - position)``."""

    K: np.ndarray
    R: np.ndarray
    position: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        K, R, c = (np.asarray(v, dtype=np.float64) for v in (self.K, self.R, self.position))
        if K.shape != (3, 3) or R.shape != (3, 3) or c.shape != (3,):
            raise InputError(f"camera: K and R must be 3x3 and position (3,), got {K.shape}, "
                             f"{R.shape}, {c.shape}")
        if not (np.all(np.isfinite(K)) and np.all(np.isfinite(R)) and np.all(np.isfinite(c))):
            raise InputError("camera: K, R and position must be finite")
        if not np.allclose(R @ R.T, np.eye(3), atol=_ROTATION_ATOL) or np.linalg.det(R) < 0:
            raise InputError("camera: R must be a proper rotation matrix")
        if int(self.width) < 1 or int(self.height) < 1:
            raise InputError(f"camera: image size {self.width}x{self.height} must be positive")
        object.__setattr__(self, "K", _readonly(K))
        object.__setattr__(self, "R", _readonly(R))
        object.__setattr__(self, "position", _readonly(c))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @classmethod
    def from_pose(cls, position, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, hfov_deg=100.0,
                  width=640, height=480) -> "PinholeCamera":
        """Camera from a position (world metres) and attitude in degrees.

        Zero attitude is nadir: looking straight down, image up = north, image right = east.
        The attitude is the aerospace Z-Y-X sequence on a body frame (forward = image up,
        right = image right, down = optical axis): first ``yaw`` about the vertical, clockwise
        seen from above (yaw 90: image up = east), then ``pitch`` about the body right axis
        (positive tilts the optical axis forward, towards image up), then ``roll`` about the
        body forward axis (positive tilts the optical axis towards image left). Square pixels,
        ``fx = fy = (width / 2) / tan(hfov / 2)``.
        """
        hfov = float(hfov_deg)
        if not 0.0 < hfov < 180.0:
            raise InputError(f"hfov_deg {hfov_deg!r}: must be between 0 and 180 degrees")
        w, h = int(width), int(height)
        if w < 1 or h < 1:
            raise InputError(f"camera image size {width}x{height}: must be positive")
        f = (w / 2.0) / math.tan(math.radians(hfov) / 2.0)
        K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
        y, p, r = (math.radians(float(a)) for a in (yaw_deg, pitch_deg, roll_deg))
        rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
        ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
        rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
        body_to_ned = rz @ ry @ rx
        R = _BODY_TO_CAM @ body_to_ned.T @ _ENU_TO_NED
        pos = np.asarray(position, dtype=np.float64)
        if pos.shape != (3,):
            raise InputError(f"camera position: expected (x, y, z) metres, got shape {pos.shape}")
        return cls(K, R, pos, w, h)

    def project(self, points_world) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) metres -> (xy (N, 2) pixels, depth (N,) camera z metres).
        Points behind the camera (depth <= 0) get NaN pixels."""
        p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3) - self.position
        R, K = self.R, self.K
        pc = [R[i, 0] * p[:, 0] + R[i, 1] * p[:, 1] + R[i, 2] * p[:, 2] for i in range(3)]
        z = pc[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = [K[i, 0] * pc[0] + K[i, 1] * pc[1] + K[i, 2] * pc[2] for i in range(3)]
            xy = np.stack([uv[0] / uv[2], uv[1] / uv[2]], axis=1)
        xy[~(z > 0)] = np.nan
        return xy, z

    def unproject(self, xy, depth) -> np.ndarray:
        """Pixels (N, 2) with camera-z depths (N,) metres -> world points (N, 3) metres."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        d = np.asarray(depth, dtype=np.float64).reshape(-1)
        rays = self.ray_directions(xy)
        return self.position + rays * d[:, None]

    def ray_directions(self, xy=None) -> np.ndarray:
        """World vectors (N, 3) per unit camera depth through pixels ``xy`` (N, 2); all pixel
        centres in row-major order when ``xy`` is None. ``position + depth * ray`` is the point
        at that depth."""
        if xy is None:
            yy, xx = np.mgrid[0:self.height, 0:self.width]
            xy = np.stack([xx.ravel(), yy.ravel()], axis=1)
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        kinv = np.linalg.inv(self.K)
        # Explicit 3x3 products: BLAS matmul on (N, 3) arrays is slow under thread contention.
        cam = [kinv[i, 0] * xy[:, 0] + kinv[i, 1] * xy[:, 1] + kinv[i, 2] for i in range(3)]
        cam = [c / cam[2] for c in cam]
        rt = self.R.T
        return np.stack([rt[i, 0] * cam[0] + rt[i, 1] * cam[1] + rt[i, 2] * cam[2]
                         for i in range(3)], axis=1)

    def as_dict(self) -> dict:
        """Plain JSON-ready dict (K, R, position as nested lists, width, height)."""
        return {"K": self.K.tolist(), "R": self.R.tolist(), "position": self.position.tolist(),
                "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict) -> "PinholeCamera":
        """Inverse of :meth:`as_dict`."""
        try:
            return cls(np.asarray(d["K"]), np.asarray(d["R"]), np.asarray(d["position"]),
                       int(d["width"]), int(d["height"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"camera record: missing or malformed field ({exc})") from None
