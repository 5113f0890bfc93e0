"""CLI commands for the synth stage (registered by :mod:`nacmosaic.cli`): ``nacmosaic synth ...``.

Each command parses and validates options and calls one library function; library modules are
imported inside the commands so ``nacmosaic --help`` stays light. A command's Python parameter
names are the library's (``n_pairs`` for ``--pairs``), so a library :class:`ParameterError` is
worded with the flag.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional

import typer

from nacbase.errors import InputError, ParameterError
from nacmosaic.cli.errors import OneLineErrors

synth_app = typer.Typer(cls=OneLineErrors, no_args_is_help=True, add_completion=False,
                        help="Synthetic lunar DEMs, renders and pair datasets with ground truth.")


def parse_size(text: str, option: str) -> tuple[int, int]:
    """``"N"`` -> (N, N); ``"WxH"`` -> (W, H) pixels (width first)."""
    parts = text.lower().replace("*", "x").split("x")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise InputError(f"{option}: {text!r} is not N or WIDTHxHEIGHT") from None
    if len(values) == 1:
        values = values * 2
    if len(values) != 2 or min(values) < 1:
        raise InputError(f"{option}: {text!r} must be N or WIDTHxHEIGHT with positive integers")
    return values[0], values[1]


@contextmanager
def _worded_as(flags: dict[str, str]) -> Iterator[None]:
    """Word a :class:`ParameterError` of a library parameter that an option sets indirectly
    (``width`` from ``--image-size``) with that option's flag."""
    try:
        yield
    except ParameterError as err:
        if err.parameter in flags:
            raise InputError(err.worded_for(flags[err.parameter])) from None
        raise


def _dem_arg(dem: Optional[Path], size: Optional[str], pixel_size: float, preset: str, seed: int):
    from synth.dem_source import DemSpec

    if dem is not None and size is not None:
        raise InputError("--dem and --size are exclusive: give a DEM file or a size to generate")
    if dem is not None:
        return dem
    w, h = parse_size(size or "2048", "--size")
    return DemSpec((h, w), pixel_size=pixel_size, preset=preset, seed=seed)


@synth_app.command("dem")
def dem_cmd(
    out: Path = typer.Option(..., "--out", help="Output GeoTIFF (.tif)."),
    size: str = typer.Option("2048", "--size", help="N or WIDTHxHEIGHT pixels."),
    pixel_size: float = typer.Option(10.0, "--pixel-size", help="Metres per pixel."),
    preset: str = typer.Option("highlands", "--preset", help="Terrain preset: highlands, mare, nac."),
    seed: int = typer.Option(0, "--seed", help="Random seed (same seed, same DEM)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output."),
) -> None:
    """Generate a procedural lunar DEM and write it as a GeoTIFF."""
    from synth.figures import write_procedural_dem

    w, h = parse_size(size, "--size")
    write_procedural_dem(out, (h, w), pixel_size=pixel_size, preset=preset, seed=seed, overwrite=overwrite)
    typer.echo(f"wrote {out}")


