"""A ground-control test scene: frames rendered from a fine DEM, and that DEM given coarser.

For ``nacmosaic build --dem``: each frame is a nadir render of a fine procedural DEM (one
photometric model, noise, bounce light) written as a GeoTIFF whose georeferencing is off by a
known error; the DEM a build gets is the fine one block-averaged to a coarser pixel (as LOLA is
to NAC). Frames sit in a row of ``n_frames`` with ``overlap`` of their width shared.

Conventions (docs/conventions.md): transforms are rasterio ``Affine`` (pixel corners), errors are
frame pixels (x right, y down): pixel (x, y) of a written frame shows the ground truly at
(x + dx, y + dy). Sun azimuth is degrees clockwise from map north. Deterministic by seed.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import rasterio
from affine import Affine

from nacbase.atomic import atomic_output
from nacbase.errors import ParameterError

#: suns (azimuth, elevation) degrees of the frames, in order, 90 deg apart (the learned matcher's
#: ground; SIFT needs neighbours' suns closer)
TIE_SUNS = ((30.0, 8.0), (120.0, 6.0), (210.0, 9.0), (300.0, 7.0))
#: the georeferencing errors draw from seed + this, a stream apart from the DEM's
_ERROR_SEED_OFFSET = 2000


@dataclass(frozen=True)
class TieSceneConfig:
    """Frame size (pixels), fine DEM pixel (m), coarse DEM pixel (m; a multiple of the fine pixel
    the DEM side divides exactly), overlap between neighbours (share of the width), error
    magnitudes (frame pixels), the frames' photometry, noise (fraction of full scale), bounce,
    DEM preset, CRS, seed, frame count, padding (fine pixels) around the frames and the suns
    (azimuth, elevation degrees; frame n gets ``suns[n % len(suns)]``)."""

    frame_width: int = 320
    frame_height: int = 320
    fine_pixel_m: float = 1.5
    coarse_pixel_m: float = 5.0
    overlap: float = 0.4
    error_px: tuple[float, float] = (20.0, 60.0)
    photometry: str = "lommel_seeliger"
    noise_std: float = 0.02
    bounce: float = 0.05
    dem_preset: str = "nac"
    crs: str = "IAU_2015:30135"
    seed: int = 11
    n_frames: int = 3
    pad_px: int = 80
    suns: tuple = TIE_SUNS


def _dem_shape(config: TieSceneConfig) -> tuple[tuple[int, int], list[int], int]:
    """Fine DEM (rows, cols), each frame's left column, and the block side (fine px) that the
    coarse pixel averages; both DEM sides are whole blocks."""
    block = config.coarse_pixel_m / config.fine_pixel_m
    step = int(round(config.frame_width * (1 - config.overlap)))
    cols = 2 * config.pad_px + step * (config.n_frames - 1) + config.frame_width
    rows = 2 * config.pad_px + config.frame_height
    # sides that hold a whole number of coarse pixels (the fine:coarse ratio may be 10:3)
    unit = _whole_unit(block)
    cols, rows = int(math.ceil(cols / unit) * unit), int(math.ceil(rows / unit) * unit)
    return (rows, cols), [config.pad_px + n * step for n in range(config.n_frames)], unit


def _whole_unit(block: float) -> int:
    """The smallest whole number of fine pixels that is a whole number of coarse pixels."""
    for n in range(1, 101):
        if abs(n / block - round(n / block)) < 1e-9:
            return n
    raise ParameterError("coarse_pixel_m", "must be a simple ratio (p/q, q <= 100) of fine_pixel_m")


def coarse_dem(heights: np.ndarray, factor: float) -> np.ndarray:
    """``heights`` area-averaged by ``factor`` (coarse pixel / fine pixel, the sides dividing
    into whole coarse pixels)."""
    rows, cols = heights.shape
    size = (int(round(cols / factor)), int(round(rows / factor)))
    return cv2.resize(heights.astype(np.float32), size, interpolation=cv2.INTER_AREA)


def render_tie_scene(folder: str | Path, config: TieSceneConfig = TieSceneConfig()) -> dict:
    """Write ``frames/tie_<n>.tif`` (uint8, sun in the label), ``dem_fine.tif`` and
    ``dem_coarse.tif`` (float32 metres) and ``truth.json`` into ``folder``; returns the truth."""
    from synth.dem import Dem, generate_dem
    from synth.dem_io import write_dem
    from synth.render import Sun, render_ortho

    folder = Path(folder)
    (folder / "frames").mkdir(parents=True, exist_ok=True)
    shape, lefts, _ = _dem_shape(config)
    dem = generate_dem(shape, config.fine_pixel_m, seed=config.seed, config=config.dem_preset, crs=config.crs)
    factor = config.coarse_pixel_m / config.fine_pixel_m
    coarse = Dem(coarse_dem(dem.heights, factor), config.coarse_pixel_m,
                 dem.transform @ Affine.scale(factor), dem.crs)
    write_dem(dem, folder / "dem_fine.tif")
    write_dem(coarse, folder / "dem_coarse.tif")
    rng = np.random.default_rng(config.seed + _ERROR_SEED_OFFSET)
    records = []
    for n, c0 in enumerate(lefts):
        az, el = config.suns[n % len(config.suns)]
        render = render_ortho(dem.heights, config.fine_pixel_m, Sun(az, el), photometry=config.photometry,
                              bounce=config.bounce, noise_std=config.noise_std, seed=config.seed + n)
        r0 = config.pad_px
        image = render.image[r0:r0 + config.frame_height, c0:c0 + config.frame_width]
        mag, ang = rng.uniform(*config.error_px), rng.uniform(0, 2 * math.pi)
        err = (round(mag * math.cos(ang), 2), round(mag * math.sin(ang), 2))
        true_t = dem.transform @ Affine.translation(c0, r0)
        written_t = true_t @ Affine.translation(*err)
        path = folder / "frames" / f"tie_{n}.tif"
        with atomic_output(path) as tmp:
            with rasterio.open(tmp, "w", driver="GTiff", width=image.shape[1], height=image.shape[0], count=1,
                               dtype="uint8", crs=dem.crs, transform=written_t) as ds:
                ds.write(image, 1)
                # PDS convention: clockwise from the image's right edge (grid east on this map)
                ds.update_tags(INCIDENCE_ANGLE=f"{90.0 - el:.3f}", SUB_SOLAR_AZIMUTH=f"{(az - 90.0) % 360.0:.3f}")
        records.append(dict(file=path.name, sun=dict(azimuth_deg=az, elevation_deg=el), error_px=list(err),
                            true_transform=list(true_t)[:6], written_transform=list(written_t)[:6]))
    truth = dict(config=json.loads(json.dumps(asdict(config))), frames=records)
    with atomic_output(folder / "truth.json") as tmp:
        tmp.write_text(json.dumps(truth, indent=2) + "\n")
    return truth


def placement_errors(report: dict, truth: dict, points: int = 5, crs: str | None = None) -> dict:
    """How far a build's placements (``report``: a ``report.json`` dict) are from the truth, in
    the frames' own pixels: per frame the RMS over a ``points`` x ``points`` grid of the frame of
    (final - true) map position (``absolute_px``), and per pair of frames written next to each
    other the RMS of the difference of their errors (``relative_px``: how well they agree).
    ``crs``: the report's mosaic CRS when it is not the scene's (true positions are turned into it)."""
    rows = {r["name"]: r for r in report["frames"]}
    cfg = truth["config"]
    xs, ys = np.meshgrid(np.linspace(0, cfg["frame_width"], points), np.linspace(0, cfg["frame_height"], points))
    pts = list(zip(xs.ravel(), ys.ravel()))
    move = None
    if crs is not None:
        import pyproj

        move = pyproj.Transformer.from_crs(cfg["crs"], crs, always_xy=True).transform
    err = {}
    for rec in truth["frames"]:
        final, true = Affine(*rows[rec["file"]]["transform"]), Affine(*rec["true_transform"])
        want = np.array([true * p for p in pts])
        if move is not None:
            want = np.column_stack(move(want[:, 0], want[:, 1]))
        err[rec["file"]] = (np.array([final * p for p in pts]) - want) / cfg["fine_pixel_m"]
    names = [rec["file"] for rec in truth["frames"]]
    absolute = {n: float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))) for n, e in err.items()}
    relative = {f"{a}-{b}": float(np.sqrt(np.mean(np.sum((err[a] - err[b]) ** 2, axis=1))))
                for a, b in zip(names, names[1:])}
    return dict(absolute_px=absolute, relative_px=relative)
