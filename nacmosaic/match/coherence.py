"""Motion-coherence filter: drop matches whose displacement disagrees with their neighbours'.

Two frames of the same ground differ by a displacement field that is smooth: nearly constant
between map-projected frames, varying gently with relief between perspective ones. A correct
match therefore moves like the matches around it. A wrong one (a shadow edge matched to the
wrong ridge, or a point of image0's non-overlapping part matched somewhere into image1, since a
matcher that must answer has nowhere right to put it) lands somewhere unrelated, and its
displacement agrees with few of its neighbours'.

Match ``i`` is kept when at least ``min_support`` of its ``neighbours`` nearest matches (by
image0 position) have a displacement within ``tolerance_px + tolerance_rel * distance`` of its
own, ``distance`` being their separation in image0 (px): the relative term admits a smooth
rotation, scale or parallax gradient (0.15: about 8 deg of rotation or 15 % of scale). The test is
local: no global transform is assumed (RANSAC in ``build`` does that) and no ground truth is used.
A pair with fewer than ``min_support + 1`` matches has none supported. :func:`coherent_mask`
applies the test twice (see there).

Coordinates: (x, y) pixels, (0, 0) the centre of the top-left pixel, as in :class:`Matches`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from nacbase.errors import ParameterError
from nacmosaic.match.base import Matcher, MatcherBase, Matches


@dataclass(frozen=True)
class CoherenceConfig:
    """``neighbours`` compared per match, ``min_support`` of them that must agree, and the
    agreement tolerance ``tolerance_px + tolerance_rel * distance`` (px; distance in image0 px)."""

    neighbours: int = 16
    min_support: int = 8
    tolerance_px: float = 3.0
    tolerance_rel: float = 0.15

    def for_density(self, factor: int) -> "CoherenceConfig":
        """This config for matches ``factor`` times as dense (a matcher's ``grid_shifts``):
        ``factor`` times the neighbours and the support, so the test still spans the same image0
        area and asks the same share of it to agree (unscaled, the 4-shift grid's neighbourhood
        would shrink to a quarter of the area)."""
        factor = int(factor)
        if factor < 1:
            raise ParameterError("factor", f"must be at least 1 (got {factor})")
        return CoherenceConfig(self.neighbours * factor, self.min_support * factor, self.tolerance_px,
                               self.tolerance_rel)

    def validate(self) -> None:
        """Raise :class:`ParameterError` naming the first invalid field."""
        if not 1 <= self.min_support <= self.neighbours:
            raise ParameterError("min_support", f"must lie in [1, neighbours = {self.neighbours}] "
                                 f"(got {self.min_support})")
        for name in ("tolerance_px", "tolerance_rel"):
            if not getattr(self, name) >= 0:
                raise ParameterError(name, f"must be non-negative (got {getattr(self, name)})")


def _supported(p0: np.ndarray, displacement: np.ndarray, voters: np.ndarray, config: CoherenceConfig) -> np.ndarray:
    """Mask of the matches with at least ``min_support`` agreeing matches among the
    ``neighbours + 1`` nearest of ``voters`` (indices into the same arrays), the match itself not
    counted when it is one of them (a voter thus has ``neighbours`` others to agree with, a match
    outside the voters one more)."""
    n = len(p0)
    if len(voters) <= config.min_support:
        return np.zeros(n, bool)
    k = min(config.neighbours + 1, len(voters))
    # a voter finds itself among its nearest (first, unless positions repeat: hence the removal by
    # index rather than by rank)
    distance, nearest = cKDTree(p0[voters]).query(p0, k)
    nearest = voters[nearest]
    gap = np.linalg.norm(displacement[nearest] - displacement[:, None, :], axis=2)
    agrees = (gap <= config.tolerance_px + config.tolerance_rel * distance) & (nearest != np.arange(n)[:, None])
    return agrees.sum(axis=1) >= config.min_support


def coherent_mask(points0: np.ndarray, points1: np.ndarray, config: CoherenceConfig = CoherenceConfig()) -> np.ndarray:
    """Boolean (N,) mask of the matches ``points0[i] -> points1[i]`` ((N, 2) arrays, x/y px) that
    enough of their neighbours support (see the module docstring).

    Two rounds: the first finds the matches supported by all others, the second tests every match
    again against those only. Where wrong matches crowd a region, a right one there may have
    fewer than ``min_support`` right neighbours among its nearest in the first round; in the
    second its nearest voters are right ones, which keeps the spread of right matches (and the
    homography fitted to them) as it was."""
    config.validate()
    p0 = np.asarray(points0, np.float64).reshape(-1, 2)
    p1 = np.asarray(points1, np.float64).reshape(-1, 2)
    displacement = p1 - p0
    first = _supported(p0, displacement, np.arange(len(p0)), config)
    return _supported(p0, displacement, np.flatnonzero(first), config)


def filter_coherent(matches: Matches, config: CoherenceConfig = CoherenceConfig()) -> Matches:
    """The subset of ``matches`` that passes :func:`coherent_mask`; ``info["coherence_dropped"]``
    counts the others."""
    keep = coherent_mask(matches.points0, matches.points1, config)
    out = matches.subset(keep)
    out.info["coherence_dropped"] = int(len(matches) - keep.sum())
    return out


class CoherentMatcher(MatcherBase):
    """A matcher followed by :func:`filter_coherent`. ``config`` None: the default settings for the
    inner matcher's density (its ``grid_shifts``; :meth:`CoherenceConfig.for_density`). Its
    ``grid_shifts`` are the inner matcher's; it offers no dense variant (wrap the inner one's)."""

    def __init__(self, inner: Matcher, config: CoherenceConfig | None = None):
        if config is None:
            config = CoherenceConfig().for_density(inner.grid_shifts)
        config.validate()
        self.inner, self.config = inner, config
        self.name = f"{inner.name}+coherent"

    @property
    def grid_shifts(self) -> int:
        """The inner matcher's grid shifts (read when asked: eval wraps baselines that pass an
        explicit ``config`` and declare none)."""
        return self.inner.grid_shifts

    def match(self, image0, image1, mask0=None, mask1=None) -> Matches:
        return filter_coherent(self.inner.match(image0, image1, mask0, mask1), self.config)
