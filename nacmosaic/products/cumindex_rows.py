"""Writing rows in the cumulative index's fixed-width layout (for the samples and tests): each
column at its label's START_BYTE, formatted by its FORMAT (``A``: text right-aligned in quotes,
``I``: integer, ``F``: fixed-point), commas between columns, CRLF at the end of the row, as in the
real ``CUMINDEX.TAB``. A column not given gets its NOT_APPLICABLE_CONSTANT (blank text or 0
without one).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Iterable, Mapping

from nacbase.atomic import atomic_output
from nacbase.errors import ParameterError
from nacmosaic.products.cumindex import Column, IndexLayout

_FORMAT = re.compile(r"^([AIF])(\d+)(?:\.(\d+))?$")
#: every real row ends with CR LF (the label's RECORD_BYTES counts them)
ROW_END = b"\r\n"


def format_row(layout: IndexLayout, values: Mapping[str, object], formats: Mapping[str, str]) -> bytes:
    """One ``layout.row_bytes`` row holding ``values`` (by column name); ``formats``: each
    column's FORMAT from the label (:func:`column_formats`)."""
    row = bytearray(b"," * (layout.row_bytes - len(ROW_END)) + ROW_END)
    for name, col in layout.columns.items():
        value = values.get(name)
        text = _cell(col, col.not_applicable if value is None else value, formats.get(name, ""))
        row[col.start:col.start + col.size] = text
        if col.data_type == "CHARACTER":
            row[col.start - 1:col.start] = b'"'
            row[col.start + col.size:col.start + col.size + 1] = b'"'
    return bytes(row)


def column_formats(label_path: str | os.PathLike) -> dict[str, str]:
    """Each COLUMN's FORMAT (``A12``, ``I6``, ``F6.2``) from the index label."""
    from nacmosaic.products.pds3 import read_label

    label = read_label(label_path)
    out = {}
    for kind, _name, block in label.blocks:
        if kind == "OBJECT" and block.children("COLUMN"):
            for col in block.children("COLUMN"):
                out[str(col.get("NAME"))] = str(col.get("FORMAT", "")).strip('"')
    return out


def write_rows(path: str | os.PathLike, layout: IndexLayout, formats: Mapping[str, str],
               rows: Iterable[Mapping[str, object]]) -> Path:
    """Write ``rows`` (dicts of column values) as a fixed-width table at ``path`` (atomically)."""
    data = b"".join(format_row(layout, r, formats) for r in rows)
    p = Path(path)
    with atomic_output(p) as tmp:
        Path(tmp).write_bytes(data)
    return p


def _cell(col: Column, value, fmt: str) -> bytes:
    m = _FORMAT.match(fmt)
    kind = m.group(1) if m else ("A" if col.data_type == "CHARACTER" else "F")
    if value is None:
        value = "" if kind == "A" else 0
    if kind == "A":
        text = f"{str(value):>{col.size}}"
    elif kind == "I":
        text = f"{int(value):>{col.size}d}"
    else:
        decimals = int(m.group(3) or 0) if m else 3
        text = f"{float(value):>{col.size}.{decimals}f}"
    if len(text) > col.size:
        raise ParameterError(col.name, f"{value!r} does not fit the column's {col.size} bytes ({fmt})")
    return text.encode("ascii")
