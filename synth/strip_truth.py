"""Truth of a simulated strip (:mod:`synth.strip`): where every line truly is.

Files beside ``STRIP.tif``:

- ``STRIP.truth.npy``: float64 (lines, 4), row ``y`` = ``[dx, dy, drift_dx, drift_dy]`` in
  image pixels. ``(dx, dy)`` is the total pointing error of line ``y``: image point ``(x, y)``
  (pixel-centre origin, x = sample, y = line) shows the ground that the GeoTIFF's nominal
  transform puts at image point ``(x + dx, y + dy)``, i.e. its true map position is
  ``nominal_transform * (x + dx + 0.5, y + dy + 0.5)`` (rasterio's ``Affine`` is corner based).
  ``drift_*`` is the smooth part alone; ``dx - drift_dx`` is the jitter.
- ``STRIP.truth.json``: ``format`` (this layout's name and version), ``image`` (file name,
  width, lines, bits), ``nominal_transform`` (six rasterio Affine terms, pixel corner, metres),
  ``crs``, ``pixel_size_m``, ``sun`` (azimuth clockwise from map north, elevation, degrees),
  ``dem`` (seed, preset, pixel size, grid transform: what regenerates the
  :class:`synth.dem_tiles.TiledDem`), ``error`` (the pointing-error settings, the jitter periods
  in lines per axis, and the measured drift peak and jitter RMS in pixels), ``exposure``,
  ``config`` (every :class:`synth.strip.StripConfig` field) and ``truth_npy`` (the .npy's
  name and column names).

:func:`load_truth` reads both back; :meth:`StripTruth.true_map` gives true map positions.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from affine import Affine

from nacbase.atomic import atomic_output
from nacbase.errors import DatasetError
from nacbase.geo import pixel_centre_to_map

#: Name and version of the truth layout, stored in the JSON.
TRUTH_FORMAT = "nacmosaic-strip-truth/1"
COLUMNS = ("dx_px", "dy_px", "drift_dx_px", "drift_dy_px")


def truth_paths(image: str | Path) -> tuple[Path, Path]:
    """``(STRIP.truth.json, STRIP.truth.npy)`` beside ``image``."""
    image = Path(image)
    stem = image.with_suffix("")
    return Path(f"{stem}.truth.json"), Path(f"{stem}.truth.npy")


def write_truth(image: Path, config, err, exposure: float) -> dict:
    """Write the truth of a strip rendered into ``image``; returns the JSON dictionary."""
    json_path, npy_path = truth_paths(image)
    table = np.concatenate([err.total, err.drift], axis=1)
    with atomic_output(npy_path) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, table)
    dem = config.dem
    jitter_rms = float(np.sqrt(np.mean(np.sum(err.jitter ** 2, axis=1))))
    truth = dict(
        format=TRUTH_FORMAT,
        image=dict(file=Path(image).name, width=config.width, lines=config.lines, bits=config.bits),
        nominal_transform=list(config.nominal_transform)[:6], crs=config.crs, pixel_size_m=config.pixel_size,
        sun=dict(azimuth_deg=config.sun.azimuth_deg, elevation_deg=config.sun.elevation_deg),
        dem=dict(seed=dem.seed, preset=dem.preset, pixel_size_m=dem.pixel_size,
                 transform=list(dem.transform)[:6], tile_px=dem.tile_px,
                 coarse_factor=dem.coarse_factor, margin_px=dem.margin_px),
        error=dict(dataclasses.asdict(config.error), jitter_periods_lines=err.jitter_periods.tolist(),
                   drift_peak_px=float(np.hypot(err.drift[:, 0], err.drift[:, 1]).max()),
                   jitter_rms_px=jitter_rms),
        exposure=exposure, config=_jsonable(dataclasses.asdict(config)),
        truth_npy=dict(file=npy_path.name, columns=list(COLUMNS), units="pixels",
                       convention="image point (x, y), (0, 0) = centre of the top-left pixel, shows nominal (x + dx, y + dy)"))
    with atomic_output(json_path) as tmp:
        tmp.write_text(json.dumps(truth, indent=2) + "\n")
    return truth


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


@dataclass(frozen=True)
class StripTruth:
    """A strip's truth: ``meta`` (the JSON), ``table`` float64 (lines, 4) (see module doc)."""

    meta: dict
    table: np.ndarray

    @property
    def nominal_transform(self) -> Affine:
        return Affine(*self.meta["nominal_transform"])

    @property
    def error(self) -> np.ndarray:
        """Total per-line error ``(dx, dy)``, float64 (lines, 2) pixels."""
        return self.table[:, :2]

    def true_points(self, points_xy: np.ndarray) -> np.ndarray:
        """Image points (N, 2) -> the nominal image points they truly show, (N, 2) pixels; ``dx``,
        ``dy`` are interpolated linearly between lines for fractional ``y``."""
        pts = np.asarray(points_xy, np.float64).reshape(-1, 2)
        lines = np.arange(self.table.shape[0])
        dx = np.interp(pts[:, 1], lines, self.table[:, 0])
        dy = np.interp(pts[:, 1], lines, self.table[:, 1])
        return pts + np.stack([dx, dy], axis=1)

    def true_map(self, points_xy: np.ndarray) -> np.ndarray:
        """True map positions (metres, (N, 2)) of image points (N, 2) (pixel-centre origin)."""
        return pixel_centre_to_map(self.nominal_transform, self.true_points(points_xy))


def load_truth(image_or_json: str | Path) -> StripTruth:
    """Read a strip's truth, given the strip image or its ``.truth.json``."""
    p = Path(image_or_json)
    json_path = p if p.name.endswith(".truth.json") else truth_paths(p)[0]
    try:
        meta = json.loads(json_path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{json_path}: cannot read strip truth ({exc})") from None
    if meta.get("format") != TRUTH_FORMAT:
        raise DatasetError(f"{json_path}: not a strip truth (format {meta.get('format')!r}, expected {TRUTH_FORMAT})")
    npy = json_path.parent / meta["truth_npy"]["file"]
    try:
        table = np.load(npy, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{npy}: cannot read strip truth table ({exc})") from None
    if table.shape != (meta["image"]["lines"], len(COLUMNS)):
        raise DatasetError(f"{npy}: shape {table.shape}, expected ({meta['image']['lines']}, {len(COLUMNS)})")
    return StripTruth(meta=meta, table=table)
