"""PDS3 products: LROC NAC EDR (companded 8-bit DN), CDR (16-bit scaled I/F), map-projected RDR,
and any other PDS3 image (a generic raster, with a warning).

Keywords, from the real EDR labels (fixtures) and the CDR layout ISIS ``lronac2pds`` writes:
``DATA_SET_ID`` (``LRO-L-LROC-2-EDR-V1.0`` / ``LRO-L-LROC-3-CDR-V1.0``), ``PRODUCT_TYPE``,
``PRODUCT_ID`` (``M...LE/RE/LC/RC``), ``PRODUCT_VERSION_ID`` (``v1.2``), ``FRAME_ID``
(LEFT/RIGHT), ``CROSSTRACK_SUMMING``, ``START_TIME``, ``LRO:XTERM/MTERM/BTERM``; in the IMAGE
object ``LINES``, ``LINE_SAMPLES``, ``SCALING_FACTOR``, ``OFFSET``, ``VALID_MINIMUM``,
``VALID_MAXIMUM`` and the special values ``NULL``, ``LOW_REPR_SATURATION``, ... (all below
``VALID_MINIMUM``). An ``IMAGE_MAP_PROJECTION`` object makes the product an RDR (map-projected).
"""

from __future__ import annotations

import re
from pathlib import Path

from nacmosaic.products.compand import decompand_table
from nacmosaic.products.pds3 import Block, read_label
from nacmosaic.products.pixels import PixelModel
from nacmosaic.products.product import CDR, EDR, OTHER, RDR, Product, check_label_size

#: NAC-R EDRs of a product version below this store every line mirrored (right to left); ISIS
#: lronac2isis flips them on import (``FRAME_ID == RIGHT && versionId < 1.30``)
NACR_MIRROR_BELOW_VERSION = 1.30
#: CDR stored values below this are PDS/ISIS special values (NULL -32768 ... HRS -32764), when the
#: label gives no VALID_MINIMUM (the value ISIS lronac2pds writes)
CDR_VALID_MINIMUM = -32752
_NAC_ID = re.compile(r"^M\d+([LR])[EC]$")
_WAC_ID = re.compile(r"^M\d+[CUVM][EC]$")


def describe(p: Path, ds) -> Product:
    """The product whose PDS3 label starts ``p`` (GDAL has it open as ``ds``)."""
    label = read_label(p)
    image = label.child("IMAGE") or Block()
    kind = _kind(label)
    pid = _text(label.get("PRODUCT_ID"))
    instrument = _instrument(label, pid)
    frame_id = _text(label.get("FRAME_ID"))
    version = _text(label.get("PRODUCT_VERSION_ID"))
    summing = _int(label.get("CROSSTRACK_SUMMING"))
    warnings = list(check_label_size(p, _int(image.get("LINES")), _int(image.get("LINE_SAMPLES")), ds))
    warnings += _short_file(p, label)
    nac = instrument.startswith("NAC")
    if not nac:
        warnings.append(f"{p.name}: not an LROC NAC product (instrument {instrument}); read as a generic raster")
    if kind == EDR and nac:
        pixels = _edr_pixels(p, label, frame_id, version)
    elif kind == CDR and nac:
        pixels = _cdr_pixels(image)
    else:
        pixels = _generic_pixels(image)
    return Product(p, kind, product_id=pid, instrument=instrument, pixels=pixels, summing=summing,
                   frame_id=frame_id, version=version, start_time=_text(label.get("START_TIME")),
                   label_lines=_int(image.get("LINES")), map_projected=kind == RDR, warnings=tuple(warnings))


def _kind(label: Block) -> str:
    if label.child("IMAGE_MAP_PROJECTION") is not None:
        return RDR
    data_set = (_text(label.get("DATA_SET_ID")) or "").upper()
    product_type = (_text(label.get("PRODUCT_TYPE")) or "").upper()
    if "-2-EDR" in data_set or product_type == "EDR":
        return EDR
    if "-3-CDR" in data_set or product_type == "CDR":
        return CDR
    return OTHER


