"""What an input file is, told from its contents (label or magic bytes), never its extension.

:func:`describe_product` sniffs the file: a PDS3 label (``PDS_VERSION_ID``) goes to
:mod:`nacmosaic.products.pds`, an ISIS3 cube label (``Object = IsisCube``) to
:mod:`nacmosaic.products.isis`, a TIFF to the GeoTIFF route, anything else is read as a generic
raster by GDAL with a warning.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from nacmosaic.products.pixels import PixelModel

#: product kinds, as ``inspect`` prints them
EDR, CDR, RDR = "EDR", "CDR", "RDR"
ISIS_L1, ISIS_L2 = "ISIS level 1", "ISIS level 2"
GEOTIFF, OTHER = "GeoTIFF", "other"
KINDS = (EDR, CDR, RDR, ISIS_L1, ISIS_L2, GEOTIFF, OTHER)

_TIFF_MAGIC = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")
_ISIS_MAGIC = b"OBJECT = ISISCUBE"
_LROC_NAME = re.compile(r"^(M\d+[A-Z]{2})(?=[._]|$)")
#: bytes read to recognise a file
_SNIFF_BYTES = 64


@dataclass(frozen=True)
class Product:
    """An input product as its label describes it.

    ``instrument``: ``NAC-L``/``NAC-R`` (or ``NAC`` when the barrel is unknown), ``WAC``, another
    instrument's name, or ``unknown``. ``summing``: cross-track summing (1 or 2; 5064 or 2532
    samples), None if not given. ``map_projected``: the label carries a map projection (RDR,
    ISIS level 2) or, for GeoTIFF and others, GDAL found a CRS. ``warnings``: one-line notes that
    ``inspect`` and ``build`` print (not NAC, truncated data, ...).
    """

    path: Path
    kind: str
    product_id: str | None = None
    instrument: str = "unknown"
    pixels: PixelModel = field(default_factory=PixelModel)
    summing: int | None = None
    frame_id: str | None = None
    version: str | None = None
    start_time: str | None = None
    label_lines: int | None = None
    map_projected: bool = False
    warnings: tuple[str, ...] = ()

    @property
    def is_nac(self) -> bool:
        return self.instrument.startswith("NAC")

    @property
    def units(self) -> str:
        return self.pixels.units


def sniff(path: str | os.PathLike) -> str:
    """``pds3``, ``isis3``, ``tiff`` or ``other`` from the file's first bytes."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(_SNIFF_BYTES)
    except OSError:
        return "other"
    text = b" ".join(head.split()).upper()
    if text.startswith(b"PDS_VERSION_ID"):
        return "pds3"
    if text.startswith(_ISIS_MAGIC):
        return "isis3"
    if head[:4] in _TIFF_MAGIC:
        return "tiff"
    return "other"


def check_readable(path: str | os.PathLike) -> None:
    """Raise :class:`~nacmosaic.products.pds3.LabelError` when ``path`` starts a PDS3 label that is
    truncated or malformed (checked before GDAL opens the file, so the error says what is wrong)."""
    if sniff(path) == "pds3":
        from nacmosaic.products.pds3 import read_label

        read_label(path)


def describe_product(path: str | os.PathLike, ds) -> Product:
    """Describe the product at ``path``, open in GDAL as ``ds`` (header reads only).

    Raises :class:`nacmosaic.products.pds3.LabelError` for a truncated or malformed PDS3 label and
    :class:`nacmosaic.products.compand.CompandingError` for an EDR whose companding cannot be
    inverted.
    """
    from nacmosaic.products import isis, pds

    p = Path(path)
    kind = sniff(p)
    if kind == "pds3":
        return pds.describe(p, ds)
    if kind == "isis3":
        return isis.describe(p, ds)
    georef = ds.crs is not None and not ds.transform.is_identity
    if kind == "tiff":
        return Product(p, GEOTIFF, product_id=_id_from_name(p), map_projected=georef)
    return Product(p, OTHER, product_id=_id_from_name(p), map_projected=georef,
                   warnings=(f"{p.name}: not a PDS3, ISIS3 or GeoTIFF product ({ds.driver}); "
                             "read as a generic raster",))


def _id_from_name(p: Path) -> str:
    """A product id from a file name: an LROC id at its start (``M123LE.cal.cub`` -> ``M123LE``),
    else the stem."""
    m = _LROC_NAME.match(p.name)
    return m.group(1) if m else p.stem


def id_from_name(p: Path) -> str:
    """Public alias of the file-name rule (for products whose label holds no id)."""
    return _id_from_name(p)


def check_label_size(p: Path, label_lines: int | None, label_samples: int | None, ds) -> tuple[str, ...]:
    """A warning when the raster holds fewer lines or samples than its label says (a truncated
    file: GDAL reads what is there)."""
    if label_lines is None or label_samples is None:
        return ()
    if (ds.height, ds.width) == (label_lines, label_samples):
        return ()
    return (f"{p.name}: the label says {label_lines} x {label_samples} (lines x samples) but the file "
            f"holds {ds.height} x {ds.width}; only what is there is read",)
