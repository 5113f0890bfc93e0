"""Ortho-to-ortho pair datasets (the reference study's protocol) and their building blocks.

One DEM is rendered under 8 "anchor" suns (elevation 2, 4 deg x azimuth 0, 90, 180, 270) and 60
"observation" suns (elevation 0-4 step 1 x azimuth 0-330 step 30). Each anchor map is cut into a
fixed grid of windows; an observation window is placed at a random offset and paired with an anchor
window it overlaps by at least ``min_overlap`` (fraction of the window area), so the translation
between the two windows varies.

Pair ``i`` is drawn from its own RNG ``pair_rng(seed, i)``: observation sun, anchor sun,
observation window, then one of the overlapping anchor windows, uniformly. image0 is the anchor
window, image1 the observation window; point (x, y) of image0 is (x + dx, y + dy) of image1 with
``(dx, dy) = anchor offset - observation offset`` (pixels, see :mod:`synth.ground_truth`).

Correspondences are sampled on image0 pixel centres and dropped where either image has a *large*
shadow: :func:`synth.ground_truth.masked_shadow` (shadow mask after an opening of ``shadow_opening``
pixels; 0 = every shadow pixel).

Training code samples pairs on the fly with :func:`render_map_stack`, :func:`anchor_window_grid`,
:func:`overlapping_windows` and :func:`synth.ground_truth.sample_correspondences`.
"""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from nacbase.errors import ParameterError
from nacbase.progress import track
from synth.array_files import read_png, write_png
from synth.dataset_manifest import (CORRESPONDENCE_DECIMALS, FRACTION_DECIMALS, MANIFEST, append_manifest,
                                    make_meta, read_dataset_manifest, sun_to_json)
from synth.dataset_writer import (CORRESPONDENCE_STREAM, begin_dataset, check_output_dataset, finish_dataset,
                                  pair_rng)
from synth.dem_source import resolve_dem
from synth.ground_truth import OrthoMapping, masked_shadow, sample_correspondences
from synth.render import RENDER_VERSION, Sun, render_ortho

log = logging.getLogger(__name__)

__all__ = ["ANCHOR_SUNS", "OBSERVATION_SUNS", "Window", "OrthoPairConfig", "MapStack",
           "anchor_window_grid", "overlapping_windows", "random_window", "render_map",
           "render_map_stack", "OrthoPairPlan", "plan_ortho_pair", "cut_ortho_pair",
           "write_ortho_pairs", "check_sun"]

ANCHOR_SUNS: list[Sun] = [Sun(azimuth_deg=float(az), elevation_deg=float(el))
                          for el in (2, 4) for az in (0, 90, 180, 270)]
OBSERVATION_SUNS: list[Sun] = [Sun(azimuth_deg=float(az), elevation_deg=float(el))
                               for el in range(0, 5) for az in range(0, 360, 30)]


# Draws of the observation window before plan_ortho_pair gives up: enough that a min_overlap the
# grid allows is found in practice, few enough to fail fast when none is.
_MAX_WINDOW_DRAWS = 1000
# Sun angles enter the per-sun noise seed in milli-degrees: suns 0.001 deg apart get other noise.
_SUN_SEED_SCALE = 1000


def check_sun(azimuth_deg: float, elevation_deg: float, parameter: str | None = None) -> None:
    """Raise :class:`ParameterError` unless elevation is within 0-90 deg and azimuth is finite.
    The error names ``parameter`` (a sun list) when given, else ``azimuth_deg`` or
    ``elevation_deg``."""
    if not np.isfinite(azimuth_deg):
        if parameter:
            raise ParameterError(parameter, f"holds a sun azimuth of {azimuth_deg}, "
                                            "not a finite number of degrees")
        raise ParameterError("azimuth_deg", f"must be a finite number of degrees (got {azimuth_deg})")
    if not (np.isfinite(elevation_deg) and 0.0 <= elevation_deg <= 90.0):
        if parameter:
            raise ParameterError(parameter, f"holds a sun elevation of {elevation_deg} deg, outside 0-90 deg")
        raise ParameterError("elevation_deg", f"must be within 0-90 deg (got {elevation_deg})")