def _instrument(label: Block, pid: str | None) -> str:
    inst = (_text(label.get("INSTRUMENT_ID")) or "").upper()
    frame = (_text(label.get("FRAME_ID")) or "").upper()
    if inst == "LROC":
        if pid and _NAC_ID.match(pid.upper()):
            return "NAC-" + _NAC_ID.match(pid.upper()).group(1)
        if frame in ("LEFT", "RIGHT"):
            return "NAC-" + frame[0]
        original = (_text(label.get("ORIGINAL_PRODUCT_ID")) or "").lower()
        if original.startswith("wac") or (pid and _WAC_ID.match(pid.upper())):
            return "WAC"
        return "LROC (camera unknown)"
    return inst or (_text(label.get("INSTRUMENT_NAME")) or "unknown")


def _edr_pixels(p: Path, label: Block, frame_id: str | None, version: str | None) -> PixelModel:
    terms = [label.get(k) for k in ("LRO:XTERM", "LRO:MTERM", "LRO:BTERM")]
    if any(t is None for t in terms):
        from nacmosaic.products.compand import CompandingError

        raise CompandingError(f"{p}: EDR label lacks LRO:XTERM/LRO:MTERM/LRO:BTERM; cannot decompand "
                              "(import it with ISIS lronac2isis instead)")
    table = decompand_table(*[_list(t) for t in terms], source=str(p))
    mirror = (frame_id or "").upper() == "RIGHT" and _version_number(version) < NACR_MIRROR_BELOW_VERSION
    return PixelModel(table=tuple(float(v) for v in table), mirror_samples=mirror, units="DN")


def _cdr_pixels(image: Block) -> PixelModel:
    scale = _float(image.get("SCALING_FACTOR"), 1.0)
    offset = _float(image.get("OFFSET"), 0.0)
    vmin = _float(image.get("VALID_MINIMUM"), CDR_VALID_MINIMUM)
    vmax = _float(image.get("VALID_MAXIMUM"), None)
    return PixelModel(scale=scale, offset=offset, valid_min=vmin, valid_max=vmax, units="I/F")


def _generic_pixels(image: Block) -> PixelModel:
    unit = _text(image.get("UNIT")) or "DN"
    scale = _float(image.get("SCALING_FACTOR"), 1.0)
    offset = _float(image.get("OFFSET"), 0.0)
    return PixelModel(scale=scale, offset=offset, valid_min=_float(image.get("VALID_MINIMUM"), None),
                      valid_max=_float(image.get("VALID_MAXIMUM"), None), units=unit)


def _short_file(p: Path, label: Block) -> list[str]:
    records, record_bytes = _int(label.get("FILE_RECORDS")), _int(label.get("RECORD_BYTES"))
    if not records or not record_bytes or not isinstance(label.get("^IMAGE"), int):
        return []  # detached data file, or no record layout to check
    expected, size = records * record_bytes, p.stat().st_size
    if size >= expected:
        return []
    return [f"{p.name}: file is {size} bytes but its label's FILE_RECORDS x RECORD_BYTES is {expected} "
            "(truncated product); only the image lines present are read"]


def _version_number(version: str | None) -> float:
    """``v1.2`` -> 1.2 (read as a decimal number, as ISIS does: ``v1.10`` is 1.1)."""
    try:
        return float((version or "").strip().lstrip("vV"))
    except ValueError:
        return float("inf")  # unknown version: do not mirror


def _text(v) -> str | None:
    if v is None:
        return None
    return str(v).strip().strip('"').strip() or None


def _int(v) -> int | None:
    try:
        return int(v)
    except (TypeError, ValueError):
        return None


def _float(v, default):
    try:
        return float(v)
    except (TypeError, ValueError):
        return default


def _list(v) -> list:
    return list(v) if isinstance(v, (list, tuple)) else [v]
