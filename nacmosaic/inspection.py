"""What ``nacmosaic inspect`` reports: per input file, what it is and what ``build`` would do with it.

:func:`inspect_files` opens every file the way ``build`` does (header reads only, plus the index
scan when one is given) and returns one :class:`Inspection` each; a file ``build`` would refuse
gets ``action="refuse"`` and the one-line reason instead of an exception, so a user sees every
problem of a folder in one run. Nothing is written.
"""

from __future__ import annotations

import logging
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

from nacbase.errors import NacMosaicError
from nacmosaic.frames import Frame, open_frame
from nacmosaic.sun import read_sun_csv

log = logging.getLogger(__name__)

#: expected error of a map-projected product's own georeferencing (uncontrolled NAC products
#: disagree by tens of metres; NAC pointing is good to about 20 m after calibration)
CRS_ERROR = "tens of m (uncontrolled georeferencing)"
USE, WARN, REFUSE = "use", "use with warning", "refuse"


@dataclass
class Inspection:
    """One file as ``inspect`` reports it. ``lines``/``samples``: raster size in pixels;
    ``sun_azimuth_deg``: clockwise from grid north of the mosaic CRS (``sun_reference`` says when
    it is from true north instead); ``placement``: ``CRS``, ``index footprint`` or ``none``."""

    file: str
    product_id: str | None = None
    kind: str | None = None
    instrument: str | None = None
    lines: int | None = None
    samples: int | None = None
    units: str | None = None
    summing: int | None = None
    placement: str = "none"
    placement_error: str | None = None
    sun_azimuth_deg: float | None = None
    sun_elevation_deg: float | None = None
    sun_source: str | None = None
    sun_reference: str | None = None
    in_index: bool | None = None
    action: str = USE
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def inspect_files(paths: Sequence[str | os.PathLike], index: str | os.PathLike | None = None,
                  index_label: str | os.PathLike | None = None,
                  sun_csv: str | os.PathLike | None = None) -> list[Inspection]:
    """Inspect every file in ``paths`` (in order). A bad ``index`` or ``sun_csv`` raises (it
    concerns every file); a bad input file is reported as ``refuse`` with its reason."""
    table = read_sun_csv(sun_csv) if sun_csv else None
    results, frames = [], {}
    for p in paths:
        rec = Inspection(file=str(p))
        try:
            frames[len(results)] = open_frame(p, table)
        except NacMosaicError as err:
            rec.action, rec.notes = REFUSE, [str(err)]
        results.append(rec)
    rows = _index_rows(frames, index, index_label) if index is not None else None
    crs = next((f.crs for f in frames.values() if f.crs is not None), None)
    if crs is None and rows:  # as build --index does: a polar or centred stereographic grid
        from nacmosaic.index_placement import default_crs

        crs = default_crs(list(rows.values()))
    for k, frame in frames.items():
        _describe(results[k], frame, rows, crs)
    _check_summing(results)
    return results


def _index_rows(frames: dict[int, Frame], index, index_label) -> dict[str, dict]:
    from nacmosaic.index_sun import frame_product_id, index_rows

    return index_rows([frame_product_id(f) for f in frames.values()], index, index_label)


