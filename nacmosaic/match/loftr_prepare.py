"""Image preparation for LoFTR: any dtype is stretched to 8 bits
(:func:`~nacmosaic.match.base.to_uint8`), each image is resized so its longest side is at most
``max_size`` with sides multiples of the coarse stride, and the two are zero-padded (bottom,
right) to one shape, since the graphs take equal shapes; padded and masked pixels never match.
:func:`shift_pair` moves both images by part of a cell, for the shifted coarse grids.

Coordinates: (x, y) pixels of the working image, (0, 0) the centre of the top-left pixel;
``scale = (sx, sy)`` = original / working size (:meth:`~nacmosaic.match.base.Matches.scaled`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from nacbase.errors import InputError, ParameterError
from nacmosaic.match.base import to_uint8
from nacmosaic.match.options import DEFAULT_MAX_SIZE


def working_size(height: int, width: int, max_size: int, stride: int = 8) -> tuple[int, int]:
    """(height, width) of the working image: the longest side at most ``max_size`` pixels, both
    sides rounded down to a multiple of ``stride``, the aspect ratio kept otherwise.

    Raises :class:`InputError` when a side would be smaller than one stride.
    """
    if max_size < stride:
        raise ParameterError("max_size", f"{max_size} is smaller than the model's stride ({stride} px)")
    scale = min(1.0, max_size / max(height, width))
    h = int(np.floor(height * scale / stride)) * stride
    w = int(np.floor(width * scale / stride)) * stride
    if h < stride or w < stride:
        raise InputError(f"image of {width}x{height} pixels is smaller than the model's stride ({stride} px)")
    return h, w


@dataclass(frozen=True)
class PreparedPair:
    """Two images at working size, padded to one common shape (the model takes equal shapes).

    ``tensor0``, ``tensor1``: float32 (1, 1, H, W) in [0, 1], zero-padded at the bottom and right.
    ``valid0``, ``valid1``: bool (H, W), False on padding and masked pixels. ``extent0``,
    ``extent1``: (rows, cols) of coarse cells covered by each image (border removal is measured from
    them). ``scale0``, ``scale1``: (sx, sy) = original / working size, for :meth:`Matches.scaled`.
    """

    tensor0: np.ndarray
    tensor1: np.ndarray
    valid0: np.ndarray
    valid1: np.ndarray
    extent0: tuple[int, int]
    extent1: tuple[int, int]
    scale0: tuple[float, float]
    scale1: tuple[float, float]
    grid: tuple[int, int]  # (rows, cols) of the padded coarse grid; cell indices are row-major over it


def _resize_one(image, mask, which: str, size_hw: tuple[int, int] | None, max_size: int, stride: int):
    img = np.asarray(image)
    if img.ndim != 2:
        raise InputError(f"{which}: expected a single-band 2-D image, got shape {img.shape}")
    h, w = img.shape
    if h < stride or w < stride:
        raise InputError(f"{which}: image of {w}x{h} pixels is smaller than the model's stride ({stride} px)")
    hw, ww = size_hw or working_size(h, w, max_size, stride)
    m = None
    if mask is not None:
        m = np.asarray(mask, bool)
        if m.shape != (h, w):
            raise InputError(f"{which}: mask shape {m.shape} differs from the image's {(h, w)}")
    img8 = to_uint8(img, m)
    valid = np.ones((hw, ww), bool) if m is None else m
    if (hw, ww) != (h, w):
        interp = cv2.INTER_AREA if hw * ww < h * w else cv2.INTER_LINEAR
        img8 = cv2.resize(img8, (ww, hw), interpolation=interp)
        if m is not None:
            valid = cv2.resize(m.astype(np.uint8), (ww, hw), interpolation=cv2.INTER_NEAREST).astype(bool)
    return img8, valid, (w / ww, h / hw)


def prepare_pair(image0, image1, mask0=None, mask1=None, max_size: int = DEFAULT_MAX_SIZE, stride: int = 8,
                 fixed_hw: tuple[int, int] | None = None) -> PreparedPair:
    """Normalise (any dtype -> [0, 1] via :func:`to_uint8`), resize to the working size and pad two
    single-band images to one shape. ``fixed_hw``: resize both to exactly this (H, W) instead (for
    graphs exported with static shapes)."""
    a, va, sa = _resize_one(image0, mask0, "image0", fixed_hw, max_size, stride)
    b, vb, sb = _resize_one(image1, mask1, "image1", fixed_hw, max_size, stride)
    h, w = max(a.shape[0], b.shape[0]), max(a.shape[1], b.shape[1])

    def pad(img8, valid):
        t = np.zeros((1, 1, h, w), np.float32)
        t[0, 0, : img8.shape[0], : img8.shape[1]] = img8.astype(np.float32) / 255.0
        v = np.zeros((h, w), bool)
        v[: valid.shape[0], : valid.shape[1]] = valid
        return t, v

    t0, v0 = pad(a, va)
    t1, v1 = pad(b, vb)
    ext0 = (a.shape[0] // stride, a.shape[1] // stride)
    ext1 = (b.shape[0] // stride, b.shape[1] // stride)
    return PreparedPair(t0, t1, v0, v1, ext0, ext1, sa, sb, (h // stride, w // stride))


def shift_pair(pair: PreparedPair, shift: tuple[int, int], stride: int = 8) -> PreparedPair:
    """``pair`` with both images cropped by ``shift`` = (sx, sy) pixels at the left and top and
    zero-padded back to the same shape, so the coarse grid samples both sx px further right and sy
    px further down (a point (x, y) of the result is (x + sx, y + sy) of ``pair``'s images; the
    uncovered strip is padding, never matched). (0, 0) returns ``pair``."""
    sx, sy = shift
    if sx == 0 and sy == 0:
        return pair

    def crop(t, v):
        t2 = np.zeros_like(t)
        t2[..., : t.shape[2] - sy, : t.shape[3] - sx] = t[..., sy:, sx:]
        v2 = np.zeros_like(v)
        v2[: v.shape[0] - sy, : v.shape[1] - sx] = v[sy:, sx:]
        return t2, v2

    def extent(ext):
        # cells still wholly inside the image once the shifted-out pixels are gone
        return ((ext[0] * stride - sy) // stride, (ext[1] * stride - sx) // stride)

    t0, v0 = crop(pair.tensor0, pair.valid0)
    t1, v1 = crop(pair.tensor1, pair.valid1)
    return PreparedPair(t0, t1, v0, v1, extent(pair.extent0), extent(pair.extent1), pair.scale0, pair.scale1,
                        pair.grid)
