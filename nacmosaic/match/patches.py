"""Square image patches around points, sampled bilinearly at exact sub-pixel positions, for the
full-resolution refinement stage (:mod:`nacmosaic.match.refine`) and its training.

Conventions: points are (x, y) pixels, (0, 0) the centre of the top-left pixel. A patch of side
``P`` samples the image at ``centre + (k - (P - 1) / 2)`` for k = 0 .. P-1 along x (columns) and
y (rows), optionally through a 2 x 2 matrix ``J`` applied to those offsets (a patch of a rotated
or scaled view). Outside the image the border pixel is repeated.
"""

from __future__ import annotations

import numpy as np


def patch_offsets(patch: int) -> np.ndarray:
    """(P,) offsets of a patch's samples from its centre, pixels: ``k - (P - 1) / 2``."""
    return np.arange(patch, dtype=np.float64) - (patch - 1) / 2.0


def extract_patches(image: np.ndarray, centres: np.ndarray, patch: int,
                    jacobians: np.ndarray | None = None) -> np.ndarray:
    """(M, P, P) float32 patches of a 2-D ``image`` centred on ``centres`` (M, 2) (x, y) pixels;
    NaN patches for non-finite centres.

    ``jacobians``: None, one (2, 2) or (M, 2, 2) matrices mapping patch offsets (x, y) to image
    offsets (x, y) (rows of the patch run along y)."""
    img = np.ascontiguousarray(image, np.float32)
    centres = np.asarray(centres, np.float64).reshape(-1, 2)
    finite = np.isfinite(centres).all(axis=1)
    c = np.where(finite[:, None], centres, 0.0)
    if jacobians is None and patch % 2 == 1:
        out = _axis_aligned_patches(img, c, patch)
    else:
        g = patch_offsets(patch)
        gx, gy = np.meshgrid(g, g)                                      # (P, P): x along columns
        offsets = np.stack([gx.ravel(), gy.ravel()])                     # (2, P*P)
        jac = np.broadcast_to(np.eye(2) if jacobians is None else np.asarray(jacobians, np.float64),
                              (len(c), 2, 2))
        moved = jac @ offsets                                            # (M, 2, P*P)
        out = _bilinear(img, c[:, :1] + moved[:, 0], c[:, 1:] + moved[:, 1]).reshape(len(c), patch, patch)
    out[~finite] = np.nan
    return out


def _bilinear(img: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` at float positions (any shape), exact in the positions
    (cv2.remap rounds them to 1/32 px, which a sub-pixel stage cannot afford); outside the image
    the border pixel is repeated."""
    h, w = img.shape
    x = np.clip(xs, 0.0, w - 1.0)
    y = np.clip(ys, 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2) if w > 1 else np.zeros(x.shape, np.int64)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2) if h > 1 else np.zeros(y.shape, np.int64)
    fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    flat = img.ravel()
    i = y0 * w + x0
    dx, dy = (1 if w > 1 else 0), (w if h > 1 else 0)
    top = flat[i] + fx * (flat[i + dx] - flat[i])
    bottom = flat[i + dy] + fx * (flat[i + dy + dx] - flat[i + dy])
    return top + fy * (bottom - top)


def _axis_aligned_patches(img: np.ndarray, c: np.ndarray, patch: int) -> np.ndarray:
    """Odd, unrotated patches at finite centres ``c``: every sample of a patch shares its centre's
    fractional offset, so one gathered (P+1) x (P+1) block and two interpolations per patch give
    it (indices clipped to the image, as border replication does)."""
    half = patch // 2
    base = np.floor(c)
    fx, fy = (c - base).astype(np.float32).T
    k = np.arange(-half, half + 2)
    rows = np.clip(base[:, 1:2].astype(np.int64) + k, 0, img.shape[0] - 1)
    cols = np.clip(base[:, 0:1].astype(np.int64) + k, 0, img.shape[1] - 1)
    block = img.ravel()[rows[:, :, None] * img.shape[1] + cols[:, None, :]]    # (M, P+1, P+1)
    across = block[:, :, :-1] + fx[:, None, None] * (block[:, :, 1:] - block[:, :, :-1])
    return across[:, :-1] + fy[:, None, None] * (across[:, 1:] - across[:, :-1])
