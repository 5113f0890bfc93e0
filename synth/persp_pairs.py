"""Perspective-to-perspective pair datasets with depth and pose ground truth.

For each camera group ``g`` (RNG ``pair_rng(seed, g)``):

* cam0 is nadir (yaw = pitch = roll = 0) at ``altitude_m`` above the terrain below a random map
  point whose nadir footprint lies inside the DEM; it is rendered once under ``cam0_sun``
  (azimuth 0, elevation 4 deg).
* cam1 has yaw 0 and pitch, roll drawn uniformly in (0, ``max_angle_deg``) (15 deg for set "A",
  45 deg for "B"); its centre is cam0's shifted horizontally by up to ``max_translation_m``
  (uniform in a disc) at the same height Z. A draw is kept only if at least ``min_covisibility``
  of cam0's terrain pixels (8-px grid) are visible, unoccluded, in cam1; otherwise redrawn.
* cam1 is rendered under each of ``frame_suns`` (elevation 2-6 step 2 x azimuth 0-315 step 45:
  24 frames); frames with more than ``max_shadow_fraction`` of their terrain pixels in shadow
  are dropped. Each kept frame is one pair (image0 = cam0, image1 = cam1 frame) with index
  ``g * len(frame_suns) + k``.

Files per group in ``cams/GGGGG/``: ``cam0.png``, ``cam0_shadow.png``, ``depth0.npy``,
``depth1.npy`` (float32 camera-z metres, NaN = no terrain), ``frame_KK.png`` and
``frame_KK_shadow.png``. A group's manifest lines are appended together after its files, each
carrying ``group`` and ``group_size``, so resuming keeps only complete groups.
Correspondences avoid pixels without terrain and large shadows (:func:`synth.ground_truth.masked_shadow`).
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from nacbase.errors import InputError, ParameterError
from nacbase.progress import track
from synth.array_files import write_npy, write_png
from synth.camera import PinholeCamera
from synth.dataset_manifest import (CORRESPONDENCE_DECIMALS, FRACTION_DECIMALS, MANIFEST, append_manifest,
                                    make_meta, read_dataset_manifest, sun_to_json)
from synth.dataset_writer import (CORRESPONDENCE_STREAM, begin_dataset, check_output_dataset, finish_dataset,
                                  pair_rng)
from synth.dem_source import resolve_dem
from synth.ground_truth import CameraModel, PerspectiveMapping, masked_shadow, sample_correspondences
from synth.pairs import check_sun
from synth.perspective import render_perspective
from synth.raycast import nadir_position, raycast
from synth.render import PHOTOMETRY, Sun
from synth.view_mapping import correspondences

log = logging.getLogger(__name__)

SET_MAX_ANGLE_DEG: dict[str, float] = {"A": 15.0, "B": 45.0}
CAM0_SUN = Sun(azimuth_deg=0.0, elevation_deg=4.0)
FRAME_SUNS: list[Sun] = [Sun(azimuth_deg=float(az), elevation_deg=float(el))
                         for el in (2, 4, 6) for az in range(0, 360, 45)]
# Co-visibility is estimated on every 8th pixel of cam0 in x and y: enough points for a fraction,
# 64 times cheaper than every pixel.
_COVIS_STEP_PX = 8
# Smallest camera image side, pixels: one co-visibility step, below which the co-visibility
# estimate rests on a single pixel.
_MIN_IMAGE_SIDE_PX = 8
# Tags of the noise streams, apart from the correspondence stream: one per observed frame k, and
# cam0's own (seed sequences take only non-negative entries, so cam0 cannot be "frame -1").
_FRAME_NOISE_STREAM = 7
_CAM0_NOISE_STREAM = 8


@dataclass(frozen=True)
class PerspPairConfig:
    """Perspective pair set settings (angles deg, distances m, image size px). A cam1 draw is kept
    when at least ``min_covisibility`` of cam0's terrain is visible in it (else redrawn, up to
    ``max_tries`` times); a frame is dropped when more than ``max_shadow_fraction`` of its
    terrain pixels lie in shadow."""

    set_name: str = "A"
    max_angle_deg: float = 15.0
    max_translation_m: float = 500.0
    altitude_m: float = 3000.0
    hfov_deg: float = 100.0
    width: int = 640
    height: int = 480
    min_covisibility: float = 0.3
    max_shadow_fraction: float = 0.7
    max_tries: int = 30
    n_correspondences: int = 64
    shadow_opening: int = 2
    photometry: str = "lunar_lambert"
    noise_std: float = 0.0
    cam0_sun: tuple[float, float] = (CAM0_SUN.azimuth_deg, CAM0_SUN.elevation_deg)
    frame_suns: tuple[tuple[float, float], ...] = tuple((s.azimuth_deg, s.elevation_deg) for s in FRAME_SUNS)

    @classmethod
    def for_set(cls, name: str, **overrides) -> "PerspPairConfig":
        """Config of set "A" (pitch/roll up to 15 deg) or "B" (up to 45 deg)."""
        key = str(name).upper()
        if key not in SET_MAX_ANGLE_DEG:
            raise ParameterError("set_name", f"must be A or B (got {name!r})")
        return cls(set_name=key, max_angle_deg=SET_MAX_ANGLE_DEG[key], **overrides)

    def validate(self) -> None:
        """Raise :class:`ParameterError` (naming the field) for settings that cannot produce pairs."""
        if not 0.0 <= self.max_angle_deg < 90.0:
            raise ParameterError("max_angle_deg", f"must be in 0-90 deg (got {self.max_angle_deg})")
        if self.max_translation_m < 0:
            raise ParameterError("max_translation_m", f"must be >= 0 (got {self.max_translation_m})")
        if self.altitude_m <= 0:
            raise ParameterError("altitude_m", f"must be > 0 (got {self.altitude_m})")
        if not 0.0 < self.hfov_deg < 180.0:
            raise ParameterError("hfov_deg", f"must be in (0, 180) deg (got {self.hfov_deg})")
        for name in ("width", "height"):
            if getattr(self, name) < _MIN_IMAGE_SIDE_PX:
                raise ParameterError(name, f"must be at least {_MIN_IMAGE_SIDE_PX} px "
                                           f"(image {self.width}x{self.height})")
        if not 0.0 <= self.min_covisibility <= 1.0:
            raise ParameterError("min_covisibility", f"must be in 0-1 (got {self.min_covisibility})")
        if not 0.0 < self.max_shadow_fraction <= 1.0:
            raise ParameterError("max_shadow_fraction", f"must be in (0, 1] (got {self.max_shadow_fraction})")
        if self.max_tries < 1:
            raise ParameterError("max_tries", f"must be >= 1 (got {self.max_tries})")
        for name in ("n_correspondences", "shadow_opening", "noise_std"):
            if getattr(self, name) < 0:
                raise ParameterError(name, f"must be >= 0 (got {getattr(self, name)})")
        if self.photometry not in PHOTOMETRY:
            raise ParameterError("photometry", f"{self.photometry!r} is unknown "
                                               f"(choose from {', '.join(PHOTOMETRY)})")
        if not self.frame_suns:
            raise ParameterError("frame_suns", "must hold at least one sun")
        check_sun(*self.cam0_sun, "cam0_sun")
        for az, el in self.frame_suns:
            check_sun(az, el, "frame_suns")

    def to_json(self) -> dict:
        d = asdict(self)
        d["cam0_sun"] = list(self.cam0_sun)
        d["frame_suns"] = [list(s) for s in self.frame_suns]
        return d

    def footprint_margin_m(self) -> float:
        """Half-diagonal of the nadir footprint on flat ground (m): cam0 stays this far (plus the
        cam1 translation) inside the DEM edges."""
        half_w = self.altitude_m * math.tan(math.radians(self.hfov_deg) / 2.0)
        return half_w * math.hypot(1.0, self.height / self.width)


def _camera_box(shape: tuple[int, int], pixel_size: float, config: PerspPairConfig) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) world metres allowed for cam0's ground point."""
    margin = config.footprint_margin_m() + config.max_translation_m
    x_max_map, y_min_map = (shape[1] - 1) * pixel_size, -(shape[0] - 1) * pixel_size
    box = (margin, x_max_map - margin, y_min_map + margin, -margin)
    if box[0] > box[1] or box[2] > box[3]:
        raise InputError(
            f"the {shape[1]}x{shape[0]} px DEM ({x_max_map:.0f} m wide) is smaller than the camera "
            f"footprint plus translation ({2 * margin:.0f} m); use a larger DEM or a lower camera altitude")
    return box


