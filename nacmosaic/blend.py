"""Blending strategies, picked by name from :data:`BLENDERS`.

A blender is a callable ``blend(values, weights) -> (out, valid)``: ``values`` and ``weights`` are
lists of float32 (H, W) arrays, one per frame covering the tile; a weight is 0 where that frame
has no valid pixel and larger where its pixel should win (far from its edges, not in shadow).
It returns the blended float32 (H, W) tile and a bool mask (True where any frame was valid).
Its ``halo`` attribute is how many pixels of context it needs around a tile so that tiled
output equals untiled output; ``align`` is the lattice tile origins must sit on.
"""

from __future__ import annotations

from typing import Callable, Protocol, Sequence

import cv2
import numpy as np

from nacbase.errors import ParameterError


class Blender(Protocol):
    halo: int
    align: int

    def __call__(self, values: Sequence[np.ndarray], weights: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]: ...


BLENDERS: dict[str, Callable[[], Blender]] = {}

#: multiband halo in units of its coarsest pixel (2**levels): the pyramid filters reach this far
MULTIBAND_HALO_CELLS = 4
#: guards divisions by a pyramid weight that vanishes away from every seam
_MIN_NORM = 1e-6
#: a push-pull mask weight this close to 1 counts as fully valid
_FULL_WEIGHT = 0.999


def register_blender(name: str):
    """Decorator: register a blender factory under ``name``."""

    def deco(factory):
        BLENDERS[name] = factory
        return factory

    return deco


def get_blender(name: str, **options) -> Blender:
    """The blender registered as ``name``, made with ``options``."""
    if name not in BLENDERS:
        raise ParameterError("blend", f"{name!r}: choose one of {', '.join(sorted(BLENDERS))}")
    return BLENDERS[name](**options)


