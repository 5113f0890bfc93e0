"""The LROC cumulative index (``INDEX/CUMINDEX.TAB`` with its PDS3 label ``CUMINDEX.LBL``): one
fixed-width ASCII row per product (903 bytes, 83 columns, about 4.1 million rows, 3.8 GB).

The layout comes from the label's COLUMN objects (``START_BYTE`` 1-based, ``BYTES``,
``DATA_TYPE``, ``FORMAT``, ``NOT_APPLICABLE_CONSTANT``), never from fixed offsets in code.
:func:`find_rows` streams the table in large row-aligned chunks and keeps only the rows whose
``PRODUCT_ID`` is asked for (a vectorised comparison per chunk), so a full scan runs at disk
speed in bounded memory. The table may be the full file or any subset of its rows.

Angles in rows are degrees; latitudes planetocentric, longitudes positive east 0-360 (as the
label says). The azimuth columns are clockwise from the image's reference axis (centre to right
edge), not from north; :mod:`nacmosaic.sun` converts (see docs/conventions.md).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from nacbase.errors import InputError, ParameterError
from nacbase.progress import track
from nacmosaic.products.pds3 import Block, LabelError, read_label

#: rows read per chunk while scanning (about 9 MB of 903-byte rows): large reads run at disk speed
CHUNK_ROWS = 10_000
#: columns every index row must have for nacmosaic to use it
REQUIRED_COLUMNS = ("PRODUCT_ID",)
_NUMERIC = ("ASCII_REAL", "ASCII_INTEGER")


class IndexFileError(InputError):
    """The cumulative index or its label is unusable (the message names the file)."""


@dataclass(frozen=True)
class Column:
    """One label COLUMN: 0-based ``start`` byte in the row, ``size`` bytes, PDS ``data_type``."""

    name: str
    start: int
    size: int
    data_type: str
    not_applicable: object = None

    def parse(self, raw: bytes):
        """The value of this column in ``raw`` (its bytes): str, int, float or None (N/A)."""
        text = raw.decode("ascii", "replace").strip().strip('"').strip()
        if self.data_type in _NUMERIC:
            try:
                value = int(text) if self.data_type == "ASCII_INTEGER" else float(text)
            except ValueError:
                return None
            if self.not_applicable is not None and _same_number(value, self.not_applicable):
                return None
            return value
        if self.not_applicable is not None and text == str(self.not_applicable).strip():
            return None
        return text


@dataclass(frozen=True)
class IndexLayout:
    """The table layout from its label: ``row_bytes`` per row and the columns by name."""

    label_path: Path
    row_bytes: int
    columns: Mapping[str, Column]

    def parse_row(self, row: bytes) -> dict:
        """Every column of one row, by name."""
        return {name: c.parse(row[c.start:c.start + c.size]) for name, c in self.columns.items()}


def read_layout(label_path: str | os.PathLike) -> IndexLayout:
    """The index layout from the PDS3 label ``label_path`` (its INDEX_TABLE object, or the first
    TABLE-like object holding COLUMN objects)."""
    p = Path(label_path)
    label = read_label(p)
    table = _table_object(label)
    if table is None:
        raise LabelError(f"{p}: no INDEX_TABLE object with COLUMN definitions; not a cumulative index label")
    row_bytes = _int(table.get("ROW_BYTES")) or _int(label.get("RECORD_BYTES"))
    if not row_bytes:
        raise LabelError(f"{p}: label gives no ROW_BYTES or RECORD_BYTES")
    columns = {}
    for col in table.children("COLUMN"):
        name, start, size = col.get("NAME"), _int(col.get("START_BYTE")), _int(col.get("BYTES"))
        if not name or start is None or size is None or start < 1 or start - 1 + size > row_bytes:
            raise LabelError(f"{p}: COLUMN {name or '?'} has no valid START_BYTE/BYTES within {row_bytes}-byte rows")
        columns[str(name)] = Column(str(name), start - 1, size, str(col.get("DATA_TYPE", "CHARACTER")).upper(),
                                    col.get("NOT_APPLICABLE_CONSTANT"))
    missing = [c for c in REQUIRED_COLUMNS if c not in columns]
    if missing:
        raise LabelError(f"{p}: index label lacks column(s) {', '.join(missing)}")
    return IndexLayout(p, row_bytes, columns)


def label_beside(index_path: str | os.PathLike, index_label: str | os.PathLike | None = None) -> Path:
    """The label for ``index_path``: ``index_label`` if given, else a ``.LBL``/``.lbl`` of the same
    stem beside it, else ``CUMINDEX.LBL`` in its folder."""
    if index_label is not None:
        label = Path(index_label)
        if not label.is_file():
            raise ParameterError("index_label", f"{label}: no such file")
        return label
    p = Path(index_path)
    for cand in (p.with_suffix(".LBL"), p.with_suffix(".lbl"), p.with_name("CUMINDEX.LBL"), p.with_name("cumindex.lbl")):
        if cand.is_file():
            return cand
    raise ParameterError("index", f"{p}: no label beside it ({p.with_suffix('.LBL').name}); "
                         "give the label with --index-label")


def find_rows(index_path: str | os.PathLike, layout: IndexLayout, product_ids: Iterable[str]) -> dict[str, dict]:
    """Rows of the products in ``product_ids`` (matched after :func:`index_product_id`), parsed,
    keyed by the asked-for id. Streams the table; ids not found are simply absent."""
    p = Path(index_path)
    wanted = {index_product_id(i): i for i in product_ids if i}
    if not p.is_file():
        raise ParameterError("index", f"{p}: no such file")
    size = p.stat().st_size
    rb = layout.row_bytes
    if size % rb:
        raise IndexFileError(f"{p}: {size} bytes is not a whole number of {rb}-byte rows ({layout.label_path.name}); "
                          "truncated or not this label's table")
    pid = layout.columns["PRODUCT_ID"]
    dtype = np.dtype({"names": ["pid"], "formats": [f"S{pid.size}"], "offsets": [pid.start], "itemsize": rb})
    keys = np.array(sorted(k.encode() for k in wanted), dtype=f"S{pid.size}") if wanted else None
    found: dict[str, dict] = {}
    n_chunks = -(-size // (rb * CHUNK_ROWS))
    with open(p, "rb") as fh:
        for k in track(range(n_chunks), f"scan {p.name}", n_chunks):
            chunk = fh.read(rb * CHUNK_ROWS)
            if k == 0:
                _check_first_row(p, layout, chunk[:rb])
            if keys is None or len(found) == len(wanted):
                break
            ids = np.char.upper(np.char.strip(np.frombuffer(chunk, dtype=dtype)["pid"], b' "'))
            for at in np.flatnonzero(np.isin(ids, keys)):
                row = layout.parse_row(chunk[at * rb:(at + 1) * rb])
                found.setdefault(wanted[index_product_id(row["PRODUCT_ID"])], row)
    return found


def index_product_id(product_id: str) -> str:
    """The id a product has in the EDR cumulative index: upper case, and a NAC CDR's ``LC``/``RC``
    (or an ISIS cube made from it) names its EDR ``LE``/``RE``."""
    pid = str(product_id).strip().upper()
    if len(pid) > 2 and pid.startswith("M") and pid[-2] in "LR" and pid[-1] == "C":
        pid = pid[:-1] + "E"
    return pid


def _check_first_row(p: Path, layout: IndexLayout, row: bytes) -> None:
    pid = layout.columns["PRODUCT_ID"]
    value = row[pid.start:pid.start + pid.size].decode("ascii", "replace").strip()
    quoted = pid.start >= 1 and row[pid.start - 1:pid.start] == b'"'
    if not value or not (quoted or value[:1].isalnum()):
        raise IndexFileError(f"{p}: first row has no PRODUCT_ID at byte {pid.start + 1} "
                          f"({layout.label_path.name}); not this label's table")


def _table_object(label: Block) -> Block | None:
    for kind, name, block in label.blocks:
        if kind == "OBJECT" and block.children("COLUMN") and ("TABLE" in name.upper()):
            return block
    return None


def _same_number(value: float, constant) -> bool:
    try:
        return abs(float(value) - float(constant)) < 1e-9
    except (TypeError, ValueError):
        return False


def _int(v) -> int | None:
    try:
        return int(v)
    except (TypeError, ValueError):
        return None
