"""CLI command ``inspect``: what each input is and what ``build`` would do with it (registered by
:mod:`nacmosaic.cli`). Parses options and prints; the work is :func:`nacmosaic.inspection.inspect_files`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer


def inspect_cmd(
    files: List[Path] = typer.Argument(..., help="Input products: EDR/CDR/RDR .IMG, ISIS3 .cub, GeoTIFF, ..."),
    index: Optional[Path] = typer.Option(None, "--index", help="LROC cumulative index CUMINDEX.TAB (or a subset "
                                         "of its rows), for sun geometry and footprints by product id."),
    index_label: Optional[Path] = typer.Option(None, "--index-label",
                                               help="The index's PDS3 label (default: the .LBL beside it)."),
    sun_csv: Optional[Path] = typer.Option(None, "--sun", help="CSV file,azimuth_deg,elevation_deg (wins over "
                                           "the index and labels)."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON list instead of one line per file."),
) -> None:
    """One line per file: product id, kind, size, units, placement source and its expected error,
    sun azimuth/elevation and their source, and whether build would use it, use it with a
    warning, or refuse it (and why). Reads headers only; writes nothing."""
    import logging

    from nacmosaic.inspection import format_line, inspect_files

    # the per-file notes carry the warnings; keep the library's log lines out of the listing
    logger = logging.getLogger("nacmosaic")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        results = inspect_files(files, index=index, index_label=index_label, sun_csv=sun_csv)
    finally:
        logger.setLevel(level)
    if as_json:
        typer.echo(json.dumps([r.to_dict() for r in results], indent=2))
    else:
        for r in results:
            typer.echo(format_line(r))


def register(app: typer.Typer) -> None:
    """Add this group's commands to the root app."""
    app.command("inspect")(inspect_cmd)
