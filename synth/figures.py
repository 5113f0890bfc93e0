"""Single-file outputs of the synth CLI: a procedural DEM GeoTIFF, one rendered DEM as a PNG a
person can look at, and the contact sheet of one DEM under several sun azimuths
(``samples/contact_sheet.png``).

Sun azimuth is degrees clockwise from map north (image up), elevation degrees above the horizon.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from nacbase.atomic import check_output_path
from nacbase.errors import InputError
from nacbase.progress import track
from synth.dataset import write_png
from synth.pairs import DemSpec, check_sun, resolve_dem
from synth.render import PHOTOMETRY, Sun, render_ortho

CONTACT_AZIMUTHS: tuple[float, ...] = (0.0, 60.0, 120.0, 180.0, 240.0, 300.0)


def _check_photometry(photometry: str) -> None:
    if photometry not in PHOTOMETRY:
        raise InputError(f"--photometry: {photometry!r} unknown (choose from {', '.join(PHOTOMETRY)})")


def write_procedural_dem(out: str | os.PathLike, shape: tuple[int, int], pixel_size: float = 10.0,
                         preset: str = "highlands", seed: int = 0, overwrite: bool = False) -> Path:
    """Generate a DEM of ``shape`` (rows, cols) at ``pixel_size`` m/px and write it as GeoTIFF
    ``out`` (validated before generating)."""
    from synth.dem import generate_dem
    from synth.dem_io import write_dem

    out = check_output_path(out, overwrite=overwrite)
    if out.suffix.lower() not in (".tif", ".tiff"):
        raise InputError(f"--out {out}: DEM output must be a GeoTIFF (.tif)")
    write_dem(generate_dem(tuple(shape), pixel_size=pixel_size, seed=seed, config=preset), out, overwrite=overwrite)
    return out


def render_png(dem_path: str | os.PathLike, out: str | os.PathLike, azimuth_deg: float,
               elevation_deg: float, photometry: str = "lunar_lambert", noise_std: float = 0.0,
               shadow_mask: str | os.PathLike | None = None, seed: int = 0,
               overwrite: bool = False) -> Path:
    """Render the DEM file ``dem_path`` orthographically under one sun to an 8-bit PNG ``out``
    (one image pixel per DEM pixel); optionally write the cast-shadow mask (255 = shadow) to
    ``shadow_mask``. Everything is validated and the DEM read before any file is written."""
    check_sun(azimuth_deg, elevation_deg)
    _check_photometry(photometry)
    if noise_std < 0:
        raise InputError(f"--noise: {noise_std} must be >= 0")
    outs = [Path(out)] + ([Path(shadow_mask)] if shadow_mask is not None else [])
    for p in outs:
        if p.suffix.lower() != ".png":
            raise InputError(f"{p}: output must be a .png file")
        check_output_path(p, inputs=[dem_path], overwrite=overwrite)
    if len(outs) == 2 and outs[0].resolve() == outs[1].resolve():
        raise InputError(f"--shadow-mask: {outs[1]} is the same file as --out")
    dem, _ = resolve_dem(dem_path)
    r = render_ortho(dem.heights, dem.pixel_size,
                     Sun(azimuth_deg=azimuth_deg, elevation_deg=elevation_deg),
                     photometry=photometry, noise_std=noise_std, dtype="uint8",
                     seed=seed if noise_std > 0 else None)
    write_png(outs[0], np.asarray(r.image, np.uint8))
    if len(outs) == 2:
        write_png(outs[1], np.asarray(r.shadow, bool))
    return outs[0]


def _label(tile: np.ndarray, text: str, sun: Sun) -> np.ndarray:
    """Add a caption strip above ``tile`` with ``text`` and an arrow pointing towards the sun."""
    w = tile.shape[1]
    strip = np.full((30, w), 255, np.uint8)
    cv2.putText(strip, text, (8, 21), cv2.FONT_HERSHEY_SIMPLEX, 0.55, 0, 1, cv2.LINE_AA)
    # Arrow towards the sun, in image axes (x right, y down).
    cx, cy, r = w - 22, 15, 11
    az = math.radians(sun.azimuth_deg)
    tip = (int(round(cx + r * math.sin(az))), int(round(cy - r * math.cos(az))))
    tail = (int(round(cx - r * math.sin(az))), int(round(cy + r * math.cos(az))))
    cv2.arrowedLine(strip, tail, tip, 0, 1, cv2.LINE_AA, tipLength=0.45)
    cv2.circle(strip, tip, 3, 0, -1, cv2.LINE_AA)
    return np.vstack([strip, tile])


def contact_sheet(out: str | os.PathLike, dem: str | os.PathLike | DemSpec = DemSpec((768, 768)),
                  azimuths: Sequence[float] = CONTACT_AZIMUTHS, elevation_deg: float = 2.0,
                  tile: int = 384, columns: int = 3, overwrite: bool = False) -> Path:
    """One DEM rendered under each of ``azimuths`` (deg) at ``elevation_deg``, tiles of ``tile``
    px side (area-downsampled), labelled "az A, el E" with an arrow pointing towards the sun."""
    check_output_path(out, overwrite=overwrite)
    if Path(out).suffix.lower() != ".png":
        raise InputError(f"{out}: contact sheet must be a .png file")
    if not azimuths:
        raise InputError("contact sheet needs at least one azimuth")
    for az in azimuths:
        check_sun(az, elevation_deg)
    if tile < 32 or columns < 1:
        raise InputError(f"--tile {tile} must be >= 32 and columns >= 1")
    d, _ = resolve_dem(dem)
    tiles = []
    for az in track(list(azimuths), "contact sheet", len(azimuths)):
        sun = Sun(azimuth_deg=az, elevation_deg=elevation_deg)
        img = np.asarray(render_ortho(d.heights, d.pixel_size, sun, dtype="uint8").image, np.uint8)
        img = cv2.resize(img, (tile, tile), interpolation=cv2.INTER_AREA)
        tiles.append(_label(img, f"sun az {sun.azimuth_deg:g}, el {sun.elevation_deg:g} deg", sun))
    blank = np.full_like(tiles[0], 255)
    rows = [tiles[i:i + columns] for i in range(0, len(tiles), columns)]
    pad = np.full((tiles[0].shape[0], 4), 255, np.uint8)
    lines = [np.hstack([x for t in (row + [blank] * (columns - len(row))) for x in (t, pad)][:-1])
             for row in rows]
    sheet = np.vstack([x for line in lines for x in (line, np.full((4, line.shape[1]), 255, np.uint8))][:-1])
    write_png(out, sheet)
    return Path(out)