def _describe(rec: Inspection, frame: Frame, rows: dict[str, dict] | None, crs) -> None:
    from nacmosaic.index_sun import EXPLICIT_SOURCE, frame_product_id, sun_from_row

    product = frame.product
    rec.product_id = frame_product_id(frame)
    rec.kind, rec.instrument = product.kind, product.instrument
    rec.lines, rec.samples, rec.units, rec.summing = frame.height, frame.width, product.units, product.summing
    rec.notes += list(product.warnings)
    sun = frame.sun
    row = rows.get(rec.product_id) if rows is not None else None
    if rows is not None:
        rec.in_index = row is not None
        if row is None:
            rec.notes.append(f"{frame.name}: product {rec.product_id} is not in the index")
        else:
            if frame.georeferenced:  # an unprojected frame's row is checked by its placement below
                rec.notes += _row_checks(frame, row)
            if (sun is None or sun.source != EXPLICIT_SOURCE) and sun_from_row(row) is not None:
                sun = sun_from_row(row, crs)
    if sun is not None:
        rec.sun_azimuth_deg, rec.sun_elevation_deg = round(sun.azimuth_deg, 2), round(sun.elevation_deg, 2)
        rec.sun_source, rec.sun_reference = sun.source, sun.reference
    else:
        rec.notes.append(f"{frame.name}: no sun geometry (give --index or --sun); the pair difficulty is unknown")
    if frame.georeferenced:
        rec.placement, rec.placement_error = "CRS", CRS_ERROR
    elif row is not None:
        _index_placement(rec, frame, row, crs)
    elif rows is not None:
        rec.action = REFUSE
        rec.notes.insert(0, f"{frame.name}: no map georeferencing and not in the index: build --index leaves it out "
                            "(nothing places it; add its index row or map-project it)")
        return
    else:
        rec.notes.append(f"{frame.name}: no map georeferencing and no index row: placed by registration alone, "
                         "in the first frame's pixel frame (give --index for a placement prior)")
    if rec.action != REFUSE:
        rec.action = WARN if rec.notes else USE


def _index_placement(rec: Inspection, frame: Frame, row: dict, crs) -> None:
    """The placement prior ``build --index`` gives an unprojected frame, or the refusal."""
    from nacmosaic.index_placement import (
        IndexPlacementError,
        default_crs,
        orientation_notes,
        placement_from_row,
    )

    try:
        placement = placement_from_row(frame, row, crs or default_crs([row]))
    except IndexPlacementError as err:
        rec.action = REFUSE
        rec.notes.insert(0, str(err))
        return
    rec.placement = "index footprint"
    rec.placement_error = f"~{placement.error_m:.0f} m, search margin {placement.margin_m:.0f} m"
    rec.notes += orientation_notes(frame, row, placement)


def _row_checks(frame: Frame, row: dict) -> list[str]:
    """Disagreements between an index row and the product (size, summing)."""
    notes = []
    lines, samples = row.get("IMAGE_LINES"), row.get("LINE_SAMPLES")
    if lines and samples and (lines, samples) != (frame.height, frame.width):
        notes.append(f"{frame.name}: index row says {lines} x {samples} (lines x samples), the file holds "
                     f"{frame.height} x {frame.width}: its corners do not describe this raster")
    return notes


def _check_summing(results: list[Inspection]) -> None:
    modes = {r.summing for r in results if r.summing is not None and r.instrument and r.instrument.startswith("NAC")}
    if len(modes) > 1:
        for r in results:
            if r.summing is not None and r.action != REFUSE:
                r.notes.append(f"mixed summing modes ({', '.join(str(m) for m in sorted(modes))}) in the inputs: "
                               "pixel scales differ by 2x across-track; register them at the mosaic resolution")
                r.action = WARN


def format_line(rec: Inspection) -> str:
    """One human-readable line for ``rec``."""
    name = Path(rec.file).name
    if rec.action == REFUSE:
        return f"{name}: refuse: {rec.notes[0] if rec.notes else 'unreadable'}"
    size = f"{rec.lines} x {rec.samples}"
    sun = ("sun unknown" if rec.sun_azimuth_deg is None else
           f"sun az {rec.sun_azimuth_deg:.2f} el {rec.sun_elevation_deg:.2f} deg ({rec.sun_source}"
           f"{', true north' if rec.sun_reference == 'north' else ''})")
    place = rec.placement + (f" ({rec.placement_error})" if rec.placement_error else "")
    head = f"{name}: {rec.product_id} | {rec.kind} | {size} | {rec.units} | placement {place} | {sun} | {rec.action}"
    return head if not rec.notes else head + ": " + "; ".join(n.split(": ", 1)[-1] for n in rec.notes)