@dataclass(frozen=True)
class Window:
    """A window of a map in pixels: top-left corner (col, row) and size (width, height)."""

    col: int
    row: int
    width: int
    height: int

    @property
    def slices(self) -> tuple[slice, slice]:
        """Array slices ``[rows, cols]``."""
        return slice(self.row, self.row + self.height), slice(self.col, self.col + self.width)

    def overlap_fraction(self, other: "Window") -> float:
        """Intersection area / this window's area."""
        w = min(self.col + self.width, other.col + other.width) - max(self.col, other.col)
        h = min(self.row + self.height, other.row + other.height) - max(self.row, other.row)
        return max(w, 0) * max(h, 0) / float(self.width * self.height)

    def to_list(self) -> list[int]:
        return [self.col, self.row, self.width, self.height]


def _check_window(map_shape: tuple[int, int], window: tuple[int, int]) -> tuple[int, int]:
    w, h = int(window[0]), int(window[1])
    if w <= 0 or h <= 0:
        raise ParameterError("window", f"must be positive (got {w}x{h})")
    if w > map_shape[1] or h > map_shape[0]:
        raise ParameterError("window", f"{w}x{h} is larger than the {map_shape[1]}x{map_shape[0]} map")
    return w, h


def anchor_window_grid(map_shape: tuple[int, int], window: tuple[int, int] = (640, 480)) -> list[Window]:
    """The fixed grid of anchor windows: non-overlapping ``window`` = (width, height) tiles,
    centred in the map ``(H, W)``, row-major order."""
    w, h = _check_window(map_shape, window)
    nx, ny = map_shape[1] // w, map_shape[0] // h
    c0, r0 = (map_shape[1] - nx * w) // 2, (map_shape[0] - ny * h) // 2
    return [Window(c0 + i * w, r0 + j * h, w, h) for j in range(ny) for i in range(nx)]


def overlapping_windows(window: Window, grid: Sequence[Window], min_overlap: float = 0.3) -> list[int]:
    """Indices of ``grid`` windows overlapping ``window`` by at least ``min_overlap`` of its area."""
    return [k for k, g in enumerate(grid) if window.overlap_fraction(g) >= min_overlap]


def random_window(map_shape: tuple[int, int], window: tuple[int, int], rng: np.random.Generator) -> Window:
    """A window at a uniformly random whole-pixel offset fully inside the map ``(H, W)``."""
    w, h = _check_window(map_shape, window)
    return Window(int(rng.integers(0, map_shape[1] - w + 1)), int(rng.integers(0, map_shape[0] - h + 1)), w, h)


@dataclass(frozen=True)
class OrthoPairConfig:
    """Ortho pair set settings. ``window`` is (width, height) px; ``min_overlap`` a fraction of the
    window area; ``shadow_opening`` px (see :func:`masked_shadow`); suns as (azimuth, elevation) deg."""

    window: tuple[int, int] = (640, 480)
    min_overlap: float = 0.3
    n_correspondences: int = 64
    shadow_opening: int = 2
    photometry: str = "lunar_lambert"
    noise_std: float = 0.0
    anchor_suns: tuple[tuple[float, float], ...] = tuple((s.azimuth_deg, s.elevation_deg) for s in ANCHOR_SUNS)
    observation_suns: tuple[tuple[float, float], ...] = tuple((s.azimuth_deg, s.elevation_deg) for s in OBSERVATION_SUNS)

    def validate(self, map_shape: tuple[int, int]) -> None:
        """Raise :class:`ParameterError` (naming the field) for settings that cannot produce
        pairs on this map."""
        _check_window(map_shape, self.window)
        if not 0.0 < self.min_overlap <= 1.0:
            raise ParameterError("min_overlap", f"must be in (0, 1] (got {self.min_overlap})")
        for name in ("n_correspondences", "shadow_opening", "noise_std"):
            if getattr(self, name) < 0:
                raise ParameterError(name, f"must be >= 0 (got {getattr(self, name)})")
        for name in ("anchor_suns", "observation_suns"):
            if not getattr(self, name):
                raise ParameterError(name, "must hold at least one sun")
            for az, el in getattr(self, name):
                check_sun(az, el, name)
        if not anchor_window_grid(map_shape, self.window):
            raise ParameterError("window", f"{self.window} leaves no anchor window in the map")

    def to_json(self) -> dict:
        d = asdict(self)
        d["window"] = list(self.window)
        d["anchor_suns"] = [list(s) for s in self.anchor_suns]
        d["observation_suns"] = [list(s) for s in self.observation_suns]
        return d


