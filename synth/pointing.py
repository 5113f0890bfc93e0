"""Time-varying pointing error of a pushbroom strip: a smooth drift along track plus jitter, as a
per-line displacement ``(dx, dy)`` in image pixels.

Line ``y`` of the image sees the ground that the nominal georeferencing puts at image point
``(x + dx[y], y + dy[y])`` (pixels, pixel-centre origin, x = sample, y = line): the error moves
whole lines (no rotation or scale within a line). Deterministic by seed.

- **Drift**: per axis a random smooth series ``sum_k (a_k cos(pi k t) + b_k sin(pi k t)) / k^2``
  over ``t = y / (lines - 1)`` in [0, 1], ``k = 1 .. DRIFT_TERMS`` (periods of two strip lengths
  down to half of one), scaled so the largest drift magnitude ``hypot(dx, dy)`` over the strip
  is ``drift_px``.
- **Jitter**: per axis ``JITTER_TERMS`` sinusoids with periods drawn log-uniform in
  ``jitter_period_lines`` (lines), random phases and weights, scaled so the RMS over the strip
  of the jitter magnitude ``hypot(jx, jy)`` is ``jitter_px`` (each axis ``jitter_px / sqrt 2``:
  a single sinusoid of amplitude ``jitter_px`` per axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nacbase.errors import ParameterError

#: Drift harmonics per axis: a few, so the drift stays smooth over the strip.
DRIFT_TERMS = 4
#: Sinusoids per axis in the jitter (attitude modes of a few distinct periods).
JITTER_TERMS = 3
# Relative weights of jitter sinusoids, before normalising (none negligible).
_JITTER_WEIGHT_RANGE = (0.5, 1.0)


@dataclass(frozen=True)
class PointingErrorConfig:
    """``drift_px``: largest drift magnitude over the strip (pixels); ``jitter_px``: RMS jitter
    magnitude (pixels); ``jitter_period_lines``: (shortest, longest) jitter period, lines;
    ``seed``: random seed of both."""

    drift_px: float = 30.0
    jitter_px: float = 1.0
    jitter_period_lines: tuple[float, float] = (300.0, 3000.0)
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("drift_px", "jitter_px"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ParameterError(name, f"must be a number of pixels >= 0 (got {v!r})")
        lo, hi = self.jitter_period_lines
        if not (math.isfinite(lo) and math.isfinite(hi) and 2.0 <= lo <= hi):
            raise ParameterError("jitter_period_lines", f"must be MIN,MAX lines with 2 <= MIN <= MAX (got {lo}, {hi})")


@dataclass(frozen=True)
class PointingError:
    """Per-line error of a strip, float64 (lines, 2) pixels ``(dx, dy)``: ``drift`` and
    ``jitter``; ``total`` is their sum. ``jitter_periods``: (2, JITTER_TERMS) lines, per axis."""

    drift: np.ndarray
    jitter: np.ndarray
    jitter_periods: np.ndarray

    @property
    def total(self) -> np.ndarray:
        return self.drift + self.jitter


def pointing_error(lines: int, config: PointingErrorConfig = PointingErrorConfig()) -> PointingError:
    """The seeded pointing error of a strip of ``lines`` lines."""
    if int(lines) != lines or lines < 2:
        raise ParameterError("lines", f"must be an integer >= 2 (got {lines!r})")
    lines = int(lines)
    rng_drift, rng_jitter = (np.random.default_rng(s) for s in np.random.SeedSequence(int(config.seed)).spawn(2))
    y = np.arange(lines, dtype=np.float64)
    t = y / (lines - 1)
    k = np.arange(1, DRIFT_TERMS + 1)[:, None]
    drift = np.empty((lines, 2))
    for axis in range(2):
        a, b = rng_drift.standard_normal((2, DRIFT_TERMS, 1))
        drift[:, axis] = ((a * np.cos(math.pi * k * t) + b * np.sin(math.pi * k * t)) / k ** 2).sum(axis=0)
    peak = np.hypot(drift[:, 0], drift[:, 1]).max()
    drift *= config.drift_px / peak if peak > 0 else 0.0
    lo, hi = config.jitter_period_lines
    periods = np.exp(rng_jitter.uniform(math.log(lo), math.log(hi), (2, JITTER_TERMS)))
    jitter = np.empty((lines, 2))
    for axis in range(2):
        weight = rng_jitter.uniform(*_JITTER_WEIGHT_RANGE, JITTER_TERMS)[:, None]
        phase = rng_jitter.uniform(0.0, 2 * math.pi, JITTER_TERMS)[:, None]
        jitter[:, axis] = (weight * np.sin(2 * math.pi * y[None, :] / periods[axis][:, None] + phase)).sum(axis=0)
    rms = math.sqrt(float(np.mean(jitter[:, 0] ** 2 + jitter[:, 1] ** 2)))
    jitter *= config.jitter_px / rms if rms > 0 else 0.0
    return PointingError(drift=drift, jitter=jitter, jitter_periods=periods)
