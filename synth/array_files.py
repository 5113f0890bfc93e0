"""Array files of pair datasets and rendered-map caches: uint8 PNG images and masks, and .npy
arrays (depth maps), each written atomically and read back with a :class:`DatasetError` naming the
file when it is missing or unreadable.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from nacbase.atomic import atomic_output
from nacbase.errors import DatasetError, OutputError


def write_png(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write a uint8 (H, W) array, or a bool mask as 0/255, as PNG atomically."""
    arr = np.asarray(array)
    if arr.dtype == bool:
        arr = arr.astype(np.uint8) * 255
    if arr.dtype != np.uint8 or arr.ndim not in (2, 3):
        raise DatasetError(f"{path}: expected a uint8 image, got {arr.dtype} {arr.shape}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr))
    if not ok:
        raise OutputError(f"{path}: PNG encoding failed")
    with atomic_output(path) as tmp:
        tmp.write_bytes(buf.tobytes())


def read_png(path: str | os.PathLike) -> np.ndarray:
    """Read a PNG written by :func:`write_png` (uint8 (H, W))."""
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"{p}: missing dataset file")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{p}: not a readable PNG")
    return img


def write_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write an array as .npy atomically."""
    with atomic_output(path, suffix=".npy") as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.asarray(array), allow_pickle=False)


def read_npy(path: str | os.PathLike) -> np.ndarray:
    """Read a .npy file (no pickles)."""
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"{p}: missing dataset file")
    try:
        return np.load(p, allow_pickle=False)
    except (ValueError, OSError) as err:
        raise DatasetError(f"{p}: not a readable .npy file ({err})") from None