@synth_app.command("render")
def render_cmd(
    dem: Path = typer.Argument(..., help="DEM file (GeoTIFF, PDS3 .IMG/.LBL, ISIS3 .cub)."),
    azimuth_deg: float = typer.Option(..., "--azimuth", help="Sun azimuth, deg clockwise from north (up)."),
    elevation_deg: float = typer.Option(..., "--elevation", help="Sun elevation above the horizon, 0-90 deg."),
    out: Path = typer.Option(..., "--out", help="Output 8-bit PNG."),
    photometry: str = typer.Option("lunar_lambert", "--photometry", help="lunar_lambert, lommel_seeliger or lambert."),
    noise_std: float = typer.Option(0.0, "--noise", help="Sensor noise standard deviation (see synth.render.quantise)."),
    shadow_mask: Optional[Path] = typer.Option(None, "--shadow-mask", help="Also write the shadow mask PNG (255 = shadow)."),
    seed: int = typer.Option(0, "--seed", help="Noise seed."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing outputs."),
) -> None:
    """Render a DEM under one sun as a PNG a person can look at."""
    from synth.figures import render_png

    render_png(dem, out, azimuth_deg, elevation_deg, photometry=photometry, noise_std=noise_std,
               shadow_mask=shadow_mask, seed=seed, overwrite=overwrite)
    typer.echo(f"wrote {out}")


# The DEM source options shared by the dataset commands (a file, or a procedural DEM to generate).
_DEM_FILE = typer.Option(None, "--dem", help="DEM file; default: generate one of --size.")
_DEM_SIZE = typer.Option(None, "--size", help="Generated DEM size, N or WIDTHxHEIGHT (default 2048).")
_DEM_PIXEL_SIZE = typer.Option(10.0, "--pixel-size", help="Generated DEM metres per pixel.")
_DEM_PRESET = typer.Option("highlands", "--preset", help="Generated DEM preset.")
_DEM_SEED = typer.Option(0, "--dem-seed", help="Generated DEM seed (another seed = an unseen map).")


@synth_app.command("ortho-pairs")
def ortho_pairs_cmd(
    out: Path = typer.Option(..., "--out", help="Dataset directory (created; rerun to resume)."),
    dem: Optional[Path] = _DEM_FILE,
    size: Optional[str] = _DEM_SIZE,
    pixel_size: float = _DEM_PIXEL_SIZE,
    preset: str = _DEM_PRESET,
    dem_seed: int = _DEM_SEED,
    seed: int = typer.Option(0, "--seed", help="Pair sampling seed."),
    n_pairs: int = typer.Option(1000, "--pairs", help="Number of pairs."),
    window: str = typer.Option("640x480", "--window", help="Window WIDTHxHEIGHT pixels."),
    min_overlap: float = typer.Option(0.3, "--min-overlap", help="Minimum window overlap fraction."),
    n_correspondences: int = typer.Option(64, "--correspondences", help="Correspondences stored per pair."),
    shadow_opening: int = typer.Option(2, "--shadow-opening", help="Shadow opening radius px (0: drop any shadow)."),
    noise_std: float = typer.Option(0.0, "--noise", help="Sensor noise standard deviation."),
    split: str = typer.Option("train", "--split", help="Set name stored in meta.json: train, seen, unseen."),
    cache_maps: Optional[Path] = typer.Option(None, "--cache-maps", help="Directory to keep rendered maps in."),
) -> None:
    """Ortho-to-ortho pairs: anchor-grid windows vs random observation windows under 68 suns."""
    from synth.pairs import OrthoPairConfig, write_ortho_pairs

    source = _dem_arg(dem, size, pixel_size, preset, dem_seed)
    config = OrthoPairConfig(window=parse_size(window, "--window"), min_overlap=min_overlap,
                             n_correspondences=n_correspondences, shadow_opening=shadow_opening,
                             noise_std=noise_std)
    write_ortho_pairs(out, source, n_pairs, config, seed=seed, split=split, cache_dir=cache_maps)
    typer.echo(f"wrote {out}")


@synth_app.command("persp-pairs")
def persp_pairs_cmd(
    out: Path = typer.Option(..., "--out", help="Dataset directory (created; rerun to resume)."),
    set_name: str = typer.Option("A", "--set", help="A: pitch/roll 0-15 deg; B: 0-45 deg."),
    dem: Optional[Path] = _DEM_FILE,
    size: Optional[str] = _DEM_SIZE,
    pixel_size: float = _DEM_PIXEL_SIZE,
    preset: str = _DEM_PRESET,
    dem_seed: int = _DEM_SEED,
    seed: int = typer.Option(0, "--seed", help="Camera sampling seed."),
    n_cams: int = typer.Option(10, "--cams", help="Number of cam0 positions (24 frames each)."),
    image_size: str = typer.Option("640x480", "--image-size", help="Camera image WIDTHxHEIGHT pixels."),
    n_correspondences: int = typer.Option(64, "--correspondences", help="Correspondences stored per pair."),
) -> None:
    """Perspective pairs: nadir cam0 vs tilted, shifted cam1 under 24 suns, with depth and pose."""
    from synth.persp_pairs import PerspPairConfig, write_persp_pairs

    source = _dem_arg(dem, size, pixel_size, preset, dem_seed)
    w, h = parse_size(image_size, "--image-size")
    config = PerspPairConfig.for_set(set_name, width=w, height=h, n_correspondences=n_correspondences)
    with _worded_as({"width": "--image-size", "height": "--image-size"}):
        write_persp_pairs(out, source, n_cams, config, seed=seed)
    typer.echo(f"wrote {out}")


@synth_app.command("contact-sheet")
def contact_sheet_cmd(
    out: Path = typer.Option(Path("samples/contact_sheet.png"), "--out", help="Output PNG."),
    dem: Optional[Path] = typer.Option(None, "--dem", help="DEM file; default: generate one of --size."),
    size: str = typer.Option("768", "--size", help="Generated DEM size, N or WIDTHxHEIGHT."),
    pixel_size: float = typer.Option(10.0, "--pixel-size", help="Generated DEM metres per pixel."),
    preset: str = typer.Option("highlands", "--preset", help="Generated DEM preset."),
    seed: int = typer.Option(0, "--seed", help="Generated DEM seed."),
    elevation_deg: float = typer.Option(2.0, "--elevation", help="Sun elevation, deg."),
    tile: int = typer.Option(384, "--tile", help="Tile side in pixels."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output."),
) -> None:
    """One DEM under 6 sun azimuths (0-300 step 60), labelled: the README figure."""
    from synth.figures import contact_sheet

    source = dem if dem is not None else _dem_arg(None, size, pixel_size, preset, seed)
    contact_sheet(out, source, elevation_deg=elevation_deg, tile=tile, overwrite=overwrite)
    typer.echo(f"wrote {out}")


# Summed NAC mode: 2 x 2 summing halves the samples and lines and doubles the pixel size.
_SUMMED_WIDTH, _SUMMED_LINES, _SUMMED_PIXEL_M = 2532, 26112, 1.0
# Full-resolution NAC pixel size, metres.
_FULL_PIXEL_M = 0.5


@synth_app.command("strip")
def strip_cmd(
    out: Path = typer.Option(..., "--out", help="Output strip GeoTIFF (.tif); truth .json/.npy beside it."),
    width: Optional[int] = typer.Option(None, "--width", help="Samples per line (default 5064)."),
    lines: Optional[int] = typer.Option(None, "--lines", help="Lines (default 52224)."),
    summed: bool = typer.Option(False, "--summed", help="Summed mode: 2532 x 26112 at 1 m/px."),
    bits: int = typer.Option(12, "--bits", help="8 or 12 bits per pixel."),
    sun_azimuth_deg: float = typer.Option(0.0, "--azimuth", help="Sun azimuth, deg clockwise from north (up)."),
    sun_elevation_deg: float = typer.Option(3.0, "--elevation", help="Sun elevation above the horizon, deg."),
    offset_x_m: float = typer.Option(0.0, "--offset-x-m", help="Nominal top-left corner, map x metres."),
    offset_y_m: float = typer.Option(0.0, "--offset-y-m", help="Nominal top-left corner, metres south of the origin."),
    dem_seed: int = typer.Option(0, "--dem-seed", help="DEM seed (strips of one set share it)."),
    preset: str = typer.Option("nac", "--preset", help="Terrain preset: highlands, mare, nac."),
    seed: int = typer.Option(0, "--seed", help="Pointing-error and noise seed."),
    drift_px: float = typer.Option(30.0, "--drift-px", help="Largest along-track drift, pixels."),
    jitter_px: float = typer.Option(1.0, "--jitter-px", help="RMS jitter, pixels."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing outputs."),
) -> None:
    """A NAC-like pushbroom strip with drift and jitter, rendered block by block, with its truth."""
    from synth.pointing import PointingErrorConfig
    from synth.strip import NAC_MAX_LINES, NAC_WIDTH, StripConfig, write_strip

    if summed and (width is not None or lines is not None):
        raise InputError("--summed and --width/--lines are exclusive: summed strips are 2532 x 26112")
    if summed:
        size = dict(width=_SUMMED_WIDTH, lines=_SUMMED_LINES, pixel_size=_SUMMED_PIXEL_M)
    else:
        size = dict(width=NAC_WIDTH if width is None else width,
                    lines=NAC_MAX_LINES if lines is None else lines, pixel_size=_FULL_PIXEL_M)
    with _worded_as({"seed": "--seed"}):
        error = PointingErrorConfig(drift_px=drift_px, jitter_px=jitter_px, seed=seed)
        config = StripConfig(**size, bits=bits, sun_azimuth_deg=sun_azimuth_deg,
                             sun_elevation_deg=sun_elevation_deg, offset_x_m=offset_x_m,
                             offset_y_m=offset_y_m, dem_seed=dem_seed, preset=preset, error=error)
    truth = write_strip(out, config, overwrite=overwrite)
    e = truth["error"]
    typer.echo(f"wrote {out} ({config.width} x {config.lines}, {config.bits}-bit; drift peak "
               f"{e['drift_peak_px']:.1f} px, jitter RMS {e['jitter_rms_px']:.2f} px)")


def register(app: typer.Typer) -> None:
    """Add the ``synth`` sub-app to the root app."""
    app.add_typer(synth_app, name="synth")