def _frame_seed(seed: int, group: int, k: int, stream: int = _FRAME_NOISE_STREAM) -> int:
    tags = [int(seed), int(group), int(k), int(stream)]
    return int(np.random.SeedSequence(tags).generate_state(1)[0])


def _covisibility(depth0: np.ndarray, cam0: PinholeCamera, cam1: PinholeCamera, depth1: np.ndarray) -> float:
    ys, xs = np.mgrid[0:cam0.height:_COVIS_STEP_PX, 0:cam0.width:_COVIS_STEP_PX]
    grid = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    terrain = np.isfinite(depth0[ys.ravel(), xs.ravel()])
    if not terrain.any():
        return 0.0
    _, _, visible = correspondences(depth0, cam0, cam1, depth1, xy0=grid)
    return float(visible[terrain].mean())


@dataclass(frozen=True)
class _Group:
    cam0: PinholeCamera
    cam1: PinholeCamera
    pitch_deg: float
    roll_deg: float
    covisibility: float
    render0: object
    hits1: tuple[np.ndarray, np.ndarray]  # cam1's (depth, surface points), the same under every sun

    @property
    def depth1(self) -> np.ndarray:
        return self.hits1[0]


def _plan_group(group: int, seed: int, heights: np.ndarray, pixel_size: float,
                config: PerspPairConfig) -> _Group | None:
    rng = pair_rng(seed, group)
    x0, x1, y0, y1 = _camera_box(heights.shape, pixel_size, config)
    pos0 = nadir_position(heights, pixel_size, rng.uniform(x0, x1), rng.uniform(y0, y1), config.altitude_m)
    cam0 = PinholeCamera.from_pose(pos0, 0.0, 0.0, 0.0, config.hfov_deg, config.width, config.height)
    sun0 = Sun(azimuth_deg=config.cam0_sun[0], elevation_deg=config.cam0_sun[1])
    r0 = render_perspective(heights, pixel_size, cam0, sun0, photometry=config.photometry,
                            noise_std=config.noise_std,
                            seed=_frame_seed(seed, group, 0, _CAM0_NOISE_STREAM) if config.noise_std > 0 else None)
    for _ in range(config.max_tries):
        pitch, roll = rng.uniform(0.0, config.max_angle_deg, size=2)
        radius = config.max_translation_m * math.sqrt(rng.uniform())
        theta = rng.uniform(0.0, 2.0 * math.pi)
        pos1 = pos0 + np.array([radius * math.cos(theta), radius * math.sin(theta), 0.0])
        cam1 = PinholeCamera.from_pose(pos1, 0.0, float(pitch), float(roll), config.hfov_deg,
                                       config.width, config.height)
        # cam1's depth is the same under every sun: cast rays once, before rendering frames.
        hits1 = raycast(heights, pixel_size, cam1)
        covis = _covisibility(r0.depth, cam0, cam1, hits1[0])
        if covis >= config.min_covisibility:
            return _Group(cam0, cam1, float(pitch), float(roll), covis, r0, hits1)
    log.warning("camera group %d: no cam1 with co-visibility >= %.2f in %d tries",
                group, config.min_covisibility, config.max_tries)
    return None


