"""View-to-view mapping: where pixels of one perspective view lie in another, through view 0's
depth and both poses, with an occlusion check against view 1's depth.

Image points are ``(x, y)`` pixels with (0, 0) the centre of the top-left pixel; depths are
camera-z metres (NaN = no terrain).
"""

from __future__ import annotations

import math

import numpy as np

from nacbase.errors import InputError
from synth.camera import PinholeCamera
from synth.raycast import bilinear_clamped

# Pixels a projected point may lie outside view 1's border and still count as inside: round-off
# must not drop the border pixels.
_BORDER_TOL_PX = 1e-6


def correspondences(depth0, cam0: PinholeCamera, cam1: PinholeCamera, depth1=None, xy0=None,
                    depth_tol=0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Map pixels of view 0 into view 1 through depth and pose.

    ``depth0`` float (H0, W0) camera-z metres of view 0 (NaN = no terrain); ``xy0`` (N, 2)
    pixels of view 0 (default: every pixel centre with finite depth, row-major), sampled
    bilinearly in ``depth0``. Returns ``(xy0, xy1, visible)``: ``xy1`` (N, 2) pixels in view 1
    (NaN where undefined) and ``visible`` (N,) bool: finite depth, in front of camera 1, inside
    its image, and when ``depth1`` is given not occluded: the depth of view 1 at ``xy1`` agrees
    with the point's camera-1 depth within ``depth_tol`` (relative).
    """
    d0, depth1 = _check_depths(depth0, cam0, cam1, depth1, depth_tol)
    xy0, z0 = _view0_points(d0, cam0, xy0)
    good = np.isfinite(z0)
    xy1 = np.full_like(xy0, np.nan)
    visible = np.zeros(len(xy0), bool)
    if good.any():
        pts = cam0.unproject(xy0[good], z0[good])
        p1, z1 = cam1.project(pts)
        tol = _BORDER_TOL_PX
        vis = ((z1 > 0) & (p1[:, 0] >= -tol) & (p1[:, 0] <= cam1.width - 1 + tol)
               & (p1[:, 1] >= -tol) & (p1[:, 1] <= cam1.height - 1 + tol))
        if depth1 is not None:
            d1 = np.full(len(z1), np.nan)
            d1[vis] = bilinear_clamped(depth1, p1[vis, 0], p1[vis, 1])
            with np.errstate(invalid="ignore"):
                vis &= np.abs(d1 - z1) <= depth_tol * z1
        xy1[good] = p1
        visible[good] = vis
    return xy0, xy1, visible


def _check_depths(depth0, cam0: PinholeCamera, cam1: PinholeCamera, depth1, depth_tol):
    """``(depth0, depth1)`` as float64 arrays matching their cameras (depth1 may be None)."""
    d0 = np.asarray(depth0, dtype=np.float64)
    if d0.shape != (cam0.height, cam0.width):
        raise InputError(f"depth0: shape {d0.shape} does not match camera 0 "
                         f"({cam0.height}, {cam0.width})")
    if depth1 is not None:
        depth1 = np.asarray(depth1, dtype=np.float64)
        if depth1.shape != (cam1.height, cam1.width):
            raise InputError(f"depth1: shape {depth1.shape} does not match camera 1 "
                             f"({cam1.height}, {cam1.width})")
    if not math.isfinite(depth_tol) or depth_tol <= 0:
        raise InputError(f"depth_tol {depth_tol!r}: must be a positive fraction")
    return d0, depth1


def _view0_points(d0: np.ndarray, cam0: PinholeCamera, xy0) -> tuple[np.ndarray, np.ndarray]:
    """``(xy0 (N, 2), depth (N,))``: the given points with their bilinear depth (NaN off the
    image), or every pixel centre with finite depth."""
    if xy0 is None:
        rr, cc = np.nonzero(np.isfinite(d0))
        return np.stack([cc, rr], axis=1).astype(np.float64), d0[rr, cc]
    xy0 = np.asarray(xy0, dtype=np.float64).reshape(-1, 2)
    inside0 = ((xy0[:, 0] >= 0) & (xy0[:, 0] <= cam0.width - 1)
               & (xy0[:, 1] >= 0) & (xy0[:, 1] <= cam0.height - 1))
    return xy0, np.where(inside0, bilinear_clamped(d0, xy0[:, 0], xy0[:, 1]), np.nan)
