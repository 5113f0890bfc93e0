"""Orthographic lunar renderer: photometry, cast shadows, bounce light, sensor model.

Conventions (see docs/conventions.md): arrays are ``[row, col]``; image axes are x right (col),
y down (row), z up; heights are float32 metres and ``pixel_size`` is metres per pixel. Sun
azimuth is degrees clockwise from map north (image up, -y), elevation degrees above the horizon.

The camera looks straight down (nadir, orthographic), so the emission angle of a pixel is the
angle between its surface normal and +z, and the phase angle is ``90 - elevation`` everywhere.
There is no sky light: pixels in cast shadow or facing away from the sun get no direct light.
The sun is the 0.53 deg solar disk by default, so cast shadows have a penumbra (the horizon
scan and the disk share live in :mod:`synth.shadows`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from nacbase.errors import InputError
from synth.shadows import point_shadow
from synth.shadows import sunlit_fraction as _disk_sunlit_fraction

PHOTOMETRY: tuple[str, ...] = ("lunar_lambert", "lommel_seeliger", "lambert")
#: Changes whenever the same inputs render different pixels, so caches of renders can key on it
#: (2: cast shadows on exact sun lines, solar-disk penumbra by default).
RENDER_VERSION = 2
DTYPES: tuple[str, ...] = ("uint8", "uint16")

#: Percentile of the lit, unshadowed nadir radiance that the default exposure maps to full scale.
EXPOSURE_PERCENTILE = 99.5
#: Gaussian sigma (pixels) of the blur that spreads lit radiance into the bounce-light field.
BOUNCE_SIGMA_PX = 8.0

# McEwen (1996) lunar-Lambert limb-darkening polynomial L(phase), phase in degrees.
_MCEWEN_L = (1.0, -0.019, 2.42e-4, -1.46e-6)
# The default exposure's percentile is taken over about this many samples (a regular subgrid).
_EXPOSURE_SAMPLES = 1e6


@dataclass(frozen=True)
class Sun:
    """Sun direction. ``azimuth_deg`` clockwise from map north (image up), normalised to [0, 360);
    ``elevation_deg`` above the horizon, 0-90 (else :class:`InputError`)."""

    azimuth_deg: float
    elevation_deg: float

    def __post_init__(self) -> None:
        az = float(self.azimuth_deg)
        el = float(self.elevation_deg)
        if not math.isfinite(az):
            raise InputError(f"sun azimuth {self.azimuth_deg!r}: must be a finite number of degrees")
        if not math.isfinite(el) or el < 0.0 or el > 90.0:
            raise InputError(f"sun elevation {self.elevation_deg!r}: must be between 0 and 90 degrees")
        az = az % 360.0
        if az >= 360.0:  # -1e-17 % 360 rounds to 360.0
            az = 0.0
        object.__setattr__(self, "azimuth_deg", az)
        object.__setattr__(self, "elevation_deg", el)

    def vector_image(self) -> np.ndarray:
        """Unit vector towards the sun in image axes (x right, y down, z up), float64 (3,)."""
        az = math.radians(self.azimuth_deg)
        el = math.radians(self.elevation_deg)
        return np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])

    def vector_world(self) -> np.ndarray:
        """Unit vector towards the sun in world axes (x east, y north, z up), float64 (3,)."""
        v = self.vector_image()
        return np.array([v[0], -v[1], v[2]])


def check_heights(heights, pixel_size) -> tuple[np.ndarray, float]:
    """Validate a height grid (finite numbers, at least 2x2, metres) and its pixel size (m/px);
    returns ``(heights as float32, pixel_size as float)``."""
    h = np.asarray(heights)
    if h.ndim != 2 or h.shape[0] < 2 or h.shape[1] < 2:
        raise InputError(f"heights: expected a 2-D array of at least 2x2, got shape {h.shape}")
    if not np.issubdtype(h.dtype, np.number):
        raise InputError(f"heights: expected a numeric array, got dtype {h.dtype}")
    ps = float(pixel_size)
    if not math.isfinite(ps) or ps <= 0:
        raise InputError(f"pixel_size {pixel_size!r}: must be a positive number of metres per pixel")
    h = h.astype(np.float32, copy=False)
    if not np.all(np.isfinite(h)):
        raise InputError("heights: contains NaN or infinite values; fill nodata before rendering")
    return h, ps


def _check_photometry(model: str) -> None:
    if model not in PHOTOMETRY:
        raise InputError(f"photometry {model!r}: unknown model, choose one of {', '.join(PHOTOMETRY)}")


def surface_normals(heights, pixel_size) -> np.ndarray:
    """Unit surface normals, float32 (H, W, 3) in image axes (x right, y down, z up).

    Slopes are central differences in metres per metre (one-sided at the border).
    """
    h, ps = check_heights(heights, pixel_size)
    dz_dy, dz_dx = np.gradient(h, ps)
    n = np.empty(h.shape + (3,), np.float32)
    inv = 1.0 / np.sqrt(1.0 + dz_dx * dz_dx + dz_dy * dz_dy)
    n[..., 0] = -dz_dx * inv
    n[..., 1] = -dz_dy * inv
    n[..., 2] = inv
    return n


def lunar_lambert_weight(phase_deg) -> np.ndarray:
    """McEwen (1996) lunar-Lambert weight L(phase) = 1 - 0.019 g + 2.42e-4 g^2 - 1.46e-6 g^3
    (g in degrees), clipped to [0, 1]; L = 1 is pure Lommel-Seeliger, L = 0 pure Lambert."""
    g = np.asarray(phase_deg, dtype=np.float64)
    a0, a1, a2, a3 = _MCEWEN_L
    return np.clip(a0 + g * (a1 + g * (a2 + g * a3)), 0.0, 1.0)


def reflectance(cos_i, cos_e, phase_deg, model: str = "lunar_lambert") -> np.ndarray:
    """Photometric function (relative I/F for unit albedo), float32, 0 where ``cos_i <= 0``.

    - ``lambert``: ``cos_i``
    - ``lommel_seeliger``: ``2 cos_i / (cos_i + cos_e)``
    - ``lunar_lambert``: ``L(g) * LS + (1 - L(g)) * cos_i`` with McEwen's L(phase), see
      :func:`lunar_lambert_weight`.

    Also 0 where ``cos_e <= 0`` (surface not facing the camera). ``phase_deg`` is the angle
    between the directions to the sun and to the camera, degrees (scalar or array).
    """
    _check_photometry(model)
    ci = np.asarray(cos_i, dtype=np.float32)
    ce = np.asarray(cos_e, dtype=np.float32)
    lit = (ci > 0) & (ce > 0)
    ci_pos = np.where(lit, ci, np.float32(0.0))
    if model == "lambert":
        return ci_pos.astype(np.float32, copy=False)
    denom = np.where(lit, ci + ce, np.float32(1.0))
    ls = 2.0 * ci_pos / denom
    if model == "lommel_seeliger":
        return ls.astype(np.float32, copy=False)
    w = lunar_lambert_weight(phase_deg).astype(np.float32)
    return (w * ls + (1.0 - w) * ci_pos).astype(np.float32, copy=False)


def _sun_direction(sun: Sun) -> tuple[float, float]:
    """Unit horizontal direction towards the sun in image axes (x right, y down)."""
    az = math.radians(sun.azimuth_deg)
    return math.sin(az), -math.cos(az)


def cast_shadow_mask(heights, pixel_size, sun: Sun) -> np.ndarray:
    """Cast-shadow mask of a point sun, bool (H, W): True where terrain nearer the sun rises
    above the sun line through the pixel centre.

    Horizon scan on the exact sun lines at sub-pixel precision (:mod:`synth.shadows`): each
    pixel is tested on the line through its own centre, heights interpolated linearly across
    one pixel, at every azimuth. The terrain is the grid continued by one pixel by linear
    extrapolation; beyond that nothing casts a shadow (border pixels are approximate).
    Elevation 90 gives no cast shadows.
    """
    h, ps = check_heights(heights, pixel_size)
    if not isinstance(sun, Sun):
        raise InputError(f"sun: expected a Sun, got {type(sun).__name__}")
    if sun.elevation_deg >= 90.0:
        return np.zeros(h.shape, bool)
    return point_shadow(h, ps, _sun_direction(sun), sun.elevation_deg)


def sunlit_fraction(heights, pixel_size, sun: Sun, sun_disk: bool = True) -> np.ndarray:
    """Share of direct sunlight that clears the terrain, float32 (H, W) in [0, 1].

    ``sun_disk=True``: the share of the solar disk (radius :data:`synth.shadows.SUN_RADIUS_DEG`)
    above each pixel's horizon in the sun's azimuth, so cast-shadow edges get their penumbra
    (at elevation ``e`` an occluder of height ``z`` spreads it over about
    ``z (1/tan(e - r) - 1/tan(e + r))`` metres). ``sun_disk=False``: a point sun, 0 where
    :func:`cast_shadow_mask` is True, else 1. Self-shadowing (``cos_i <= 0``) is not included.
    """
    h, ps = check_heights(heights, pixel_size)
    if not isinstance(sun, Sun):
        raise InputError(f"sun: expected a Sun, got {type(sun).__name__}")
    if not sun_disk or sun.elevation_deg >= 90.0:
        return (~cast_shadow_mask(h, ps, sun)).astype(np.float32)
    return _disk_sunlit_fraction(h, ps, _sun_direction(sun), sun.elevation_deg)


def default_exposure(heights, pixel_size, sun: Sun, photometry: str = "lunar_lambert",
                     albedo=None, normals: np.ndarray | None = None) -> float:
    """Default exposure (radiance mapped to full scale) for a DEM under ``sun``.

    The :data:`EXPOSURE_PERCENTILE` percentile of the nadir radiance of the sunlit pixels,
    ignoring cast shadows, over the whole DEM (like a camera's auto-exposure on the scene). It
    depends only on the terrain, the sun and the model, never on the shadow switch or the camera
    pose, so all views of one DEM under one sun share it, and images of one terrain under
    different suns have comparable brightness histograms. Falls back to the flat-surface value
    (and to 1.0 at elevation 0) when nothing is lit. ``normals``: optional precomputed
    :func:`surface_normals` of ``heights``.
    """
    h, ps = check_heights(heights, pixel_size)
    _check_photometry(photometry)
    n = surface_normals(h, ps) if normals is None else normals
    return _exposure_of(_direct_nadir(n, sun, photometry, albedo), sun, photometry)


def _exposure_of(unshadowed: np.ndarray, sun: Sun, photometry: str) -> float:
    """:func:`default_exposure` from the direct nadir radiance without cast shadows."""
    step = max(1, int(math.sqrt(unshadowed.size / _EXPOSURE_SAMPLES)))
    sample = unshadowed[::step, ::step]
    sample = sample[sample > 0]
    if sample.size:
        return float(np.percentile(sample, EXPOSURE_PERCENTILE))
    s = math.sin(math.radians(sun.elevation_deg))
    flat = float(reflectance(s, 1.0, 90.0 - sun.elevation_deg, photometry))
    return flat if flat > 0 else 1.0


def cos_incidence(normals: np.ndarray, sun: Sun) -> np.ndarray:
    """Cosine of the incidence angle, float32 (...), for unit normals (..., 3) in image axes."""
    s = sun.vector_image()
    # Explicit sum: BLAS on (..., 3) @ (3,) is slower and thread-hungry on a shared machine.
    return (normals[..., 0] * np.float32(s[0]) + normals[..., 1] * np.float32(s[1])
            + normals[..., 2] * np.float32(s[2]))


def _direct_nadir(normals: np.ndarray, sun: Sun, photometry: str, albedo,
                  cos_i: np.ndarray | None = None) -> np.ndarray:
    """Direct nadir radiance, no cast shadows, float32 (H, W)."""
    if cos_i is None:
        cos_i = cos_incidence(normals, sun)
    cos_e = normals[..., 2]
    rad = reflectance(cos_i, cos_e, 90.0 - sun.elevation_deg, photometry)
    if albedo is not None:
        rad = rad * albedo
    return rad


def _check_albedo(albedo, shape) -> np.ndarray | None:
    if albedo is None:
        return None
    a = np.asarray(albedo, dtype=np.float32)
    if a.shape != tuple(shape):
        raise InputError(f"albedo: shape {a.shape} does not match heights {tuple(shape)}")
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise InputError("albedo: must be finite and non-negative")
    return a


def bounce_field(lit_radiance: np.ndarray, bounce: float) -> np.ndarray:
    """Terrain-bounce light, float32 (H, W): ``bounce`` times the lit radiance blurred with a
    Gaussian of :data:`BOUNCE_SIGMA_PX` pixels, so its mean is ``bounce`` times the mean lit
    radiance and shadows next to bright slopes receive the most."""
    blurred = cv2.GaussianBlur(lit_radiance.astype(np.float32), (0, 0), BOUNCE_SIGMA_PX,
                               borderType=cv2.BORDER_REFLECT)
    return np.float32(bounce) * blurred


def _check_sensor(bounce, gain, noise_std, dtype, exposure, photons_full_scale) -> None:
    if not math.isfinite(bounce) or bounce < 0 or bounce > 1:
        raise InputError(f"bounce {bounce!r}: must be a fraction between 0 and 1")
    if not math.isfinite(gain) or gain <= 0:
        raise InputError(f"gain {gain!r}: must be a positive number")
    if not math.isfinite(noise_std) or noise_std < 0:
        raise InputError(f"noise_std {noise_std!r}: must be >= 0 (fraction of full scale)")
    if dtype not in DTYPES:
        raise InputError(f"dtype {dtype!r}: choose one of {', '.join(DTYPES)}")
    if exposure is not None and (not math.isfinite(exposure) or exposure <= 0):
        raise InputError(f"exposure {exposure!r}: must be a positive radiance")
    if photons_full_scale is not None and (not math.isfinite(photons_full_scale)
                                           or photons_full_scale <= 0):
        raise InputError(f"photons_full_scale {photons_full_scale!r}: must be a positive count")


def quantise(radiance: np.ndarray, exposure: float, gain: float = 1.0, noise_std: float = 0.0,
             dtype: str = "uint8", seed: int | None = None,
             photons_full_scale: float | None = None) -> np.ndarray:
    """Sensor model: ``signal = gain * radiance / exposure`` (1.0 = full scale), optional Poisson
    shot noise (``photons_full_scale`` photo-electrons at full scale), Gaussian read noise of
    ``noise_std`` (fraction of full scale), clip to [0, 1], round to ``dtype`` (uint8/uint16).
    Noise is drawn from ``numpy.random.default_rng(seed)``: same seed, same bytes.
    """
    _check_sensor(0.0, gain, noise_std, dtype, exposure, photons_full_scale)
    signal = np.asarray(radiance, dtype=np.float32) * np.float32(gain / exposure)
    if noise_std > 0 or photons_full_scale is not None:
        rng = np.random.default_rng(seed)
        if photons_full_scale is not None:
            lam = np.clip(signal, 0, None).astype(np.float64) * photons_full_scale
            signal = (rng.poisson(lam) / photons_full_scale).astype(np.float32)
        if noise_std > 0:
            signal = signal + rng.normal(0.0, noise_std, signal.shape).astype(np.float32)
    full = np.iinfo(dtype).max
    return np.rint(np.clip(signal, 0.0, 1.0) * full).astype(dtype)


@dataclass
class OrthoRender:
    """Result of :func:`render_ortho`.

    ``radiance``: float32 (H, W) relative I/F (unit albedo = 1) including bounce light, before
    gain, noise and quantisation. ``image``: uint8/uint16 (H, W). ``shadow``: bool (H, W), True
    where no direct sunlight arrives (umbra of a cast shadow or ``cos_i <= 0``; the penumbra
    counts as lit). ``exposure``: the radiance that was mapped to full scale. ``sunlit``: float32
    (H, W) share of the direct sunlight that clears the terrain (:func:`sunlit_fraction`; all 1
    without cast shadows), None when not computed.
    """

    radiance: np.ndarray
    image: np.ndarray
    shadow: np.ndarray
    sun: Sun
    exposure: float = field(default=1.0)
    sunlit: np.ndarray | None = None


def check_render_inputs(heights, pixel_size, sun, photometry, bounce, gain, noise_std, dtype, exposure,
                        photons_full_scale, albedo):
    """Validate the inputs every renderer shares; returns ``(heights float, pixel_size, albedo)``.
    Raises :class:`InputError` naming the bad option."""
    h, ps = check_heights(heights, pixel_size)
    if not isinstance(sun, Sun):
        raise InputError(f"sun: expected a Sun, got {type(sun).__name__}")
    _check_photometry(photometry)
    _check_sensor(float(bounce), float(gain), float(noise_std), dtype, exposure, photons_full_scale)
    return h, ps, _check_albedo(albedo, h.shape)


def render_ortho(heights, pixel_size, sun: Sun, photometry="lunar_lambert", shadows=True,
                 bounce=0.0, albedo=None, gain=1.0, noise_std=0.0, dtype="uint8", exposure=None,
                 seed=None, photons_full_scale=None, sun_disk=True) -> OrthoRender:
    """Render a DEM as seen by a nadir orthographic camera, one image pixel per DEM pixel.

    ``heights`` float (H, W) metres, ``pixel_size`` metres/pixel, ``photometry`` one of
    :data:`PHOTOMETRY`, ``shadows`` enables cast shadows (self-shadowing ``cos_i <= 0`` always
    applies), ``bounce`` the terrain-bounce fraction (see :func:`bounce_field`), ``albedo``
    optional (H, W) multiplier, ``exposure`` the radiance mapped to full scale (None:
    :func:`default_exposure`). ``sun_disk``: the sun is the 0.53 deg solar disk, so cast-shadow
    edges get a penumbra (direct light times :func:`sunlit_fraction`); False gives the hard edge
    of a point sun. Sensor parameters as in :func:`quantise`.
    """
    h, ps, alb = check_render_inputs(heights, pixel_size, sun, photometry, bounce, gain, noise_std, dtype,
                                     exposure, photons_full_scale, albedo)
    n = surface_normals(h, ps)
    cos_i = cos_incidence(n, sun)
    direct = _direct_nadir(n, sun, photometry, alb, cos_i)
    if exposure is None:
        exposure = _exposure_of(direct, sun, photometry)
    shadow = cos_i <= 0
    sunlit = np.ones(h.shape, np.float32)
    if shadows:
        sunlit = sunlit_fraction(h, ps, sun, sun_disk)
        shadow |= sunlit <= 0
        direct *= sunlit
    direct[shadow] = 0.0
    radiance = direct
    if bounce > 0:
        extra = bounce_field(direct, bounce)
        radiance = direct + (extra if alb is None else extra * alb)
    image = quantise(radiance, exposure, gain, noise_std, dtype, seed, photons_full_scale)
    return OrthoRender(radiance.astype(np.float32, copy=False), image, shadow, sun, float(exposure), sunlit)
