"""Motion-coherence filter on hand-made match sets: coherent fields kept, scattered outliers dropped."""

from __future__ import annotations

import numpy as np
import pytest

from nacbase.errors import ParameterError
from nacmosaic.match.base import MatcherBase, Matches
from nacmosaic.match.coherence import CoherenceConfig, CoherentMatcher, coherent_mask, filter_coherent


def _grid(n_side: int = 8, step: float = 24.0) -> np.ndarray:
    g = (np.arange(n_side) + 0.5) * step
    return np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)


def test_translation_with_noise_keeps_every_inlier_and_drops_scattered_outliers():
    rng = np.random.default_rng(0)
    p0 = _grid()  # 64 matches moved by (5, -3) px with 0.5 px noise ...
    p1 = p0 + [5.0, -3.0] + rng.normal(0, 0.5, p0.shape)
    # ... and 12 whose image1 points land anywhere (at least 20 px from the right place)
    q0 = rng.uniform(10, 180, (12, 2))
    q1 = q0 + [5.0, -3.0] + rng.choice([-1, 1], (12, 2)) * rng.uniform(20, 80, (12, 2))
    keep = coherent_mask(np.vstack([p0, q0]), np.vstack([p1, q1]))
    assert keep[:64].all() and not keep[64:].any()


def test_smooth_rotation_and_parallax_are_not_outliers():
    p0 = _grid(10, 30.0)
    angle = np.radians(2.0)  # 2 deg rotation about the centre, plus a 4 % scale gradient in x
    c = p0 - p0.mean(0)
    rot = c @ np.array([[np.cos(angle), np.sin(angle)], [-np.sin(angle), np.cos(angle)]])
    p1 = rot + p0.mean(0) + [12.0, 7.0] + np.stack([0.04 * c[:, 0] ** 2 / 150.0, np.zeros(len(c))], 1)
    assert coherent_mask(p0, p1).all()
    # without the relative tolerance the same field loses its far-apart neighbours' support
    assert not coherent_mask(p0, p1, CoherenceConfig(tolerance_px=0.5, tolerance_rel=0.0)).all()


def test_a_tight_cluster_of_agreeing_wrong_matches_survives():
    # the filter is local: twelve wrong matches that agree with each other support each other
    cluster = np.stack(np.meshgrid(100 + 4.0 * np.arange(4), 100 + 4.0 * np.arange(3)), -1).reshape(-1, 2)
    p0 = np.vstack([_grid(), cluster])
    p1 = p0 + [5.0, -3.0]
    p1[-12:] += [40.0, 0.0]
    keep = coherent_mask(p0, p1)
    # ... and, filling the nearest-neighbour lists of the right matches next to them, cost a few
    # of those their support (9 of the 64 here)
    assert keep[-12:].all() and 0.8 < keep[:-12].mean() < 1.0


def test_too_few_matches_have_no_support():
    p0 = _grid(3, 10.0)[:8]  # 8 matches: each has 7 neighbours, fewer than the 8 that must agree
    assert not coherent_mask(p0, p0 + 1.0).any()
    p0 = _grid(3, 10.0)
    assert coherent_mask(p0, p0 + 1.0).all()
    assert coherent_mask(np.zeros((0, 2)), np.zeros((0, 2))).shape == (0,)


def test_filter_and_wrapper_count_what_they_drop():
    p0 = np.vstack([_grid(), [[60.0, 60.0]]])
    p1 = p0 + 2.0
    p1[-1] += 50.0
    m = filter_coherent(Matches(p0, p1, np.linspace(0, 1, len(p0))))
    assert len(m) == 64 and m.info["coherence_dropped"] == 1

    class Fixed(MatcherBase):
        name = "fixed"

        def match(self, image0, image1, mask0=None, mask1=None):
            return Matches(p0, p1, np.ones(len(p0)))

    wrapped = CoherentMatcher(Fixed())
    assert wrapped.name == "fixed+coherent" and len(wrapped.match(None, None)) == 64
    # the wrapper's default settings follow the inner matcher's density; given ones are kept
    assert wrapped.config == CoherenceConfig()
    Fixed.grid_shifts = 4
    assert CoherentMatcher(Fixed()).config == CoherenceConfig().for_density(4)
    assert CoherentMatcher(Fixed(), CoherenceConfig(neighbours=10, min_support=5)).config.neighbours == 10


@pytest.mark.parametrize("config,field", [(CoherenceConfig(min_support=17), "min_support"),
                                          (CoherenceConfig(min_support=0), "min_support"),
                                          (CoherenceConfig(tolerance_px=-1.0), "tolerance_px")])
def test_bad_settings_are_refused(config, field):
    with pytest.raises(ParameterError) as err:
        coherent_mask(np.zeros((10, 2)), np.zeros((10, 2)), config)
    assert err.value.parameter == field


def test_second_round_keeps_a_right_match_crowded_by_wrong_ones():
    from nacmosaic.match.coherence import _supported

    rng = np.random.default_rng(3)
    p0 = _grid()
    centre = p0[27]  # a right match with ten wrong ones within 4 px of it
    q0 = centre + rng.uniform(-4, 4, (10, 2))
    both0 = np.vstack([p0, q0])
    both1 = both0 + [5.0, -3.0]
    both1[64:] += rng.choice([-1, 1], (10, 2)) * rng.uniform(20, 60, (10, 2))
    config = CoherenceConfig()
    one_round = _supported(both0, both1 - both0, np.arange(len(both0)), config)
    keep = coherent_mask(both0, both1, config)
    assert not one_round[27] and keep[27]
    assert keep[:64].all() and not keep[64:].any()


def test_for_density_keeps_the_area_a_denser_set_is_judged_over():
    """A wrong 48 x 48 px patch of ground: 4 matches on a 24 px grid, which 16 / 8 drops; on a grid
    4 times as dense the same patch holds 16 wrong matches that agree among themselves, of which
    16 / 8 keeps the middle ones, and the config scaled by 4 drops again, with every right match kept."""
    def field(step, n_side):
        p0 = _grid(n_side, step)
        p1 = p0 + 3.0
        wrong = (p0[:, 0] > 96) & (p0[:, 0] < 144) & (p0[:, 1] > 96) & (p0[:, 1] < 144)
        p1[wrong] += np.array([40.0, -25.0])
        return p0, p1, wrong

    p0, p1, wrong = field(24.0, 10)
    assert wrong.sum() == 4
    assert np.array_equal(coherent_mask(p0, p1), ~wrong)
    p0, p1, wrong = field(12.0, 20)
    assert wrong.sum() == 16
    assert coherent_mask(p0, p1)[wrong].sum() >= 4
    dense = CoherenceConfig().for_density(4)
    assert (dense.neighbours, dense.min_support) == (64, 32)
    base = CoherenceConfig()
    assert (dense.tolerance_px, dense.tolerance_rel) == (base.tolerance_px, base.tolerance_rel)
    assert np.array_equal(coherent_mask(p0, p1, dense), ~wrong)
    with pytest.raises(ParameterError, match="factor must be at least 1"):
        CoherenceConfig().for_density(0)
