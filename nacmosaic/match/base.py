"""The matcher protocol shared by every matcher, and the registry that picks one by name.

Coordinates: image points are (x, y) in pixels with (0, 0) the centre of the top-left pixel
(OpenCV convention); x grows to the right (columns), y grows down (rows).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from nacbase.errors import InputError, ParameterError


@dataclass(frozen=True)
class Matches:
    """Point correspondences between image0 and image1.

    ``points0``, ``points1``: float64 (N, 2) arrays of (x, y) pixel coordinates, pixel-centre
    origin. ``confidence``: float64 (N,) in [0, 1], higher is better. ``info``: free-form
    diagnostics (timings, keypoint counts).
    """

    points0: np.ndarray
    points1: np.ndarray
    confidence: np.ndarray
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("points0", "points1"):
            arr = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1, 2)
            object.__setattr__(self, name, arr)
        conf = np.asarray(self.confidence, dtype=np.float64).reshape(-1)
        object.__setattr__(self, "confidence", conf)
        if not (len(self.points0) == len(self.points1) == len(conf)):
            raise ValueError("Matches arrays must have the same length")

    def __len__(self) -> int:
        return len(self.points0)

    @classmethod
    def empty(cls, **info) -> "Matches":
        z = np.zeros((0, 2))
        return cls(z, z, np.zeros(0), dict(info))

    def subset(self, keep: np.ndarray) -> "Matches":
        """The matches selected by a boolean mask or index array."""
        return Matches(self.points0[keep], self.points1[keep], self.confidence[keep], dict(self.info))

    def scaled(self, scale0: tuple[float, float], scale1: tuple[float, float]) -> "Matches":
        """Map points from a resized working image back to the original pixel grid.

        ``scale0 = (sx, sy)`` is original size / working size for image0 (same for image1).
        Pixel centres map as x_orig = (x_work + 0.5) * sx - 0.5.
        """
        p0 = (self.points0 + 0.5) * np.asarray(scale0) - 0.5
        p1 = (self.points1 + 0.5) * np.asarray(scale1) - 0.5
        return Matches(p0, p1, self.confidence, dict(self.info))


class Matcher(Protocol):
    """Anything that matches two single-band images.

    ``match``: ``image0``, ``image1`` are 2-D arrays (H, W) of any real dtype (matchers normalise
    them); ``mask0``, ``mask1`` optional bool (H, W), True where the pixel is valid (not nodata).
    Returns :class:`Matches` in the input images' pixel coordinates.

    ``grid_shifts``: how many shifted coarse grids the matcher pools (1 for a matcher without a
    coarse grid); the coherence filter scales its neighbourhood by it. ``dense_variant()``: the
    same matcher matching on a denser grid (build's retry of a pair short of inliers), sharing its
    model, or None when it has none (no coarse grid, or already on shifted grids).
    ``capped(max_matches)``: the same matcher returning at most about ``max_matches`` matches a
    call, spread over image0, picked before its costly per-match stages; a matcher that cannot
    pick them early returns itself (all its matches).
    :class:`MatcherBase` gives the defaults of a matcher without a coarse grid.
    """

    name: str
    grid_shifts: int

    def match(self, image0: np.ndarray, image1: np.ndarray,
              mask0: np.ndarray | None = None, mask1: np.ndarray | None = None) -> Matches: ...

    def dense_variant(self) -> "Matcher | None": ...

    def capped(self, max_matches: int) -> "Matcher": ...


class MatcherBase:
    """The :class:`Matcher` defaults of a matcher without a coarse grid: one grid, no dense
    variant, no early cap."""

    name = "matcher"
    grid_shifts = 1

    def dense_variant(self) -> Matcher | None:
        return None

    def capped(self, max_matches: int) -> Matcher:
        return self


def check_options(matcher: str, options: dict, allowed: tuple[str, ...]) -> None:
    """Raise :class:`ParameterError` naming the first of ``options`` that ``matcher`` does not take."""
    for name in options:
        if name not in allowed:
            raise ParameterError(name, f"is not an option of the {matcher} matcher (choose from {', '.join(allowed)})")


MatcherFactory = Callable[..., Matcher]
_REGISTRY: dict[str, MatcherFactory] = {}


def register_matcher(name: str) -> Callable[[MatcherFactory], MatcherFactory]:
    """Decorator: register a matcher factory under ``name``."""

    def deco(factory: MatcherFactory) -> MatcherFactory:
        _REGISTRY[name] = factory
        return factory

    return deco


def available_matchers() -> list[str]:
    """Names accepted by :func:`get_matcher` (besides ``onnx:PATH``)."""
    _load_builtin()
    return sorted(_REGISTRY)


def get_matcher(name: str, **options) -> Matcher:
    """Build a matcher by name: ``sift``, ``loftr`` (bundled ONNX model), ``onnx:PATH`` (an
    exported model file), or any registered name."""
    _load_builtin()
    if name.startswith("onnx:"):
        options = {**options, "model_path": name[len("onnx:"):]}
        name = "loftr"
    if name not in _REGISTRY:
        raise InputError(f"unknown matcher {name!r}; choose one of {', '.join(available_matchers())} or onnx:PATH")
    return _REGISTRY[name](**options)


def _load_builtin() -> None:
    # Importing the modules runs their @register_matcher decorators; kept lazy so that importing
    # this module stays cheap.
    import importlib

    for mod in ("nacmosaic.match.sift", "nacmosaic.match.loftr_onnx"):
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as err:
            if err.name != mod:
                raise


def to_uint8(image: np.ndarray, mask: np.ndarray | None = None,
             percentiles: tuple[float, float] = (0.5, 99.5)) -> np.ndarray:
    """Stretch a single-band image of any dtype to uint8 using robust percentiles of valid pixels.

    Invalid (masked or non-finite) pixels become 0.
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise InputError(f"expected a single-band 2-D image, got shape {img.shape}")
    valid = np.isfinite(img)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    if not valid.any():
        return np.zeros(img.shape, np.uint8)
    lo, hi = np.percentile(img[valid], percentiles)
    if hi <= lo:
        hi = lo + 1.0
    out = np.clip((img - lo) / (hi - lo), 0.0, 1.0) * 255.0
    out[~valid] = 0
    return np.round(out).astype(np.uint8)