def _winner(weights: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    stack = np.stack(weights)
    return np.argmax(stack, axis=0), stack.max(axis=0) > 0


class NoBlend:
    """Each output pixel comes from the frame with the largest weight (a hard seam)."""

    halo = 0
    align = 1

    def __call__(self, values, weights):
        if not values:
            raise ValueError("no frames to blend")
        idx, valid = _winner(weights)
        out = np.take_along_axis(np.stack(values), idx[None], axis=0)[0]
        return np.where(valid, out, 0.0).astype(np.float32), valid


class Feather:
    """Weighted average of the overlapping frames (weights ramp up away from frame edges)."""

    halo = 0
    align = 1

    def __call__(self, values, weights):
        if not values:
            raise ValueError("no frames to blend")
        num = np.zeros(values[0].shape, np.float64)
        den = np.zeros(values[0].shape, np.float64)
        for v, w in zip(values, weights):
            num += v * w
            den += w
        valid = den > 0
        out = np.where(valid, num / np.where(valid, den, 1.0), 0.0)
        return out.astype(np.float32), valid


class Multiband:
    """Laplacian-pyramid blending (Burt and Adelson) along hard seams chosen by weight: fine
    detail switches sharply at the seam, brightness differences fade over ~2**levels pixels.
    The band-pass sum can ring past every input at a sharp edge (negative I/F beside a bright
    rim), so each output pixel is clamped to the range the frames take within the blend's reach
    of it (:func:`clamp_to_inputs`, radius ``2**levels`` px): a bound per pixel alone would cut
    the brightness transition off where a frame's coverage ends and leave a seam there."""

    def __init__(self, levels: int = 5) -> None:
        self.levels = int(levels)
        self.align = 2 ** self.levels
        self.halo = MULTIBAND_HALO_CELLS * 2 ** self.levels

    def __call__(self, values, weights):
        if not values:
            raise ValueError("no frames to blend")
        idx, valid = _winner(weights)
        shape = values[0].shape
        levels = min(self.levels, int(np.log2(max(min(shape), 2))) - 1)
        levels = max(levels, 0)
        acc = None
        norm = None
        for k, (v, w) in enumerate(zip(values, weights)):
            seam = ((idx == k) & valid).astype(np.float32)
            if not seam.any():
                continue  # its pyramid weight would be zero everywhere
            filled = fill_invalid(v, w > 0)
            lap = laplacian_pyramid(filled, levels)
            gauss = gaussian_pyramid(seam, levels)
            if acc is None:
                acc = [np.zeros_like(x, np.float64) for x in lap]
                norm = [np.zeros_like(x, np.float64) for x in lap]
            for lvl in range(levels + 1):
                acc[lvl] += lap[lvl] * gauss[lvl]
                norm[lvl] += gauss[lvl]
        if acc is None:
            return np.zeros(shape, np.float32), valid
        bands = [a / np.maximum(n, _MIN_NORM) for a, n in zip(acc, norm)]
        out = clamp_to_inputs(collapse(bands), values, weights, radius=2 ** levels)
        return np.where(valid, out, 0.0).astype(np.float32), valid


def clamp_to_inputs(out: np.ndarray, values: Sequence[np.ndarray], weights: Sequence[np.ndarray],
                    radius: int = 0) -> np.ndarray:
    """``out`` limited, pixel by pixel, to the smallest and largest of the ``values`` that frames
    with weight > 0 take within ``radius`` pixels (a square window) of it; pixels no frame covers
    within that reach are left as they are."""
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    lo = np.full(out.shape, np.inf, np.float32)
    hi = np.full(out.shape, -np.inf, np.float32)
    for v, w in zip(values, weights):
        inside = w > 0
        if not inside.any():
            continue
        v = np.asarray(v, np.float32)
        low = np.where(inside, v, np.float32(np.inf))
        high = np.where(inside, v, np.float32(-np.inf))
        if radius > 0:
            low = cv2.erode(low, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
            high = cv2.dilate(high, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf)
        np.minimum(lo, low, out=lo)
        np.maximum(hi, high, out=hi)
    covered = lo <= hi
    # np.clip with array bounds, in place and only where covered (lo <= hi there): the same
    # numbers, without its slow path and the temporaries
    clamped = np.array(out, copy=True)
    np.maximum(clamped, lo, out=clamped, where=covered)
    np.minimum(clamped, hi, out=clamped, where=covered)
    return clamped


def _down(img: np.ndarray) -> np.ndarray:
    return cv2.pyrDown(img, borderType=cv2.BORDER_REFLECT101)


def _up(img: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    return cv2.pyrUp(img, dstsize=(shape[1], shape[0]), borderType=cv2.BORDER_REFLECT101)


def gaussian_pyramid(img: np.ndarray, levels: int) -> list[np.ndarray]:
    """[img, down(img), ...], ``levels + 1`` float32 arrays."""
    pyr = [np.asarray(img, np.float32)]
    for _ in range(levels):
        pyr.append(_down(pyr[-1]))
    return pyr


def laplacian_pyramid(img: np.ndarray, levels: int) -> list[np.ndarray]:
    """Band-pass levels plus the coarsest Gaussian level; :func:`collapse` inverts it exactly."""
    gauss = gaussian_pyramid(img, levels)
    lap = [gauss[k] - _up(gauss[k + 1], gauss[k].shape) for k in range(levels)]
    lap.append(gauss[-1])
    return lap


def collapse(pyr: Sequence[np.ndarray]) -> np.ndarray:
    out = np.asarray(pyr[-1], np.float32)
    for band in reversed(pyr[:-1]):
        out = _up(out.astype(np.float32), band.shape) + band
    return out


def fill_invalid(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid pixels with a smooth extension of the valid ones (pyramid push-pull), so a
    frame's edge does not ring into its neighbours' side of a seam."""
    v = np.where(valid, values, 0.0).astype(np.float32)
    if valid.all() or not valid.any():
        return v
    m = valid.astype(np.float32)
    stack = [(v, m)]
    while min(stack[-1][0].shape) > 2 and stack[-1][1].min() == 0:
        sv, sm = stack[-1]
        stack.append((_down(sv * sm), _down(sm)))
        stack[-1] = (stack[-1][0] / np.maximum(stack[-1][1], _MIN_NORM), stack[-1][1])
    out = stack[-1][0]
    for sv, sm in reversed(stack[:-1]):
        up = _up(out, sv.shape)
        out = np.where(sm > 0, np.where(sm >= _FULL_WEIGHT, sv, sm * sv + (1 - sm) * up), up)
    return np.where(valid, values, out).astype(np.float32)


register_blender("none")(NoBlend)
register_blender("feather")(Feather)
register_blender("multiband")(Multiband)
