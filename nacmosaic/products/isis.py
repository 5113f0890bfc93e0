"""ISIS3 cubes: level 1 (camera geometry: after ``lronac2isis``, ``lronaccal``, ``lronacecho``,
``spiceinit``; no Mapping group) and level 2 (after ``cam2map``: a Mapping group, which GDAL turns
into the CRS and transform).

The label comes from GDAL's ``json:ISIS3`` metadata domain. Product id: Archive ``ProductId``;
instrument: Instrument ``InstrumentId`` (``NACL``/``NACR``); start time: Instrument
``StartTime``; summing: Instrument ``SpatialSumming``; units from Radiometry ``RadiometricType``
(``IOF`` -> I/F). Special pixels (ISIS ``SpecialPixel.h``): every stored value below the valid
minimum of its pixel type (Null, Lrs, Lis, His, Hrs) is invalid, not only the Null that GDAL
declares as nodata. ``Base``/``Multiplier`` in the Pixels group scale stored integers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nacmosaic.products.pixels import PixelModel
from nacmosaic.products.product import ISIS_L1, ISIS_L2, Product, id_from_name
from nacmosaic.products.pds3 import LabelError

#: smallest valid stored value per ISIS pixel type; special pixels sit below it (SpecialPixel.h:
#: VALID_MIN4 = 0xFF7FFFFA as float32, VALID_MIN2 = -32752, VALID_MINU2 = 3, VALID_MIN1 = 1)
VALID_MIN = {
    "real": float(np.array([0xFF7FFFFA], np.uint32).view(np.float32)[0]),
    "signedword": -32752.0,
    "unsignedword": 3.0,
    "unsignedbyte": 1.0,
}
#: largest valid stored value for the integer types (above it: high saturation specials)
VALID_MAX = {"signedword": 32767.0, "unsignedword": 65522.0, "unsignedbyte": 254.0}
#: Radiometry RadiometricType -> units
_RADIOMETRY_UNITS = {"IOF": "I/F", "RADIANCE": "radiance"}


def describe(p: Path, ds) -> Product:
    """The product in the ISIS3 cube ``p`` (open in GDAL as ``ds``)."""
    cube = _cube_label(p, ds)
    inst = _group(cube, "Instrument")
    archive = _group(cube, "Archive")
    mapping = _group(cube, "Mapping")
    pixels_group = _group(_group(cube, "Core"), "Pixels")
    kind = ISIS_L2 if mapping else ISIS_L1
    pid = _value(archive, "ProductId") or _value(inst, "ProductId") or id_from_name(p)
    instrument = _instrument(inst)
    pixel_type = str(_value(pixels_group, "Type") or "real").lower()
    base = float(_value(pixels_group, "Base") or 0.0)
    mult = float(_value(pixels_group, "Multiplier") or 1.0)
    radiometric = str(_value(_group(cube, "Radiometry"), "RadiometricType") or "").upper()
    units = _RADIOMETRY_UNITS.get(radiometric, "DN" if instrument.startswith("NAC") else "unknown")
    pixels = PixelModel(scale=1.0 if pixel_type == "real" else mult, offset=0.0 if pixel_type == "real" else base,
                        valid_min=VALID_MIN.get(pixel_type), valid_max=VALID_MAX.get(pixel_type), units=units)
    warnings = []
    if not instrument.startswith("NAC"):
        what = f"instrument {instrument}" if inst else "no Instrument group"
        warnings.append(f"{p.name}: not an LROC NAC product ({what}); read as a generic raster")
    summing = _value(inst, "SpatialSumming")
    return Product(p, kind, product_id=str(pid), instrument=instrument, pixels=pixels,
                   summing=int(summing) if summing is not None else None,
                   frame_id=_value(inst, "FrameId"), version=_value(archive, "ProductVersionId"),
                   start_time=_value(inst, "StartTime"), map_projected=bool(mapping), warnings=tuple(warnings))


def _cube_label(p: Path, ds) -> dict:
    from nacmosaic.sun import label_tags

    cube = label_tags(ds).get("json:ISIS3", {}).get("IsisCube")
    if not isinstance(cube, dict):
        raise LabelError(f"{p}: ISIS3 cube label could not be read (no IsisCube object)")
    return cube


def _group(parent: dict, name: str) -> dict:
    g = parent.get(name) if isinstance(parent, dict) else None
    return g if isinstance(g, dict) else {}


def _value(group: dict, key: str):
    v = group.get(key)
    if isinstance(v, dict):  # {"value": 0.3376, "unit": "ms"}
        v = v.get("value")
    return v


def _instrument(inst: dict) -> str:
    ident = str(_value(inst, "InstrumentId") or "").upper()
    if ident in ("NACL", "NACR"):
        return "NAC-" + ident[-1]
    if ident.startswith("WAC"):
        return "WAC"
    return ident or "unknown"
