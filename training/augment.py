"""Augmentation of training crops: what real LROC NAC frames have and hillshade renders lack.

Photometric steps act on one float32 image in [0, 1] (0 = black, 1 = the crop's white), drawn
independently for each image of a pair, each with its own probability and range in
:class:`AugmentConfig`. They run in the order light takes through the camera, because several of
them do not commute:

1. **albedo** (scene): a smooth multiplicative reflectance field, before anything blurs it;
2. **black level** (scene + optics): scattered light adds to the radiance of shadows;
3. **MTF blur** (optics, detector, line smear): acts on the radiance, before the detector adds
   noise, so the noise stays white as it is in real frames;
4. **exposure gain** (detector): sets how full the detector is; clipping at 1 is saturation;
5. **sensor noise** (detector): shot noise whose variance grows with the signal, plus read noise;
6. **column striping** and 7. **even/odd offsets** (line-scan CCD readout): fixed per detector
   column, so constant down the image rows;
8. **quantisation** (ADC, on-board companding, product format): steps of the DN scale, after
   every analogue effect;
9. **gamma** (the stretch a product or a user applies afterwards): last, so it bends the noise and
   quantisation steps as a display stretch bends them in a real dark frame.

Image axes follow ``docs/conventions.md``: x = column (across-track: one column is one detector
pixel of the line-scan CCD), y = row (along-track: one row is one line time). The geometric helper
:func:`random_similarity` draws a small scale and rotation between the two images of a pair.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import lru_cache

import cv2
import numpy as np

from nacbase.errors import ParameterError
from nacmosaic.products.compand import MAX_LINEAR_DN, compand, decompand_table

#: companding terms of a real NAC EDR (M114145549LE, the ``LRO:XTERM/MTERM/BTERM`` of its label,
#: the fixture in tests/fixtures/real-lroc): 12-bit DN to 8 bits in five linear segments whose
#: step doubles from 2 DN (below 32 DN) to 32 DN (above 2207 DN), so dark DN keep fine steps
NAC_COMPAND_TERMS = {"xterm": (0, 32, 136, 543, 2207), "mterm": (0.5, 0.25, 0.125, 0.0625, 0.03125),
                     "bterm": (0, 8, 25, 59, 128)}
#: bit depths the quantisation step can draw: 8 = companded EDR, 12 = the ADC, 16 = CDR-like
QUANT_BITS_ALLOWED = (8, 12, 16)
#: the albedo field's octaves double in scale from the smallest to the largest
ALBEDO_OCTAVE_FACTOR = 2.0


@dataclass(frozen=True)
class AugmentConfig:
    """Ranges (``(low, high)``, drawn uniformly) and probabilities of every augmentation step.

    Present steps (always drawn unless noted):

    - ``black_level`` / ``black_level_prob``: ``v -> o + (1 - o) v``. Rendered shadows are exactly
      0, real ones are not (scattered light, noise floor, a resampling kernel's undershoot lifting
      the stretch), and a model that never saw grey shadows matched them poorly.
    - ``gain``: exposure multiplier, clipped at 1 (saturation).
    - ``gamma``: exponent on [0, 1] values, the stand-in for a product's or a user's stretch.
    - ``blur_sigma`` / ``blur_prob`` / ``blur_along_ratio``: the MTF blur, a Gaussian PSF with
      sigma ``sx`` (pixels, across-track = x) drawn from ``blur_sigma`` and ``sy = sx * r``
      (along-track = y) with ``r`` from ``blur_along_ratio``. Renders are sampled from the DEM
      without any point-spread function; the NAC's optics and detector have a system MTF of
      26-28 % at Nyquist (a Gaussian of sigma 0.5 px has that MTF), and the pushbroom integrates over a line
      time while the ground moves along-track, which widens the PSF along y only. The default
      ratio (1, 1) keeps the earlier isotropic blur.
    - ``noise_std``: the signal-independent (read) noise, std in [0, 1] units. NAC read noise is
      71-74 e-, about 1.1-3.7 DN at 20-65 e-/DN; at a crop white of 150-4000 DN that is 0.0003-0.025
      of the crop's range, nearly all of which the range (0, 0.02) spans.

    NAC steps (each off at probability 0; :data:`NAC_AUGMENT` turns them on):

    - ``albedo_prob`` / ``albedo_contrast`` / ``albedo_scales_px``: multiply by ``1 + c n``, ``n`` a
      smooth field in [-1, 1] (octaves of cubic-interpolated noise whose cells double from the
      first to the second scale, in pixels; amplitude grows with the scale), ``c`` the contrast.
      Renders have one uniform albedo; real regolith varies by 10-20 % over tens to hundreds of
      pixels (fresh crater ejecta and rays brighter, mature soil and dark-halo deposits darker).
    - ``shot_noise_prob`` / ``full_scale_dn`` / ``gain_e_per_dn``: Poisson (shot) noise of the
      detector electrons. The crop's white stands for ``full_scale_dn`` DN of the 12-bit scale
      (real frames fill only part of it, by exposure and albedo); in DN the variance is
      ``read^2 + signal_DN / g`` with ``g`` the conversion gain in e-/DN: the NAC's full well of
      248,500-262,500 e- over 4095 DN is about 60 e-/DN, and its read noise 71-74 e- is 1.1-3.7 DN
      at 20-65 e-/DN, the range drawn. Renders have no noise that grows with brightness.
    - ``stripe_prob`` / ``stripe_gain`` / ``stripe_offset``: per-column gain ``1 + g_c`` and
      offset ``o_c`` (normal, std drawn from the two ranges, [0, 1] units), constant down each
      column: each NAC column is one detector pixel of a line-scan CCD, so its response
      non-uniformity and bias residuals (before or after flat-fielding) draw vertical stripes;
      renders have none.
    - ``even_odd_prob`` / ``even_odd_offset``: odd columns shifted by ``d`` (random sign, |d| in
      the range, [0, 1] units) against even ones: the NAC's pixels alternate between two readout
      channels (A, B) with their own offsets, and the dark correction leaves a residual; renders
      have none.
    - ``quant_prob`` / ``quant_bits``: round to one of the bit depths on the DN scale of
      ``full_scale_dn``: 8 = the NAC's on-board companding (:data:`NAC_COMPAND_TERMS`, decoded to
      the middle of each bin as ``nacmosaic.products.compand`` decodes EDRs), 12 = the ADC's
      DN, 16 = steps of 1/65535 of the crop's range (a 16-bit product). Renders are 8-bit of the
      full range, without the coarse, brightness-dependent steps a dark companded frame shows
      once it is stretched.

    Geometric (:func:`random_similarity`, not applied by :func:`augment_image`): ``scale``,
    ``rotation_deg`` (degrees) and ``similarity_prob``.
    """

    black_level: tuple[float, float] = (0.0, 0.1)
    black_level_prob: float = 0.5
    gain: tuple[float, float] = (0.6, 2.0)
    gamma: tuple[float, float] = (0.7, 1.4)
    blur_sigma: tuple[float, float] = (0.3, 1.2)
    blur_prob: float = 0.3
    blur_along_ratio: tuple[float, float] = (1.0, 1.0)
    noise_std: tuple[float, float] = (0.0, 0.02)
    albedo_prob: float = 0.0
    albedo_contrast: tuple[float, float] = (0.0, 0.2)
    albedo_scales_px: tuple[float, float] = (32.0, 256.0)
    shot_noise_prob: float = 0.0
    full_scale_dn: tuple[float, float] = (150.0, 4000.0)
    gain_e_per_dn: tuple[float, float] = (20.0, 65.0)
    stripe_prob: float = 0.0
    stripe_gain: tuple[float, float] = (0.005, 0.02)
    stripe_offset: tuple[float, float] = (0.0, 0.01)
    even_odd_prob: float = 0.0
    even_odd_offset: tuple[float, float] = (0.0, 0.01)
    quant_prob: float = 0.0
    quant_bits: tuple[int, ...] = QUANT_BITS_ALLOWED
    scale: tuple[float, float] = (0.9, 1.1)
    rotation_deg: tuple[float, float] = (-5.0, 5.0)
    similarity_prob: float = 0.5

    def validate(self) -> None:
        """Raise :class:`ParameterError` naming the first unusable field."""
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name.endswith("_prob") and not 0.0 <= value <= 1.0:
                raise ParameterError(f.name, f"must be a probability in [0, 1] (got {value})")
            if f.name != "quant_bits" and isinstance(value, tuple) and not value[0] <= value[1]:
                raise ParameterError(f.name, f"must be a (low, high) range with low <= high (got {value})")
        if not self.quant_bits or not set(self.quant_bits) <= set(QUANT_BITS_ALLOWED):
            raise ParameterError("quant_bits", f"must be drawn from {QUANT_BITS_ALLOWED} (got {self.quant_bits})")
        if self.albedo_scales_px[0] < 1.0 or self.blur_along_ratio[0] <= 0.0 or self.scale[0] <= 0.0:
            raise ParameterError("albedo_scales_px / blur_along_ratio / scale", "must be positive")
        if not (1.0 <= self.full_scale_dn[0] and self.full_scale_dn[1] <= MAX_LINEAR_DN):
            raise ParameterError("full_scale_dn", f"must lie in [1, {MAX_LINEAR_DN}] DN (got {self.full_scale_dn})")
        if self.gain_e_per_dn[0] <= 0.0:
            raise ParameterError("gain_e_per_dn", f"must be positive (got {self.gain_e_per_dn})")


#: the NAC-like training recipe: every NAC step on at a moderate probability, the blur as the
#: NAC's anisotropic MTF (sigma 0.4-0.9 px across-track, up to 1.5 times that along-track)
NAC_AUGMENT = AugmentConfig(blur_sigma=(0.4, 0.9), blur_prob=0.5, blur_along_ratio=(1.0, 1.5),
                            albedo_prob=0.4, shot_noise_prob=0.5, stripe_prob=0.3, even_odd_prob=0.3,
                            quant_prob=0.5)


def augment_image(image: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig | None) -> np.ndarray:
    """Augment one float32 [0, 1] image (rows = y, along-track; columns = x, across-track) with the
    steps of :class:`AugmentConfig`, in the order of the module docstring. Returns float32 in
    [0, 1] of the same shape; ``cfg=None`` returns ``image`` itself."""
    if cfg is None:
        return image
    out = image
    if rng.random() < cfg.albedo_prob:
        contrast = float(rng.uniform(*cfg.albedo_contrast))
        out = np.clip(out * albedo_field(out.shape, rng, contrast, cfg.albedo_scales_px), 0.0, 1.0)
    if rng.random() < cfg.black_level_prob:
        o = np.float32(rng.uniform(*cfg.black_level))
        out = o + (np.float32(1.0) - o) * out
    if rng.random() < cfg.blur_prob:
        sx = float(rng.uniform(*cfg.blur_sigma))
        out = mtf_blur(out, sx, sx * float(rng.uniform(*cfg.blur_along_ratio)))
    out = np.clip(out * np.float32(rng.uniform(*cfg.gain)), 0.0, 1.0)
    full_dn = float(rng.uniform(*cfg.full_scale_dn))
    out = _sensor(out, rng, cfg, full_dn)
    if rng.random() < cfg.quant_prob:
        out = quantise(out, int(rng.choice(cfg.quant_bits)), full_dn)
    out = out ** np.float32(rng.uniform(*cfg.gamma))
    return np.clip(out, 0.0, 1.0).astype(np.float32, copy=False)


def _sensor(out: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig, full_dn: float) -> np.ndarray:
    """Detector and readout steps: read + shot noise, column striping, even/odd offsets; clipped
    to [0, 1] (the ADC's range for the crop) at the end."""
    read = float(rng.uniform(*cfg.noise_std))
    electrons = None
    if rng.random() < cfg.shot_noise_prob:
        electrons = full_dn * float(rng.uniform(*cfg.gain_e_per_dn))
    out = sensor_noise(out, rng, read, electrons)
    if rng.random() < cfg.stripe_prob:
        out = column_stripes(out, rng, float(rng.uniform(*cfg.stripe_gain)), float(rng.uniform(*cfg.stripe_offset)))
    if rng.random() < cfg.even_odd_prob:
        d = float(rng.uniform(*cfg.even_odd_offset)) * (1.0 if rng.random() < 0.5 else -1.0)
        out = even_odd_offset(out, d)
    return np.clip(out, 0.0, 1.0)


def albedo_field(shape: tuple[int, int], rng: np.random.Generator, contrast: float,
                 scales_px: tuple[float, float]) -> np.ndarray:
    """A smooth float32 field in ``[1 - contrast, 1 + contrast]`` (its extreme reaches one of the
    bounds): octaves of unit normal noise on grids whose cells are ``scales_px[0]``, twice that,
    ... up to ``scales_px[1]`` pixels, each cubic-interpolated to ``shape`` (rows, cols) and
    weighted by its cell size (more contrast at large scales, as albedo units are broad).
    The octaves are summed coarse to fine on their own grids, so only the sum is interpolated to
    full size (one full-size resize instead of one per octave: 4-6 times faster)."""
    h, w = shape
    cells = [float(scales_px[0])]
    while cells[-1] * ALBEDO_OCTAVE_FACTOR <= scales_px[1] * (1.0 + 1e-9):
        cells.append(cells[-1] * ALBEDO_OCTAVE_FACTOR)
    total = None
    for cell in reversed(cells):
        size = (math.ceil(w / cell) + 2, math.ceil(h / cell) + 2)  # (cols, rows), as cv2 wants
        octave = np.float32(cell) * rng.standard_normal(size[::-1], dtype=np.float32)
        total = octave if total is None else octave + cv2.resize(total, size, interpolation=cv2.INTER_CUBIC)
    total = cv2.resize(total, (w, h), interpolation=cv2.INTER_CUBIC)
    peak = float(np.abs(total).max())
    if peak == 0.0:
        return np.ones((h, w), np.float32)
    return np.float32(1.0) + np.float32(contrast / peak) * total


def mtf_blur(image: np.ndarray, sigma_x: float, sigma_y: float) -> np.ndarray:
    """Gaussian PSF blur, ``sigma_x`` across-track (columns) and ``sigma_y`` along-track (rows), in
    pixels; borders reflect (OpenCV's default)."""
    return cv2.GaussianBlur(image, (0, 0), sigmaX=sigma_x, sigmaY=sigma_y)


def sensor_noise(image: np.ndarray, rng: np.random.Generator, read_std: float,
                 electrons_at_white: float | None) -> np.ndarray:
    """Add zero-mean Gaussian noise of variance ``read_std^2 + v / electrons_at_white`` at value
    ``v`` ([0, 1] units): read noise plus the Gaussian limit of shot noise, ``electrons_at_white``
    being the electrons the crop's white collects (``full_scale_dn * gain_e_per_dn``; the DN
    model ``var_DN = read_DN^2 + signal_DN / g`` divided by ``full_scale_dn^2``). ``None`` leaves
    the shot part out; nothing is drawn when both parts are 0."""
    if electrons_at_white is None:
        if read_std <= 0.0:
            return image
        return image + np.float32(read_std) * rng.standard_normal(image.shape, dtype=np.float32)
    var = np.maximum(image, 0.0) * np.float32(1.0 / electrons_at_white) + np.float32(read_std ** 2)
    return image + np.sqrt(var) * rng.standard_normal(image.shape, dtype=np.float32)


def column_stripes(image: np.ndarray, rng: np.random.Generator, gain_std: float, offset_std: float) -> np.ndarray:
    """``v * (1 + g_c) + o_c`` with one normal ``g_c`` (std ``gain_std``) and ``o_c`` (std
    ``offset_std``, [0, 1] units) per column, the same for every row."""
    cols = image.shape[1]
    g = (1.0 + gain_std * rng.standard_normal(cols)).astype(np.float32)
    o = (offset_std * rng.standard_normal(cols)).astype(np.float32)
    return image * g[None, :] + o[None, :]


def even_odd_offset(image: np.ndarray, offset: float) -> np.ndarray:
    """Add ``offset`` ([0, 1] units) to the odd columns (x = 1, 3, ...), the second readout
    channel; even columns are left as they are."""
    out = np.array(image, dtype=np.float32, copy=True)
    out[:, 1::2] += np.float32(offset)
    return out


def quantise(image: np.ndarray, bits: int, full_scale_dn: float) -> np.ndarray:
    """Quantise [0, 1] values (1 = ``full_scale_dn`` DN of the 12-bit scale) as a product with
    ``bits`` stores them: 12 rounds to whole DN, 8 compands those DN with the NAC table and decodes
    each code to the middle of its bin (at most 256 levels), 16 rounds to 1/65535 of the range.
    Returns float32 in the same [0, 1] units."""
    if bits == 16:
        levels = np.float32(2 ** 16 - 1)
        return np.round(image * levels) / levels
    dn = np.clip(np.rint(image * np.float32(full_scale_dn)), 0, MAX_LINEAR_DN).astype(np.int32)
    if bits == 12:
        return dn.astype(np.float32) * np.float32(1.0 / full_scale_dn)
    if bits == 8:
        return _compand_lut()[dn] * np.float32(1.0 / full_scale_dn)
    raise ParameterError("quant_bits", f"must be one of {QUANT_BITS_ALLOWED} (got {bits})")


@lru_cache(maxsize=1)
def _compand_lut() -> np.ndarray:
    """Linear DN 0-4095 -> the DN an EDR decodes it to after the NAC's companding (float32)."""
    linear = np.arange(MAX_LINEAR_DN + 1)
    decoded = decompand_table(**NAC_COMPAND_TERMS, source="NAC_COMPAND_TERMS")
    return decoded[compand(linear, **NAC_COMPAND_TERMS)].astype(np.float32)


def random_similarity(rng: np.random.Generator, cfg: AugmentConfig, centre: tuple[float, float]) -> np.ndarray:
    """A random similarity as a float64 2 x 3 affine ``A`` mapping image0 pixel coordinates to
    image1 pixel coordinates, ``[x1, y1] = A @ [x0, y0, 1]`` (x = column, y = row, ``(0, 0)`` the
    centre of the top-left pixel, as OpenCV; ``cv2.warpAffine(image0, A, size)`` renders image1).

    With probability ``cfg.similarity_prob`` it scales by ``s`` from ``cfg.scale`` and rotates by
    ``theta`` degrees from ``cfg.rotation_deg`` about ``centre`` (x, y pixels), which maps to
    itself; positive ``theta`` turns counter-clockwise as seen on screen (y down), the sign of
    ``cv2.getRotationMatrix2D``. Otherwise the identity. Draws three numbers either way, so the
    random stream after it does not depend on the outcome."""
    u, s, theta = rng.random(), rng.uniform(*cfg.scale), rng.uniform(*cfg.rotation_deg)
    if u >= cfg.similarity_prob:
        return np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    a, b = s * math.cos(math.radians(theta)), s * math.sin(math.radians(theta))
    cx, cy = float(centre[0]), float(centre[1])
    # y grows down, so a counter-clockwise turn on screen is x' = a x + b y, y' = -b x + a y
    return np.array([[a, b, cx - a * cx - b * cy], [-b, a, cy + b * cx - a * cy]])