def _complete_groups(entries: list[dict]) -> tuple[list[dict], set[int]]:
    by_group: dict[int, list[dict]] = {}
    for e in entries:
        by_group.setdefault(int(e["group"]), []).append(e)
    done = {g for g, es in by_group.items() if len(es) == es[0].get("group_size")}
    return [e for e in entries if int(e["group"]) in done], done


def _write_group(out: Path, group: int, seed: int, heights: np.ndarray, pixel_size: float,
                 config: PerspPairConfig, plan: _Group) -> list[dict]:
    sub = f"cams/{group:05d}"
    r0 = plan.render0
    valid0 = np.isfinite(r0.depth)
    exclude0 = masked_shadow(r0.shadow, config.shadow_opening) | ~valid0
    cam0_m, cam1_m = CameraModel.from_camera(plan.cam0), CameraModel.from_camera(plan.cam1)
    mapping = PerspectiveMapping(cam0_m, cam1_m, r0.depth, plan.depth1)
    sun0 = Sun(azimuth_deg=config.cam0_sun[0], elevation_deg=config.cam0_sun[1])
    entries = []
    for k, (az, el) in enumerate(config.frame_suns):
        sun = Sun(azimuth_deg=az, elevation_deg=el)
        r1 = render_perspective(heights, pixel_size, plan.cam1, sun, photometry=config.photometry,
                                noise_std=config.noise_std, hits=plan.hits1,
                                seed=_frame_seed(seed, group, k) if config.noise_std > 0 else None)
        valid1 = np.isfinite(r1.depth)
        shadow_fraction = float(r1.shadow[valid1].mean()) if valid1.any() else 1.0
        if shadow_fraction > config.max_shadow_fraction:
            continue
        rng = np.random.default_rng([int(seed), int(group), int(k), CORRESPONDENCE_STREAM])
        corr = sample_correspondences(mapping, valid0.shape, config.n_correspondences, rng, exclude0,
                                      masked_shadow(r1.shadow, config.shadow_opening) | ~valid1,
                                      valid1.shape)
        if not entries:  # the group's shared files, once it has a frame to keep
            write_png(out / sub / "cam0.png", np.asarray(r0.image, np.uint8))
            write_png(out / sub / "cam0_shadow.png", np.asarray(r0.shadow, bool))
            write_npy(out / sub / "depth0.npy", np.asarray(r0.depth, np.float32))
            write_npy(out / sub / "depth1.npy", np.asarray(plan.depth1, np.float32))
        # Files now, manifest lines after the whole group: renders need not stay in memory.
        write_png(out / sub / f"frame_{k:02d}.png", np.asarray(r1.image, np.uint8))
        write_png(out / sub / f"frame_{k:02d}_shadow.png", np.asarray(r1.shadow, bool))
        entries.append({
            "index": group * len(config.frame_suns) + k, "kind": "perspective", "group": group,
            "group_size": None, "frame": k,
            "image0": f"{sub}/cam0.png", "shadow0": f"{sub}/cam0_shadow.png",
            "image1": f"{sub}/frame_{k:02d}.png", "shadow1": f"{sub}/frame_{k:02d}_shadow.png",
            "depth0": f"{sub}/depth0.npy", "depth1": f"{sub}/depth1.npy",
            "sun0": sun_to_json(sun0), "sun1": sun_to_json(sun),
            "camera0": cam0_m.to_json(), "camera1": cam1_m.to_json(),
            "pitch_deg": round(plan.pitch_deg, FRACTION_DECIMALS),
            "roll_deg": round(plan.roll_deg, FRACTION_DECIMALS),
            "covisibility": round(plan.covisibility, FRACTION_DECIMALS),
            "shadow_fraction0": round(float(r0.shadow[valid0].mean()) if valid0.any() else 1.0,
                                      FRACTION_DECIMALS),
            "shadow_fraction1": round(shadow_fraction, FRACTION_DECIMALS),
            "correspondences": np.round(corr, CORRESPONDENCE_DECIMALS).tolist(),
        })
    for e in entries:
        e["group_size"] = len(entries)
    return entries


