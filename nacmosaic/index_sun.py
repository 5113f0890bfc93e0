"""Sun geometry for frames from the LROC cumulative index (``--index``), found by product id.

Per row: the sun clockwise from true north is ``SUB_SOLAR_AZIMUTH - NORTH_AZIMUTH`` (both are
clockwise from the image's reference axis), turned into the mosaic grid at the row's
``CENTER_LATITUDE/LONGITUDE`` (:func:`nacmosaic.sun.north_to_grid`); elevation is
``90 - INCIDENCE_ANGLE`` (on the ellipsoid). Precedence (docs/conventions.md): a ``--sun`` CSV
entry wins over the index, the index over the label.
"""

from __future__ import annotations

import logging
import os
from dataclasses import replace
from pathlib import Path
from typing import Sequence

from nacbase.errors import ParameterError
from nacmosaic.frames import Frame
from nacmosaic.products.cumindex import find_rows, label_beside, read_layout
from nacmosaic.products.product import id_from_name
from nacmosaic.sun import FrameSun, north_to_grid

log = logging.getLogger(__name__)

#: sun source that an index never overrides (an explicit table)
EXPLICIT_SOURCE = "sidecar"


def frame_product_id(frame: Frame) -> str:
    """A frame's product id: its label's, else from its file name."""
    if frame.product is not None and frame.product.product_id:
        return frame.product.product_id
    return id_from_name(frame.path)


def index_rows(product_ids: Sequence[str], index: str | os.PathLike,
               index_label: str | os.PathLike | None = None) -> dict[str, dict]:
    """The index rows of ``product_ids`` (keyed by the ids as given), streaming ``index``."""
    if not Path(index).is_file():
        raise ParameterError("index", f"{index}: no such file")
    layout = read_layout(label_beside(index, index_label))
    return find_rows(index, layout, product_ids)


def sun_from_row(row: dict, crs=None) -> FrameSun | None:
    """The sun of one index row: a grid azimuth in ``crs`` (true north if ``crs`` is None)."""
    ssa, north, inc = row.get("SUB_SOLAR_AZIMUTH"), row.get("NORTH_AZIMUTH"), row.get("INCIDENCE_ANGLE")
    if ssa is None or north is None or inc is None:
        return None
    sun = FrameSun((ssa - north) % 360.0, 90.0 - inc, "index", "north")
    lat, lon = row.get("CENTER_LATITUDE"), row.get("CENTER_LONGITUDE")
    if crs is None or lat is None or lon is None:
        return sun
    return north_to_grid(sun, crs, lon, lat)


def with_index_sun(frames: Sequence[Frame], index: str | os.PathLike, index_label: str | os.PathLike | None,
                   crs, rows: dict[str, dict] | None = None) -> list[Frame]:
    """``frames`` with the sun from the index for every frame found by product id (unless a
    ``--sun`` CSV gave it); a frame missing from the index keeps its own sun, with a warning.
    ``rows``: the frames' rows already read (keyed by product id), else the index is scanned."""
    ids = [frame_product_id(f) for f in frames]
    if rows is None:
        rows = index_rows(ids, index, index_label)
    out = []
    for f, pid in zip(frames, ids):
        row = rows.get(pid)
        if row is None:
            log.warning("%s: product %s is not in the index %s; its sun comes from %s", f.name, pid,
                        Path(index).name, f.sun.source if f.sun else "nowhere (unknown)")
            out.append(f)
            continue
        if f.sun is not None and f.sun.source == EXPLICIT_SOURCE:
            out.append(f)
            continue
        sun = sun_from_row(row, crs)
        if sun is None:
            log.warning("%s: index row of %s has no sun geometry (N/A)", f.name, pid)
            out.append(f)
            continue
        if sun.elevation_deg <= 0:
            log.warning("%s: index puts the sun %.2f deg below the horizon at the frame centre", f.name,
                        -sun.elevation_deg)
        out.append(replace(f, sun=sun))
    return out
