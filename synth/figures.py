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
from nacbase.errors import InputError, ParameterError
from nacbase.memory import check_memory
from nacbase.progress import track
from synth.array_files import write_png
from synth.dem_source import DemSpec, resolve_dem
from synth.pairs import check_sun
from synth.render import PHOTOMETRY, Sun, render_ortho

CONTACT_AZIMUTHS: tuple[float, ...] = (0.0, 60.0, 120.0, 180.0, 240.0, 300.0)
# Smallest contact-sheet tile side, pixels: the caption and sun arrow need that much width.
MIN_TILE_PX = 32
#: peak memory of generate_dem per DEM pixel (bytes): its FFT relief holds several complex128
#: planes at once (measured peak RSS: 68 B/px at 2048 x 2048, 81 at 1024 x 1024)
DEM_PEAK_BYTES_PER_PIXEL = 64

# Caption strip of a contact-sheet tile (pixels): height, text origin, font scale, and the sun
# arrow's centre offset from the right edge, centre row and half length.
_CAPTION_HEIGHT_PX = 30
_CAPTION_TEXT_ORIGIN = (8, 21)
_CAPTION_FONT_SCALE = 0.55
_ARROW_RIGHT_PX, _ARROW_ROW_PX, _ARROW_HALF_PX = 22, 15, 11
_ARROW_TIP_LENGTH = 0.45  # of the arrow's length
_ARROW_DOT_RADIUS_PX = 3  # a dot marks the tip, so the direction reads at thumbnail size
# White gap between tiles, pixels.
_GAP_PX = 4


def _check_photometry(photometry: str) -> None:
    if photometry not in PHOTOMETRY:
        raise ParameterError("photometry", f"{photometry!r} is unknown (choose from {', '.join(PHOTOMETRY)})")


def write_procedural_dem(out: str | os.PathLike, shape: tuple[int, int], pixel_size: float = 10.0,
                         preset: str = "highlands", seed: int = 0, overwrite: bool = False) -> Path:
    """Generate a DEM of ``shape`` (rows, cols) at ``pixel_size`` m/px and write it as GeoTIFF
    ``out`` (validated before generating)."""
    from synth.dem import generate_dem
    from synth.dem_io import write_dem

    out = check_output_path(out, overwrite=overwrite)
    if out.suffix.lower() not in (".tif", ".tiff"):
        raise ParameterError("out", f"{out} must be a GeoTIFF (.tif)")
    rows, cols = shape
    check_memory("size", DEM_PEAK_BYTES_PER_PIXEL * rows * cols, f"{cols}x{rows}")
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
        raise ParameterError("noise_std", f"must be >= 0 (got {noise_std})")
    outs = [Path(out)] + ([Path(shadow_mask)] if shadow_mask is not None else [])
    for p in outs:
        if p.suffix.lower() != ".png":
            raise InputError(f"{p}: output must be a .png file")
        check_output_path(p, inputs=[dem_path], overwrite=overwrite)
    if len(outs) == 2 and outs[0].resolve() == outs[1].resolve():
        raise ParameterError("shadow_mask", f"{outs[1]} is the same file as the rendered image")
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
    strip = np.full((_CAPTION_HEIGHT_PX, w), 255, np.uint8)
    cv2.putText(strip, text, _CAPTION_TEXT_ORIGIN, cv2.FONT_HERSHEY_SIMPLEX, _CAPTION_FONT_SCALE, 0, 1,
                cv2.LINE_AA)
    # Arrow towards the sun, in image axes (x right, y down).
    cx, cy, r = w - _ARROW_RIGHT_PX, _ARROW_ROW_PX, _ARROW_HALF_PX
    az = math.radians(sun.azimuth_deg)
    tip = (int(round(cx + r * math.sin(az))), int(round(cy - r * math.cos(az))))
    tail = (int(round(cx - r * math.sin(az))), int(round(cy + r * math.cos(az))))
    cv2.arrowedLine(strip, tail, tip, 0, 1, cv2.LINE_AA, tipLength=_ARROW_TIP_LENGTH)
    cv2.circle(strip, tip, _ARROW_DOT_RADIUS_PX, 0, -1, cv2.LINE_AA)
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
        raise ParameterError("azimuths", "must hold at least one azimuth")
    for az in azimuths:
        check_sun(az, elevation_deg)
    if tile < MIN_TILE_PX:
        raise ParameterError("tile", f"must be >= {MIN_TILE_PX} px (got {tile})")
    if columns < 1:
        raise ParameterError("columns", f"must be >= 1 (got {columns})")
    d, _ = resolve_dem(dem)
    tiles = []
    for az in track(list(azimuths), "contact sheet", len(azimuths)):
        sun = Sun(azimuth_deg=az, elevation_deg=elevation_deg)
        img = np.asarray(render_ortho(d.heights, d.pixel_size, sun, dtype="uint8").image, np.uint8)
        img = cv2.resize(img, (tile, tile), interpolation=cv2.INTER_AREA)
        tiles.append(_label(img, f"sun az {sun.azimuth_deg:g}, el {sun.elevation_deg:g} deg", sun))
    blank = np.full_like(tiles[0], 255)
    rows = [tiles[i:i + columns] for i in range(0, len(tiles), columns)]
    pad = np.full((tiles[0].shape[0], _GAP_PX), 255, np.uint8)
    lines = [np.hstack([x for t in (row + [blank] * (columns - len(row))) for x in (t, pad)][:-1])
             for row in rows]
    sheet = np.vstack([x for line in lines
                       for x in (line, np.full((_GAP_PX, line.shape[1]), 255, np.uint8))][:-1])
    write_png(out, sheet)
    return Path(out)
