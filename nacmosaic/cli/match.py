"""CLI commands of the match stage: ``match`` (two images -> correspondences CSV) and ``explain``
(where the coarse transformer looks). ``explain`` imports the training code lazily: it needs
matplotlib, and torch for the attention (without torch it shows the ONNX confidence row only)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from nacbase.errors import InputError, ParameterError
from nacmosaic.match.options import (
    DEFAULT_MAX_FINE_STD,
    DEFAULT_MAX_SIZE,
    DENSE_GRID_SHIFTS,
    DENSE_MAX_FINE_STD,
)

#: exit code after Ctrl-C (128 + SIGINT), as build's
EXIT_INTERRUPTED = 130


def _parse_point(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"--point {text!r}: expected X,Y in pixels (e.g. 320,240)") from None
    return x, y


def parse_bands(text: str | None) -> int | tuple[int | None, int | None] | None:
    """``--band``: ``N`` (both files), ``N,M`` (one per file) or ``,M`` / ``N,`` (one file's band,
    the other file's default choice); 1-based."""
    if text is None:
        return None
    parts = [p.strip() for p in text.split(",")]
    try:
        if len(parts) == 1:
            return _band_number(parts[0])
        if len(parts) == 2 and any(parts):
            return tuple(_band_number(p) if p else None for p in parts)
    except ValueError:
        pass
    raise ParameterError("band", f"{text!r}: expected N (both files) or N,M (one per file), "
                         "1-based band numbers")


def _band_number(text: str) -> int:
    n = int(text)
    if n < 1:
        raise ValueError(text)
    return n


def match_cmd(
    image0: Path = typer.Argument(..., help="First raster (GeoTIFF, PNG, ISIS3 ... anything rasterio reads)."),
    image1: Path = typer.Argument(..., help="Second raster."),
    output: Path = typer.Option(..., "--output", "-o", help="CSV of x0,y0,x1,y1,confidence (full-resolution "
                                "pixels, (0,0) = centre of the top-left pixel)."),
    matcher: str = typer.Option("loftr", "--matcher", help="loftr (bundled model), sift, or onnx:PATH."),
    model: Optional[Path] = typer.Option(None, "--model", help="Exported LoFTR model (manifest .json or "
                                         "its .onnx graph) instead of the bundled one."),
    max_size: int = typer.Option(DEFAULT_MAX_SIZE, "--max-size", help="Longest working side in pixels."),
    band: Optional[str] = typer.Option(None, "--band", help="Band to match (1-based) for multi-band files: "
                                       "N for both, N,M for one per file (,M: the second file's only)."),
    threshold: Optional[float] = typer.Option(None, "--threshold", help="LoFTR coarse confidence threshold."),
    two_way_fine: bool = typer.Option(False, "--two-way-fine", help="LoFTR: refine each match both ways and "
                                      "average the two by inverse variance (lower random error per match, "
                                      "same bias; fine stage runs twice)."),
    max_fine_std: Optional[float] = typer.Option(None, "--max-fine-std", help="LoFTR: drop the matches whose "
                                                 "fine heat map is flatter than this std (half-window units, "
                                                 f"1.41 = flat; eval's +sharp uses {DEFAULT_MAX_FINE_STD:g}, "
                                                 f"{DENSE_MAX_FINE_STD:g} with --grid-shifts "
                                                 f"{DENSE_GRID_SHIFTS})."),
    grid_shifts: int = typer.Option(1, "--grid-shifts", help="LoFTR: match on the coarse grid at 1, 2 or 4 "
                                    "half-cell shifts and pool the matches (4 = a 4 px grid: about four "
                                    "times the matches and the time; for dark pairs short of matches)."),
    refine: bool = typer.Option(True, "--refine/--no-refine", help="LoFTR: move each match by the model's "
                                "full-resolution refinement stage where the model has one (default) and "
                                "the stage is sure of the correction."),
    coherent: bool = typer.Option(True, "--coherent/--all-matches", help="Keep only the matches whose "
                                  "displacement at least half of their nearest matches share (default; the "
                                  "neighbourhood grows with the grid shifts), or every match the matcher "
                                  "returns."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Also write a side-by-side match picture (PNG)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing outputs."),
) -> None:
    """Match two images and write their correspondences as CSV."""
    from nacbase.gdal_messages import quiet_libtiff_terminal
    from nacmosaic.match.files import match_files

    bands = parse_bands(band)
    quiet_libtiff_terminal()  # a full disk is said in one line, not once per failed block too
    try:
        match_files(image0, image1, output, matcher=matcher, model=model, max_size=max_size, band=bands,
                    plot=plot, overwrite=overwrite, threshold=threshold, two_way_fine=two_way_fine,
                    max_fine_std=max_fine_std, coherent=coherent, grid_shifts=grid_shifts, refine=refine)
    except KeyboardInterrupt:
        # outputs are written atomically: an interrupted match leaves none; it keeps no partial work
        typer.echo("interrupted: nothing was written; run the same command again to match", err=True)
        raise typer.Exit(EXIT_INTERRUPTED) from None


def explain_cmd(
    image0: Path = typer.Argument(..., help="Query image A."),
    image1: Path = typer.Argument(..., help="Image B."),
    point: str = typer.Option(..., "--point", help="Query point X,Y in A (full-resolution pixels)."),
    output: Path = typer.Option(..., "--output", "-o", help="Attention picture (PNG)."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Torch checkpoint whose weights "
                                              "are explained: every coarse cross-attention layer's weights "
                                              "and the confidence row."),
    model: Optional[Path] = typer.Option(None, "--model", help="Without --checkpoint: exported model (default: "
                                         "the bundled one), rebuilt in torch from its ONNX graphs for the "
                                         "same figure; without torch only its confidence row is shown."),
    max_size: int = typer.Option(DEFAULT_MAX_SIZE, "--max-size", help="Longest working side in pixels (as in "
                                 "match)."),
    top: int = typer.Option(50, "--top", help="Number of strongest locations to mark."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing picture."),
) -> None:
    """Show where the coarse transformer looks in B for one point of A: the cross-attention of each
    coarse layer and the confidence row (the log's last line says which weights gave them)."""
    from training.explain import explain

    explain(image0, image1, _parse_point(point), output, checkpoint=checkpoint, model_path=model,
            max_size=max_size, top=top, overwrite=overwrite)


def register(app: typer.Typer) -> None:
    """Add this group's commands to the root app."""
    app.command("match")(match_cmd)
    app.command("explain")(explain_cmd)
