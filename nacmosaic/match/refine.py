"""The full-resolution refinement stage on ONNX Runtime: moves each LoFTR match by the sub-pixel
correction a small network reads from two patches of the working images.

The graph (``refine`` in the model manifest; trained by ``nacmosaic train-refine``, see
:mod:`training.refine_model`) takes ``patches`` (M, 2, P, P) float32, raw working-image values
(it normalises each patch itself): patch 0 centred on the image0 point, patch 1 on the image1
point, both sampled by :func:`~nacmosaic.match.patches.extract_patches`. It returns (M, 3): the
correction (dx, dy) in working-image pixels to add to the image1 point, and ``log_b``, the log of
the Laplace scale (px) the network gives that correction.

A correction is taken only where the network is sure of it (scale at most ``max_scale_px``) and
it stays within ``max_correction_px`` of the fine stage's point; elsewhere (deep shadow, no
texture) the fine stage's point stands. ``iterations`` passes re-sample patch 1 at the corrected
point each time. Points are (x, y) pixels, (0, 0) the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nacbase.errors import ModelError
from nacmosaic.match.options import DEFAULT_REFINE_ITERATIONS as DEFAULT_ITERATIONS
from nacmosaic.match.options import DEFAULT_REFINE_MAX_CORRECTION_PX as DEFAULT_MAX_CORRECTION_PX
from nacmosaic.match.options import DEFAULT_REFINE_MAX_SCALE_PX as DEFAULT_MAX_SCALE_PX
from nacmosaic.match.patches import extract_patches
from nacmosaic.match.runtime import open_session


#: matches per graph run: the runtime keeps the memory of its largest run (about 0.14 MB a match,
#: both patch orders) for the session's life: 7000 matches at once grew the process by 1.0 GB,
#: runs of 1024 by 0.24 GB, runs of 512 by 0.11 GB
MATCHES_PER_RUN = 512


@dataclass(frozen=True)
class RefineResult:
    """``points1`` (M, 2) refined image1 points (px), ``scale`` (M,) the network's Laplace scale
    of the last pass (px; inf where no pass ran), ``accepted`` (M,) bool: the correction was taken."""

    points1: np.ndarray
    scale: np.ndarray
    accepted: np.ndarray


class PatchRefiner:
    """The ``refine`` graph of a model on ONNX Runtime (see the module docstring)."""

    def __init__(self, graph: str | Path, patch: int, max_scale_px: float = DEFAULT_MAX_SCALE_PX,
                 max_correction_px: float = DEFAULT_MAX_CORRECTION_PX, iterations: int = DEFAULT_ITERATIONS,
                 providers: list[str] | None = None) -> None:
        self.patch, self.max_scale_px = int(patch), float(max_scale_px)
        self.max_correction_px, self.iterations = float(max_correction_px), int(iterations)
        self._session = open_session(graph, providers)
        self._input = self._session.get_inputs()[0].name

    def run_graph(self, patches: np.ndarray) -> np.ndarray:
        """(M, 3) graph output for ready patches (M, 2, P, P) float32: (dx, dy) px, log_b."""
        out = self._session.run(None, {self._input: patches})[0]
        if out.shape != (len(patches), 3):
            raise ModelError(f"refinement graph returned shape {out.shape} for {len(patches)} matches")
        return out

    def predict(self, image0: np.ndarray, image1: np.ndarray, points0: np.ndarray, points1: np.ndarray) -> np.ndarray:
        """(M, 3) raw network output for patches at ``points0`` / ``points1``: (dx, dy) px, log_b."""
        parts = []
        for start in range(0, len(points0), MATCHES_PER_RUN):
            stop = start + MATCHES_PER_RUN
            patches = np.stack([extract_patches(image0, points0[start:stop], self.patch),
                                extract_patches(image1, points1[start:stop], self.patch)], 1)
            parts.append(self.run_graph(patches))
        return np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)

    def refine(self, image0: np.ndarray, image1: np.ndarray, points0: np.ndarray, points1: np.ndarray) -> RefineResult:
        """Refine the image1 points of matches (``points0`` -> ``points1``, working-image px)."""
        start = np.asarray(points1, np.float64)
        current = start.copy()
        scale = np.full(len(start), np.inf)
        for _ in range(self.iterations):
            out = self.predict(image0, image1, points0, current).astype(np.float64)
            scale = np.exp(out[:, 2])
            current = current + out[:, :2]
        moved = np.linalg.norm(current - start, axis=1)
        accepted = (scale <= self.max_scale_px) & (moved <= self.max_correction_px) & np.isfinite(current).all(axis=1)
        return RefineResult(np.where(accepted[:, None], current, start), scale, accepted)
