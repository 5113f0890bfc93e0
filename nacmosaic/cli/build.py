"""CLI commands for the build stage (registered by :mod:`nacmosaic.cli`)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from nacmosaic.match.options import LoftrOptions

#: build's dense retry recipe, quoted in the --dense-retry help
_DENSE = LoftrOptions().dense_variant()
#: exit code of a build that wrote its mosaic with some frames unregistered: a pipeline notices
EXIT_UNREGISTERED = 3
#: exit code after Ctrl-C (128 + SIGINT, what a shell reports for a process SIGINT ended)
EXIT_INTERRUPTED = 130


def build_cmd(
    frames: List[Path] = typer.Argument(..., help="Input frames: GeoTIFF, ISIS3 .cub, PDS3 .IMG/.LBL."),
    output: Path = typer.Option(..., "--output", "-o", help="Output mosaic (Cloud-Optimized GeoTIFF)."),
    crs: Optional[str] = typer.Option(None, help="Mosaic CRS, e.g. IAU_2015:30135 (default: first frame's)."),
    res: Optional[float] = typer.Option(None, help="Mosaic pixel size in metres (default: finest input)."),
    search_margin_m: float = typer.Option(100.0, "--search-margin",
                                          help="Georeferencing uncertainty in metres: footprints are grown by it."),
    matcher: Optional[str] = typer.Option(None, help="sift, loftr or onnx:PATH (default: loftr if installed, else sift)."),
    model: str = typer.Option("homography", help="translation, similarity, affine or homography."),
    along_track: str = typer.Option("auto", "--along-track", help="auto, on or off: add to each frame's "
                                    "--model transform a smooth displacement along its lines (pointing drift "
                                    "of a pushbroom strip); auto = frames at least 3 times longer than wide."),
    # 256 = nacmosaic.alongtrack.DEFAULT_KNOT_SPACING_LINES (not imported here: the CLI starts light)
    knot_spacing: float = typer.Option(256.0, "--knot-spacing", help="Lines between the along-track "
                                       "spline's knots (it follows periods above about 4 of them)."),
    anchor: Optional[str] = typer.Option(None, help="Frame kept fixed (file name or index; default best-connected)."),
    reference: Optional[Path] = typer.Option(None, help="Georeferenced basemap the mosaic is tied to."),
    dem: Optional[Path] = typer.Option(None, "--dem", help="DEM (any raster GDAL reads, any lunar CRS, heights in "
                                       "metres): each frame with a known sun is registered to a render of it "
                                       "under that sun, tying the mosaic to the ground."),
    require_connected: bool = typer.Option(False, "--require-connected",
                                           help="Fail unless every frame registers into one group."),
    blend: str = typer.Option("multiband", help="multiband, feather or none."),
    tone: str = typer.Option("none", help="none or gain (match brightness across overlaps)."),
    sun_csv: Optional[Path] = typer.Option(None, "--sun",
                                           help="CSV file,azimuth_deg,elevation_deg (wins over the index and labels)."),
    index: Optional[Path] = typer.Option(None, "--index", help="LROC cumulative index CUMINDEX.TAB (or a subset "
                                         "of its rows): sun geometry for every frame found by product id, "
                                         "and a placement prior (search margin >= 500 m) for frames with no "
                                         "map georeferencing (EDR, CDR, ISIS level 1)."),
    index_label: Optional[Path] = typer.Option(None, "--index-label",
                                               help="The index's PDS3 label (default: the .LBL beside it)."),
    matches_dir: Optional[Path] = typer.Option(None, "--matches-dir", help="Write one match picture per pair here."),
    tile: int = typer.Option(1024, help="Compositing tile size in pixels (memory grows with its square)."),
    working_size: int = typer.Option(1024, "--working-size", help="Longest side (px) an overlap is matched at."),
    min_inliers: int = typer.Option(25, "--min-inliers", help="Reject pairs with fewer inliers."),
    refine_passes: int = typer.Option(2, "--refine-passes", help="Rounds of full-resolution matching per "
                                      "pair, each after warping by the last fit (1 = faster, less precise)."),
    dense_retry: bool = typer.Option(True, "--dense-retry/--no-dense-retry", help="Match a pair short of "
                                     "inliers again with the learned matcher on its coarse grid at "
                                     f"{_DENSE.grid_shifts} half-cell shifts, two-way, filtered (as match "
                                     f"--grid-shifts {_DENSE.grid_shifts} --two-way-fine --max-fine-std "
                                     f"{_DENSE.max_fine_std:g})."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output and its side "
                                   "outputs. Pair results cached in <out>.work/pairs are kept (they are "
                                   "keyed on the inputs, the model's checksum and the settings)."),
    fresh: bool = typer.Option(False, "--fresh", help="Register every pair again: clear the pair cache in "
                               "<out>.work/pairs first."),
    workers: int = typer.Option(1, "--workers", help="Register pairs and compose tiles in this many worker "
                                "processes on this machine (a local Dask cluster; 1 = this process only)."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Run those tasks on the running Dask "
                                            "scheduler at this address instead, e.g. tcp://HOST:8786 (every "
                                            "worker must see the frames at the same paths)."),
) -> None:
    """Register frames across sun angles and write a seamless georeferenced mosaic (COG), with
    <out>.report.json and <out>.preview.png beside it.

    Exit codes:
    0 = every frame registered;
    1 = an error, said in one line;
    3 = mosaic written, but some frames not registered (named in the last line);
    130 = interrupted (run the same command again to resume)."""
    from dataclasses import replace

    from nacmosaic.build import BuildConfig
    from nacmosaic.compose import ComposeConfig
    from nacmosaic.register import RegistrationConfig

    # BuildConfig.validate checks every option (tile and working_size too); its ParameterError
    # names the parameter, which the CLI words as the flag: keep the parameter names equal
    config = BuildConfig(
        crs=crs, res=res, search_margin_m=search_margin_m, matcher=matcher, anchor=anchor, reference=reference, dem=dem,
        require_connected=require_connected, tone=tone, sun_csv=sun_csv, index=index, index_label=index_label,
        matches_dir=matches_dir, overwrite=overwrite, fresh=fresh, workers=workers, scheduler=scheduler,
        knot_spacing_lines=knot_spacing,
        registration=replace(RegistrationConfig(), model=model, working_size=working_size,
                             min_inliers=min_inliers, refine_passes=refine_passes,
                             dense_retry=dense_retry, along_track=along_track),
        compose=replace(ComposeConfig(), blend=blend, tile=tile),
    )
    _run(frames, output, config)


def _run(frames: List[Path], output: Path, config) -> None:
    """Run the build, print its result line, and exit 3 (frames left unregistered) or 130
    (interrupted) where the help says so."""
    from nacbase.gdal_messages import quiet_libtiff_terminal
    from nacmosaic.build import build_mosaic

    quiet_libtiff_terminal()  # a full disk is said in one line, not once per failed block too
    try:
        report = build_mosaic(frames, output, config)
    except KeyboardInterrupt:
        typer.echo("interrupted: run the same command again to resume", err=True)
        raise typer.Exit(EXIT_INTERRUPTED) from None
    n_ok = sum(1 for f in report["frames"] if f["status"] == "registered")
    fallback = f" (fallback: {report['matcher_fallback']})" if report.get("matcher_fallback") else ""
    typer.echo(f"{output}: {report['grid']['width']} x {report['grid']['height']} px, "
               f"{n_ok}/{len(report['frames'])} frames registered with {report['matcher']}{fallback}")
    missing = unregistered_frames(report)
    if missing:
        typer.echo(f"{output}: written, but {len(missing)} of {len(report['frames'])} frames were not "
                   f"registered: {', '.join(missing)} (exit {EXIT_UNREGISTERED})", err=True)
        raise typer.Exit(EXIT_UNREGISTERED)


def unregistered_frames(report: dict) -> list[str]:
    """The names of the report's frames that no accepted pair ties to another frame (excluded
    for overlapping nothing, or left unregistered); none for a one-frame build, which has
    nothing to register against."""
    rows = report["frames"]
    return [] if len(rows) < 2 else [f["name"] for f in rows if f["status"] != "registered"]


def register(app: typer.Typer) -> None:
    """Add this group's commands to the root app."""
    app.command("build")(build_cmd)