# ---------------------------------------------------------------------------------------------
# rendered maps


@dataclass(frozen=True)
class MapStack:
    """Rendered maps of one DEM: uint8 images (H, W) and bool cast-shadow masks, one per sun."""

    suns: tuple[Sun, ...]
    images: tuple[np.ndarray, ...] = field(repr=False)
    shadows: tuple[np.ndarray, ...] = field(repr=False)

    def __len__(self) -> int:
        return len(self.suns)


def _heights_and_px(dem, pixel_size: float | None) -> tuple[np.ndarray, float]:
    heights = getattr(dem, "heights", dem)
    px = pixel_size if pixel_size is not None else getattr(dem, "pixel_size", None)
    if px is None:
        raise ParameterError("pixel_size", "is required when a plain height array is given")
    return np.asarray(heights, np.float32), float(px)


def _render_key(heights: np.ndarray, pixel_size: float, photometry: str, noise_std: float, seed: int) -> str:
    h = hashlib.sha1(np.ascontiguousarray(heights).tobytes())
    h.update(repr((heights.shape, float(pixel_size), photometry, float(noise_std), int(seed),
                   RENDER_VERSION)).encode())
    return h.hexdigest()[:16]


def _sun_seed(seed: int, sun: Sun) -> int:
    # Noise differs per sun but is a pure function of (seed, sun), so cached and fresh maps agree.
    return int(np.random.SeedSequence([int(seed), int(round(sun.azimuth_deg * _SUN_SEED_SCALE)),
                                       int(round(sun.elevation_deg * _SUN_SEED_SCALE))]).generate_state(1)[0])


