"""NAC-like sample frames for the mosaic: overlapping crops of one procedural south-polar DEM
("nac" preset, fine-scale craters), each rendered under its own low sun and written as a GeoTIFF
in IAU_2015:30135 with a known georeferencing error; the truth goes to a JSON file.

Frames sit in two staggered rows of three. The default suns step 36 deg in azimuth along the
chain A-B-C-F-E-D (elevations 1.5-6 deg), so the overlap graph is connected and the pair A-D
differs by 180 deg. Deterministic by seed.

Run ``python -m synth.nac_samples samples`` to (re)write ``samples/frames/`` and
``samples/truth.json``.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import rasterio
from affine import Affine

from nacbase.atomic import atomic_output
from nacbase.errors import ParameterError

# (azimuth_deg, elevation_deg) of frames A, B, C (top row) and D, E, F (bottom row). A and D (suns
# 180 deg apart) get the higher elevations: with D's sun at 1.5 deg from the south, their whole
# overlap lay in one cast shadow in D, leaving nothing for any matcher to see.
DEFAULT_SUNS = ((0.0, 5.0), (36.0, 3.0), (72.0, 1.5), (180.0, 6.0), (144.0, 2.5), (108.0, 4.0))
NAMES = ("A", "B", "C", "D", "E", "F")
# The georeferencing errors draw from seed + this, a stream apart from the DEM's (seed itself).
_ERROR_SEED_OFFSET = 1000
# GeoTIFF block side of the written frames, pixels.
_TILE_PX = 256


@dataclass(frozen=True)
class NacSampleConfig:
    """Frame size in pixels (``frame_width`` x ``frame_height``), ``pixel_size`` m/px, fractional
    overlaps between row neighbours (``overlap_x``) and between rows (``overlap_y``), georeferencing
    error magnitudes (``error_px``, min and max, frame pixels), sensor noise (fraction of full
    scale), terrain bounce, DEM preset, CRS and seed. ``suns``: six (azimuth, elevation) degrees."""

    frame_width: int = 800
    frame_height: int = 1600
    pixel_size: float = 1.5
    overlap_x: float = 0.4
    overlap_y: float = 0.3
    error_px: tuple[float, float] = (5.0, 50.0)
    noise_std: float = 0.01
    bounce: float = 0.05
    dem_preset: str = "nac"
    crs: str = "IAU_2015:30135"
    seed: int = 7
    suns: tuple = DEFAULT_SUNS
    pad_px: int = 64


def layout(config: NacSampleConfig) -> tuple[tuple[int, int], list[tuple[int, int]]]:
    """DEM shape (rows, cols) and each frame's top-left (col, row) on the DEM, in DEM pixels."""
    fw, fh = config.frame_width, config.frame_height
    sx = int(round(fw * (1 - config.overlap_x)))
    sy = int(round(fh * (1 - config.overlap_y)))
    p = config.pad_px
    origins = [(p, p), (p + sx, p), (p + 2 * sx, p),
               (p + sx // 2, p + sy), (p + sx // 2 + sx, p + sy), (p + sx // 2 + 2 * sx, p + sy)]
    cols = p + sx // 2 + 2 * sx + fw + p
    rows = p + sy + fh + p
    return (rows, cols), origins


def sample_errors(config: NacSampleConfig) -> list[tuple[float, float]]:
    """Per-frame georeferencing errors (dx, dy) in frame pixels, magnitudes within ``error_px``."""
    rng = np.random.default_rng(config.seed + _ERROR_SEED_OFFSET)
    out = []
    lo, hi = config.error_px
    for _ in range(len(NAMES)):
        mag = rng.uniform(lo, hi)
        ang = rng.uniform(0, 2 * math.pi)
        out.append((round(mag * math.cos(ang), 2), round(mag * math.sin(ang), 2)))
    return out


def render_nac_samples(frames_dir: str | Path, truth_path: str | Path,
                       config: NacSampleConfig = NacSampleConfig()) -> dict:
    """Render the six frames into ``frames_dir`` (``nac_A.tif`` ...) and write the truth JSON.

    Each GeoTIFF's transform is the true one shifted by its error: pixel (x, y) is written at the
    true map position of (x + dx, y + dy). Returns the truth dictionary.
    """
    from synth.dem import generate_dem
    from synth.render import Sun, render_ortho

    if len(config.suns) != len(NAMES):
        raise ParameterError("suns", f"must hold six (azimuth, elevation) pairs (got {len(config.suns)})")
    frames_dir, truth_path = Path(frames_dir), Path(truth_path)
    frames_dir.mkdir(parents=True, exist_ok=True)
    shape, origins = layout(config)
    dem = generate_dem(shape, config.pixel_size, seed=config.seed, config=config.dem_preset, crs=config.crs)
    errors = sample_errors(config)
    fw, fh = config.frame_width, config.frame_height
    records = []
    for k, ((az, el), (c0, r0), (ex, ey)) in enumerate(zip(config.suns, origins, errors)):
        # Render the whole DEM so shadows cast from outside a frame still fall into it.
        render = render_ortho(dem.heights, config.pixel_size, Sun(az, el), bounce=config.bounce,
                              noise_std=config.noise_std, seed=config.seed + k)
        image = render.image[r0:r0 + fh, c0:c0 + fw]
        true_t = dem.transform @ Affine.translation(c0, r0)
        written_t = true_t @ Affine.translation(ex, ey)
        path = frames_dir / f"nac_{NAMES[k]}.tif"
        profile = dict(driver="GTiff", width=fw, height=fh, count=1, dtype=image.dtype.name, crs=dem.crs,
                       transform=written_t, tiled=True, blockxsize=_TILE_PX, blockysize=_TILE_PX, compress="deflate",
                       predictor=2)
        with atomic_output(path) as tmp:
            with rasterio.open(tmp, "w", **profile) as ds:
                ds.write(image, 1)
                # PDS convention: SUB_SOLAR_AZIMUTH is clockwise from the image's right edge, which
                # on this north-up map is grid east (docs/conventions.md)
                ds.update_tags(INCIDENCE_ANGLE=f"{90.0 - el:.3f}", SUB_SOLAR_AZIMUTH=f"{(az - 90.0) % 360.0:.3f}")
        records.append(dict(file=path.name, name=NAMES[k], sun=dict(azimuth_deg=az, elevation_deg=el),
                            dem_origin_px=[c0, r0], true_transform=list(true_t)[:6],
                            written_transform=list(written_t)[:6], error_px=[ex, ey],
                            error_m=[ex * config.pixel_size, -ey * config.pixel_size],
                            shadow_fraction=float(render.shadow[r0:r0 + fh, c0:c0 + fw].mean())))
    truth = dict(config=_jsonable(asdict(config)), dem=dict(shape=list(shape), pixel_size=config.pixel_size,
                                                           seed=config.seed, preset=config.dem_preset,
                                                           crs=config.crs, transform=list(dem.transform)[:6]),
                 frames=records)
    with atomic_output(truth_path) as tmp:
        tmp.write_text(json.dumps(truth, indent=2) + "\n")
    return truth


def dem_from_truth(truth: dict):
    """Regenerate the DEM a truth file was rendered from (a :class:`synth.dem.Dem`)."""
    from synth.dem import generate_dem

    d = truth["dem"]
    return generate_dem(tuple(d["shape"]), d["pixel_size"], seed=d["seed"], config=d["preset"], crs=d["crs"])


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Render the NAC-like sample frames and their truth.")
    parser.add_argument("out", nargs="?", default="samples", help="folder for frames/ and truth.json")
    parser.add_argument("--width", type=int, default=NacSampleConfig.frame_width)
    parser.add_argument("--height", type=int, default=NacSampleConfig.frame_height)
    parser.add_argument("--seed", type=int, default=NacSampleConfig.seed)
    args = parser.parse_args(argv)
    out = Path(args.out)
    cfg = NacSampleConfig(frame_width=args.width, frame_height=args.height, seed=args.seed)
    truth = render_nac_samples(out / "frames", out / "truth.json", cfg)
    for f in truth["frames"]:
        print(f"{f['file']}: sun az {f['sun']['azimuth_deg']:.0f} el {f['sun']['elevation_deg']:.1f} deg, "
              f"error {f['error_px']} px, shadow {f['shadow_fraction']:.0%}")


if __name__ == "__main__":
    main()