def write_persp_pairs(out: str | os.PathLike, dem, n_cams: int,
                      config: PerspPairConfig = PerspPairConfig(), seed: int = 0) -> Path:
    """Write (or resume) a perspective pair set of ``n_cams`` camera groups (up to
    ``len(config.frame_suns)`` pairs each) in directory ``out``.

    ``dem`` is a DEM file path, a :class:`synth.dem_source.DemSpec` or a :class:`synth.dem.Dem`.
    Everything is validated before the first file is written; complete groups already in the
    manifest are skipped, incomplete ones redone. Returns ``out``.
    """
    dem, dem_source = resolve_dem(dem)
    heights = np.ascontiguousarray(dem.heights, np.float32)
    px = float(dem.pixel_size)
    if n_cams < 0:
        raise ParameterError("n_cams", f"must be >= 0 (got {n_cams})")
    config.validate()
    _camera_box(heights.shape, px, config)
    source = {**dem_source, "shape": list(heights.shape), "pixel_size": px,
              "heights_sha1": hashlib.sha1(heights.tobytes()).hexdigest()}
    meta = make_meta("perspective", config.to_json(), seed, source)
    existing, done = _complete_groups(check_output_dataset(out, meta))
    out = Path(out)
    begin_dataset(out, meta, existing)
    todo = [g for g in range(n_cams) if g not in done]
    for group in track(todo, f"camera groups -> {out.name}", len(todo)):
        plan = _plan_group(group, seed, heights, px, config)
        if plan is None:
            continue
        append_manifest(out / MANIFEST, _write_group(out, group, seed, heights, px, config, plan))
    entries = read_dataset_manifest(out / MANIFEST)
    groups = {int(e["group"]) for e in entries}
    finish_dataset(out, meta, {"pairs": len(entries), "camera_groups": len(groups),
                               "correspondences": int(sum(len(e["correspondences"]) for e in entries))})
    log.info("%s: %d perspective pairs in %d camera groups", out, len(entries), len(groups))
    return out


__all__ = ["SET_MAX_ANGLE_DEG", "CAM0_SUN", "FRAME_SUNS", "PerspPairConfig", "write_persp_pairs"]