def render_map(dem, sun: Sun, pixel_size: float | None = None, photometry: str = "lunar_lambert",
               noise_std: float = 0.0, seed: int = 0,
               cache_dir: str | os.PathLike | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Render one whole map: ``(image uint8 (H, W), shadow bool (H, W))``.

    ``dem`` is a :class:`synth.dem.Dem` or a float32 height array (m, then ``pixel_size`` m/px is
    required). With ``cache_dir`` the map is stored as PNGs under a key of the heights and render
    settings, and read back instead of rendered on later calls.
    """
    heights, px = _heights_and_px(dem, pixel_size)
    check_sun(sun.azimuth_deg, sun.elevation_deg)
    paths = None
    if cache_dir is not None:
        key = _render_key(heights, px, photometry, noise_std, seed)
        stem = f"az{sun.azimuth_deg:06.2f}_el{sun.elevation_deg:05.2f}"
        base = Path(cache_dir) / key
        paths = base / f"{stem}.png", base / f"{stem}_shadow.png"
        if paths[0].is_file() and paths[1].is_file():
            return read_png(paths[0]), read_png(paths[1]) > 0
    r = render_ortho(heights, px, sun, photometry=photometry, shadows=True, noise_std=noise_std,
                     dtype="uint8", seed=_sun_seed(seed, sun) if noise_std > 0 else None)
    image, shadow = np.asarray(r.image, np.uint8), np.asarray(r.shadow, bool)
    if paths is not None:
        write_png(paths[0], image)
        write_png(paths[1], shadow)
    return image, shadow


def render_map_stack(dem, suns: Sequence[Sun], pixel_size: float | None = None,
                     photometry: str = "lunar_lambert", noise_std: float = 0.0, seed: int = 0,
                     cache_dir: str | os.PathLike | None = None, description: str = "render maps") -> MapStack:
    """Render (or read from ``cache_dir``) the maps of ``dem`` under each of ``suns``."""
    images, shadows = [], []
    for sun in track(list(suns), description, len(suns)):
        img, sh = render_map(dem, sun, pixel_size, photometry, noise_std, seed, cache_dir)
        images.append(img)
        shadows.append(sh)
    return MapStack(tuple(suns), tuple(images), tuple(shadows))


# ---------------------------------------------------------------------------------------------
# pair sets


@dataclass(frozen=True)
class OrthoPairPlan:
    """Pair ``index``: indices into the config's anchor / observation sun lists and the two
    windows (image0 = anchor window, image1 = observation window)."""

    index: int
    anchor_sun: int
    observation_sun: int
    window0: Window  # anchor window (image0)
    window1: Window  # observation window (image1)


def plan_ortho_pair(index: int, seed: int, config: OrthoPairConfig, grid: list[Window],
                    map_shape: tuple[int, int]) -> OrthoPairPlan:
    """Draw pair ``index`` from ``pair_rng(seed, index)``: suns, observation window and one
    anchor window of ``grid`` overlapping it by at least ``config.min_overlap``."""
    rng = pair_rng(seed, index)
    obs = int(rng.integers(len(config.observation_suns)))
    anc = int(rng.integers(len(config.anchor_suns)))
    for _ in range(_MAX_WINDOW_DRAWS):
        w1 = random_window(map_shape, config.window, rng)
        hits = overlapping_windows(w1, grid, config.min_overlap)
        if hits:
            return OrthoPairPlan(index, anc, obs, grid[hits[int(rng.integers(len(hits)))]], w1)
    raise ParameterError("min_overlap", f"{config.min_overlap} leaves no observation window overlapping "
                                        "the anchor grid enough")


def cut_ortho_pair(plan: OrthoPairPlan, seed: int, config: OrthoPairConfig,
                   anchor_map: tuple[np.ndarray, np.ndarray],
                   observation_map: tuple[np.ndarray, np.ndarray]) -> dict:
    """Cut a planned pair from its two rendered maps ``(image, shadow)`` and sample its
    correspondences. Returns ``{"image0", "image1", "shadow0", "shadow1", "offset" (dx, dy) px,
    "window0", "window1", "correspondences" (N, 4)}``."""
    img0 = anchor_map[0][plan.window0.slices]
    sh0 = anchor_map[1][plan.window0.slices]
    img1 = observation_map[0][plan.window1.slices]
    sh1 = observation_map[1][plan.window1.slices]
    dx, dy = plan.window0.col - plan.window1.col, plan.window0.row - plan.window1.row
    # A separate stream for correspondences, so changing their number leaves the windows alone.
    rng = np.random.default_rng([int(seed), int(plan.index), CORRESPONDENCE_STREAM])
    corr = sample_correspondences(OrthoMapping(dx, dy, img1.shape), img0.shape, config.n_correspondences,
                                  rng, masked_shadow(sh0, config.shadow_opening),
                                  masked_shadow(sh1, config.shadow_opening), img1.shape)
    return {"image0": img0, "image1": img1, "shadow0": sh0, "shadow1": sh1, "offset": (dx, dy),
            "window0": plan.window0, "window1": plan.window1, "correspondences": corr}


def _source_of(dem, dem_source: dict | None) -> dict:
    heights = np.asarray(getattr(dem, "heights", dem), np.float32)
    src = dict(dem_source or {})
    src["shape"] = list(heights.shape)
    src["pixel_size"] = float(getattr(dem, "pixel_size", src.get("pixel_size", 0.0)))
    src["heights_sha1"] = hashlib.sha1(np.ascontiguousarray(heights).tobytes()).hexdigest()
    return src




def write_ortho_pairs(out: str | os.PathLike, dem, n_pairs: int, config: OrthoPairConfig = OrthoPairConfig(),
                      seed: int = 0, split: str = "train",
                      cache_dir: str | os.PathLike | None = None) -> Path:
    """Write (or resume) an ortho pair set of ``n_pairs`` pairs in directory ``out``.

    ``dem`` is a DEM file path, a :class:`synth.dem_source.DemSpec` or a :class:`synth.dem.Dem`. ``split``
    ("train", or "seen"/"unseen" for test sets: the training DEM with another seed, or another
    DEM / region) is part of the set's identity in meta.json with the config, seed and DEM.
    Everything is validated before the first file is written; pairs already in the manifest are
    skipped. ``cache_dir`` optionally keeps the rendered maps as PNGs. Returns ``out``.
    """
    dem, meta = _ortho_set_identity(dem, n_pairs, config, seed, split)
    existing = check_output_dataset(out, meta)
    done = {e["index"] for e in existing}
    out = Path(out)
    begin_dataset(out, meta, existing)
    map_shape = np.asarray(getattr(dem, "heights", dem)).shape
    grid = anchor_window_grid(map_shape, config.window)
    plans = [plan_ortho_pair(i, seed, config, grid, map_shape) for i in range(n_pairs) if i not in done]
    if plans:
        _write_planned_pairs(out, dem, plans, config, seed, cache_dir)
    entries = read_dataset_manifest(out / MANIFEST)
    finish_dataset(out, meta, {"pairs": len(entries),
                               "correspondences": int(sum(len(e["correspondences"]) for e in entries))})
    log.info("%s: %d ortho pairs", out, len(entries))
    return out


def _ortho_set_identity(dem, n_pairs: int, config: OrthoPairConfig, seed: int,
                        split: str) -> tuple[object, dict]:
    """Resolve and validate the inputs of :func:`write_ortho_pairs`: ``(dem, meta identity)``."""
    dem, dem_source = resolve_dem(dem)
    heights = np.asarray(getattr(dem, "heights", dem))
    if heights.ndim != 2:
        raise ParameterError("dem", f"must be a 2-D height map (got shape {heights.shape})")
    if n_pairs < 0:
        raise ParameterError("n_pairs", f"must be >= 0 (got {n_pairs})")
    config.validate(heights.shape)
    return dem, make_meta("ortho", {**config.to_json(), "split": split}, seed, _source_of(dem, dem_source))


def _write_planned_pairs(out: Path, dem, plans: list[OrthoPairPlan], config: OrthoPairConfig, seed: int,
                         cache_dir: str | os.PathLike | None) -> None:
    """Render the maps that ``plans`` need and write each pair (files, then its manifest line)."""
    anchor_suns = [Sun(azimuth_deg=a, elevation_deg=e) for a, e in config.anchor_suns]
    obs_suns = [Sun(azimuth_deg=a, elevation_deg=e) for a, e in config.observation_suns]
    render = dict(photometry=config.photometry, noise_std=config.noise_std, seed=seed, cache_dir=cache_dir)
    needed = sorted({p.anchor_sun for p in plans})
    stack = render_map_stack(dem, [anchor_suns[k] for k in needed], description="anchor maps", **render)
    anchors = {k: (stack.images[j], stack.shadows[j]) for j, k in enumerate(needed)}
    # One observation map in memory at a time: pairs grouped by observation sun.
    plans = sorted(plans, key=lambda p: (p.observation_sun, p.index))
    current, obs_map = None, None
    for plan in track(plans, f"ortho pairs -> {out.name}", len(plans)):
        if plan.observation_sun != current:
            current = plan.observation_sun
            obs_map = render_map(dem, obs_suns[current], **render)
        pair = cut_ortho_pair(plan, seed, config, anchors[plan.anchor_sun], obs_map)
        entry = _write_ortho_pair(out, plan, pair, anchor_suns[plan.anchor_sun], obs_suns[plan.observation_sun])
        append_manifest(out / MANIFEST, [entry])


def _write_ortho_pair(out: Path, plan: OrthoPairPlan, pair: dict, sun0: Sun, sun1: Sun) -> dict:
    """Write one cut pair's images and masks under ``out``; return its manifest entry."""
    stem = f"{plan.index:06d}"
    files = {"image0": f"images/{stem}_0.png", "image1": f"images/{stem}_1.png",
             "shadow0": f"masks/{stem}_0.png", "shadow1": f"masks/{stem}_1.png"}
    for key, rel in files.items():
        write_png(out / rel, pair[key])
    return {"index": plan.index, "kind": "ortho", **files,
            "sun0": sun_to_json(sun0), "sun1": sun_to_json(sun1),
            "offset": [int(pair["offset"][0]), int(pair["offset"][1])],
            "window0": plan.window0.to_list(), "window1": plan.window1.to_list(),
            "shadow_fraction0": round(float(pair["shadow0"].mean()), FRACTION_DECIMALS),
            "shadow_fraction1": round(float(pair["shadow1"].mean()), FRACTION_DECIMALS),
            "correspondences": np.round(pair["correspondences"], CORRESPONDENCE_DECIMALS).tolist()}
