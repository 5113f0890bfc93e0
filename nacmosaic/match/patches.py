"""Square image patches around points, sampled bilinearly at sub-pixel positions, for the
full-resolution refinement stage (:mod:`nacmosaic.match.refine`) and its training.

Conventions: points are (x, y) pixels, (0, 0) the centre of the top-left pixel. A patch of side
``P`` samples the image at ``centre + (k - (P - 1) / 2)`` for k = 0 .. P-1 along x (columns) and
y (rows), optionally through a 2 x 2 matrix ``J`` applied to those offsets (a patch of a rotated
or scaled view). Outside the image the border pixel is repeated.
"""

from __future__ import annotations

import cv2
import numpy as np

#: patches sampled per cv2.remap call: keeps the map under OpenCV's 32767-row limit for patch sides
#: up to 32
CHUNK = 1000


def patch_offsets(patch: int) -> np.ndarray:
    """(P,) offsets of a patch's samples from its centre, pixels: ``k - (P - 1) / 2``."""
    return np.arange(patch, dtype=np.float64) - (patch - 1) / 2.0


def extract_patches(image: np.ndarray, centres: np.ndarray, patch: int,
                    jacobians: np.ndarray | None = None) -> np.ndarray:
    """(M, P, P) float32 patches of a 2-D ``image`` centred on ``centres`` (M, 2) (x, y) pixels.

    ``jacobians``: None, one (2, 2) or (M, 2, 2) matrices mapping patch offsets (x, y) to image
    offsets (x, y) (rows of the patch run along y)."""
    img = np.ascontiguousarray(image, np.float32)
    centres = np.asarray(centres, np.float64).reshape(-1, 2)
    g = patch_offsets(patch)
    gx, gy = np.meshgrid(g, g)                                         # (P, P): x along columns
    offsets = np.stack([gx.ravel(), gy.ravel()])                        # (2, P*P)
    if jacobians is None:
        dx, dy = np.broadcast_to(offsets[0], (len(centres), patch * patch)), \
            np.broadcast_to(offsets[1], (len(centres), patch * patch))
    else:
        jac = np.broadcast_to(np.asarray(jacobians, np.float64), (len(centres), 2, 2))
        moved = jac @ offsets                                           # (M, 2, P*P)
        dx, dy = moved[:, 0], moved[:, 1]
    xs = (centres[:, :1] + dx).astype(np.float32).reshape(-1, patch)
    ys = (centres[:, 1:] + dy).astype(np.float32).reshape(-1, patch)
    out = np.empty((len(centres) * patch, patch), np.float32)
    rows = CHUNK * patch
    for start in range(0, len(out), rows):
        stop = start + rows
        out[start:stop] = cv2.remap(img, xs[start:stop], ys[start:stop], cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(len(centres), patch, patch)
