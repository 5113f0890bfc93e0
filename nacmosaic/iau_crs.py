"""The ``IAU_2015`` code of a mosaic CRS, for outputs that can carry one (GeoPackage, QGIS project).

A GeoTIFF stores a CRS's definition but not its IAU code, so a mosaic read back has a CRS that
QGIS calls "Unknown". PROJ's identification scores such a definition low (GDAL's WKT1 spells the
polar stereographic axes differently), so a candidate code is accepted only when it has the same
ellipsoid and gives the same coordinates at sample points of the mosaic.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

#: the authority of the IAU 2015 planetary CRSs in PROJ's database
IAU_AUTHORITY = "IAU_2015"
#: lowest pyproj identification confidence (%) worth checking: GDAL's WKT1 of a PROJ-made polar
#: CRS scores 25 for its own code because of axis spelling, so candidates are then verified
MIN_CONFIDENCE = 20
#: largest coordinate difference (metres) between the CRS and its code's at the sample points
SAME_POINT_TOLERANCE_M = 1e-3
#: relative tolerance on the ellipsoid's semi-major axis and inverse flattening
ELLIPSOID_RTOL = 1e-9


def iau_code(crs_wkt: str | None, sample_xy_m: Sequence[Sequence[float]]) -> str | None:
    """``"IAU_2015:NNNNN"`` when the CRS given as WKT is that code's CRS: same ellipsoid and the
    same map coordinates (within :data:`SAME_POINT_TOLERANCE_M`) at ``sample_xy_m``, points in
    metres of the CRS (e.g. the mosaic's corners and centre). None when no code matches."""
    if not crs_wkt:
        return None
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    try:
        crs = CRS.from_wkt(crs_wkt)
        found = crs.to_authority(auth_name=IAU_AUTHORITY, min_confidence=MIN_CONFIDENCE)
    except CRSError:
        return None
    if found is None:
        return None
    code = f"{found[0]}:{found[1]}"
    return code if same_definition(crs, CRS(code), sample_xy_m) else None


def same_definition(crs, other, sample_xy_m: Sequence[Sequence[float]]) -> bool:
    """True when pyproj CRSs ``crs`` and ``other`` have equal ellipsoids and map ``sample_xy_m``
    (metres in ``crs``) to the same coordinates (so equal, whatever the WKT spelling)."""
    from pyproj import Transformer

    ea, eb = crs.ellipsoid, other.ellipsoid
    if ea is None or eb is None:
        return False
    if not (np.isclose(ea.semi_major_metre, eb.semi_major_metre, rtol=ELLIPSOID_RTOL, atol=0)
            and np.isclose(ea.inverse_flattening, eb.inverse_flattening, rtol=ELLIPSOID_RTOL, atol=0)):
        return False
    pts = np.asarray(sample_xy_m, dtype=np.float64).reshape(-1, 2)
    geo = crs.geodetic_crs
    lon, lat = Transformer.from_crs(crs, geo, always_xy=True).transform(pts[:, 0], pts[:, 1])
    x, y = Transformer.from_crs(geo, other, always_xy=True).transform(lon, lat)
    diff = np.hypot(np.asarray(x) - pts[:, 0], np.asarray(y) - pts[:, 1])
    return bool(np.all(np.isfinite(diff)) and diff.max() <= SAME_POINT_TOLERANCE_M)


def crs_wkt_for_output(crs_wkt: str | None, sample_xy_m: Sequence[Sequence[float]]) -> tuple[str | None, str | None]:
    """``(wkt, code)``: the WKT to write into an output that names CRSs by code (the IAU
    code's own WKT, which carries its ID, when :func:`iau_code` finds one; else ``crs_wkt``)."""
    code = iau_code(crs_wkt, sample_xy_m)
    if code is None:
        return crs_wkt, None
    from pyproj import CRS

    return CRS(code).to_wkt(), code
