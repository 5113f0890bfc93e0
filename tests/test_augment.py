"""The training augmentation steps (training/augment.py): each one changes what it claims and
nothing else, on small synthetic images."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from nacbase.errors import ParameterError
from training.augment import NAC_AUGMENT, AugmentConfig, albedo_field, augment_image, random_similarity

#: every step off (or neutral): the identity, the base each test switches one step on in
OFF = AugmentConfig(black_level_prob=0.0, gain=(1.0, 1.0), gamma=(1.0, 1.0), blur_prob=0.0,
                    noise_std=(0.0, 0.0))


def only(**steps) -> AugmentConfig:
    return replace(OFF, **steps)


def rand_image(shape=(48, 64), lo=0.2, hi=0.8, seed=1):
    return np.random.default_rng(seed).uniform(lo, hi, shape).astype(np.float32)


def test_all_steps_off_is_identity_and_nac_steps_default_off():
    image = rand_image()
    assert np.array_equal(augment_image(image, np.random.default_rng(0), OFF), image)
    d = AugmentConfig()
    assert d.albedo_prob == d.shot_noise_prob == d.stripe_prob == d.even_odd_prob == d.quant_prob == 0.0
    for p in ("albedo_prob", "shot_noise_prob", "stripe_prob", "even_odd_prob", "quant_prob", "blur_prob"):
        assert 0.3 <= getattr(NAC_AUGMENT, p) <= 0.5, p


def test_column_stripes_are_constant_down_columns():
    image = np.full((32, 80), 0.3, np.float32)
    image[16:] = 0.6  # two flat levels, the same in every column
    cfg = only(stripe_prob=1.0, stripe_gain=(0.02, 0.02), stripe_offset=(0.01, 0.01))
    out = augment_image(image, np.random.default_rng(3), cfg)
    lo, hi = out[:16], out[16:]
    assert np.all(lo == lo[0]) and np.all(hi == hi[0])  # nothing changes down a column
    gain = (hi[0] - lo[0]) / 0.3
    offset = lo[0] - 0.3 * gain
    assert 0.01 < np.std(gain) < 0.04 and abs(np.mean(gain) - 1) < 0.01
    assert 0.005 < np.std(offset) < 0.02
    assert not np.allclose(out[0], out[0, 0])  # columns do differ


def test_even_odd_offset_moves_only_odd_columns_by_one_constant():
    image = rand_image()
    out = augment_image(image, np.random.default_rng(5), only(even_odd_prob=1.0, even_odd_offset=(0.005, 0.01)))
    diff = out - image
    assert np.all(diff[:, 0::2] == 0)
    odd = diff[:, 1::2]
    assert np.allclose(odd, odd[0, 0], atol=1e-6) and 0.005 - 1e-6 <= abs(odd[0, 0]) <= 0.01 + 1e-6


@pytest.mark.parametrize("bits, most", [(8, 256), (12, 4001)])
def test_quantisation_levels(bits, most):
    image = np.linspace(0, 1, 128 * 128, dtype=np.float32).reshape(128, 128)
    cfg = only(quant_prob=1.0, quant_bits=(bits,), full_scale_dn=(4000.0, 4000.0))
    out = augment_image(image, np.random.default_rng(0), cfg)
    levels = np.unique(out)
    assert most // 2 < levels.size <= most
    assert np.abs(out - image).max() <= (16.5 if bits == 8 else 0.5) / 4000
    if bits == 8:  # companding: fine steps in the dark, coarse in the bright
        steps = np.diff(levels) * 4000  # the last step ends at the clip to 1, inside a bin
        assert steps[:10].max() <= 2.01 and steps[-10:-1].min() >= 31.9


def test_sixteen_bit_quantisation_is_nearly_lossless():
    image = rand_image()
    out = augment_image(image, np.random.default_rng(0), only(quant_prob=1.0, quant_bits=(16,)))
    assert 0 < np.abs(out - image).max() <= 0.5 / 65535 + 1e-7


def test_shot_noise_variance_grows_with_signal():
    read, electrons = 0.002, 1000.0 * 20.0
    cfg = only(shot_noise_prob=1.0, noise_std=(read, read), full_scale_dn=(1000.0, 1000.0),
               gain_e_per_dn=(20.0, 20.0))
    measured = {}
    for level in (0.1, 0.8):
        out = augment_image(np.full((128, 128), level, np.float32), np.random.default_rng(7), cfg)
        expected = read ** 2 + level / electrons
        measured[level] = out.var()
        assert measured[level] == pytest.approx(expected, rel=0.08), level
        assert abs(out.mean() - level) < 1e-3
    assert measured[0.8] / measured[0.1] > 4
    # without the shot part the noise is the same at both levels
    flat = [augment_image(np.full((128, 128), v, np.float32), np.random.default_rng(7),
                          replace(cfg, shot_noise_prob=0.0)).var() for v in (0.1, 0.8)]
    assert flat[1] / flat[0] == pytest.approx(1.0, rel=0.1)


def _spread(image):
    ys, xs = np.mgrid[:image.shape[0], :image.shape[1]]
    w = image / image.sum()
    cx, cy = (w * xs).sum(), (w * ys).sum()
    return np.sqrt((w * (xs - cx) ** 2).sum()), np.sqrt((w * (ys - cy) ** 2).sum())


def test_mtf_blur_has_the_configured_anisotropy():
    point = np.zeros((33, 33), np.float32)
    point[16, 16] = 1.0
    cfg = only(blur_prob=1.0, blur_sigma=(0.6, 0.6), blur_along_ratio=(1.5, 1.5))
    sx, sy = _spread(augment_image(point, np.random.default_rng(0), cfg))
    assert sx == pytest.approx(0.6, rel=0.05) and sy == pytest.approx(0.9, rel=0.05)
    iso = _spread(augment_image(point, np.random.default_rng(0), replace(cfg, blur_along_ratio=(1.0, 1.0))))
    assert iso[0] == pytest.approx(iso[1], rel=1e-3)


def test_albedo_field_is_smooth_and_within_its_contrast():
    image = np.full((128, 160), 0.5, np.float32)
    cfg = only(albedo_prob=1.0, albedo_contrast=(0.2, 0.2), albedo_scales_px=(32.0, 128.0))
    field = augment_image(image, np.random.default_rng(11), cfg) / 0.5
    assert np.abs(field - 1).max() == pytest.approx(0.2, abs=1e-4)
    assert field.max() - field.min() > 0.25  # it varies across the crop ...
    step = max(np.abs(np.diff(field, axis=0)).max(), np.abs(np.diff(field, axis=1)).max())
    assert step < 0.01  # ... but smoothly: white noise of that range steps by ~0.2
    f = albedo_field((64, 64), np.random.default_rng(0), 0.1, (16.0, 64.0))
    assert f.dtype == np.float32 and 0.9 - 1e-6 <= f.min() and f.max() <= 1.1 + 1e-6


@pytest.mark.parametrize("cfg", [NAC_AUGMENT, AugmentConfig(), replace(
    NAC_AUGMENT, **{p: 1.0 for p in ("albedo_prob", "black_level_prob", "blur_prob", "shot_noise_prob",
                                     "stripe_prob", "even_odd_prob", "quant_prob")})])
def test_output_is_float32_in_unit_range_and_deterministic(cfg):
    image = rand_image((64, 64), 0.0, 1.0)
    image[:8] = 0.0
    image[-8:] = 1.0
    for seed in range(6):
        out = augment_image(image, np.random.default_rng(seed), cfg)
        assert out.dtype == np.float32 and out.shape == image.shape
        assert out.min() >= 0.0 and out.max() <= 1.0
        assert np.array_equal(out, augment_image(image, np.random.default_rng(seed), cfg))
    assert not np.array_equal(augment_image(image, np.random.default_rng(0), cfg),
                              augment_image(image, np.random.default_rng(1), cfg))


def test_random_similarity_identity_with_probability_zero():
    rng = np.random.default_rng(0)
    a = random_similarity(rng, replace(OFF, similarity_prob=0.0), (10.0, 20.0))
    assert a.dtype == np.float64 and a.shape == (2, 3)
    assert np.array_equal(a, np.eye(2, 3))
    other = np.random.default_rng(0)
    random_similarity(other, replace(OFF, similarity_prob=1.0), (10.0, 20.0))
    assert rng.random() == other.random()  # the same number of draws either way


def test_random_similarity_keeps_the_centre_and_has_the_drawn_scale():
    cfg = replace(OFF, similarity_prob=1.0)
    centre = (127.5, 95.5)
    for seed in range(5):
        a = random_similarity(np.random.default_rng(seed), cfg, centre)
        assert np.allclose(a @ [*centre, 1.0], centre)
        scale = np.sqrt(np.linalg.det(a[:, :2]))
        angle = np.degrees(np.arctan2(a[0, 1], a[0, 0]))
        assert 0.9 <= scale <= 1.1 and -5 <= angle <= 5
        draws = np.random.default_rng(seed)
        draws.random()
        assert scale == pytest.approx(draws.uniform(0.9, 1.1)) and angle == pytest.approx(draws.uniform(-5, 5))
        assert np.allclose(a, cv2.getRotationMatrix2D(centre, float(angle), float(scale)))
    fixed = random_similarity(np.random.default_rng(0), replace(cfg, scale=(1.05, 1.05), rotation_deg=(3.0, 3.0)),
                              centre)
    assert np.allclose(fixed, cv2.getRotationMatrix2D(centre, 3.0, 1.05))
    p = np.array([centre[0] + 10.0, centre[1], 1.0])
    assert np.hypot(*(fixed @ p - centre)) == pytest.approx(10.5)


def test_validate_names_the_bad_field():
    NAC_AUGMENT.validate()
    with pytest.raises(ParameterError, match="stripe_prob"):
        replace(NAC_AUGMENT, stripe_prob=1.5).validate()
    with pytest.raises(ParameterError, match="quant_bits"):
        replace(NAC_AUGMENT, quant_bits=(10,)).validate()
    with pytest.raises(ParameterError, match="albedo_contrast"):
        replace(NAC_AUGMENT, albedo_contrast=(0.2, 0.1)).validate()
