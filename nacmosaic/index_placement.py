"""Placement priors from the LROC cumulative index for products with no map georeferencing (EDR,
CDR, ISIS level 1): the footprint from a row's four corner coordinates, mapped line by line into
the mosaic CRS (:class:`nacmosaic.strip_placement.StripPlacement`).

Corners (``UPPER_LEFT_LATITUDE`` ... ``LOWER_RIGHT_LONGITUDE``, planetocentric degrees, F6.2) are
taken as the centres of the image's corner pixels: upper = first line, left = first sample, of
the image as nacmosaic reads it (NAC-R lines already un-mirrored by the reader). The strip's
centre line is the great circle through the centres of its first and last lines, its lines evenly
spaced along it; each line spans a constant across-track vector (the mean of the first and last
lines', carried along the track), so the four rounded corners average into the shape of a real
strip (:func:`_strip_model`). Every point is projected into the mosaic CRS (planetocentric
latitude is the CRS's latitude on the IAU lunar sphere).

Checked against the product: the row's IMAGE_LINES x LINE_SAMPLES must be the raster's size, and
the corners' extent must match the size times RESOLUTION (within quantisation and the along-track
scale freedom of a pushbroom). The orientation is checked against ``LRO_FLIGHT_DIRECTION``
(``-X``: the image is a rotation of the ground, ``+X``: a mirror image, the spacecraft flying
yawed by 180 deg); the real index rows of the near side in tests/fixtures (``-X``, ascending)
give lines running north and samples west, a rotation. ``ORBIT_NODE`` is not checked: the far-side
rows of the same ascending orbit have lines running south.
"""

from __future__ import annotations

import logging
import math
from dataclasses import replace
from typing import Mapping, Sequence

import numpy as np
from rasterio.crs import CRS

from nacbase.errors import InputError
from nacmosaic.frames import Frame
from nacmosaic.strip_placement import StripPlacement
from synth.dem_io import MOON_RADIUS_M  # the IAU 2015 sphere the index's coordinates live on

log = logging.getLogger(__name__)

#: half the 0.01 deg step of the index's F6.2 corner coordinates (deg)
CORNER_QUANTUM_DEG = 0.005
#: relief assumed for the displacement part of the prior error (m): lunar highlands reach km
RELIEF_M = 1000.0
#: NAC pointing error after calibration (m)
POINTING_ERROR_M = 20.0
#: the smallest search margin an index-placed frame gets (m): the issue's planning figure
MIN_INDEX_MARGIN_M = 500.0
#: a pair's window covers relative offsets up to the margin; two independent priors each off by
#: e are off by about sqrt(2) e relative to each other
PAIR_ERROR_FACTOR = math.sqrt(2.0)
#: the corners' across-track span may differ from LINE_SAMPLES x RESOLUTION by this share...
ACROSS_TOLERANCE = 0.2
#: ...and the along-track span from IMAGE_LINES x RESOLUTION by this share (the line rate need not
#: match the ground speed: a real 52224-line row spans 13 % more than its nominal size, and a
#: real 52224-line row near the south pole (M101021090LE, RESOLUTION 1.268 m, the mean of
#: 0.86-1.67) 32 % more)
ALONG_TOLERANCE = 0.5
#: ...beyond this many corner quanta (the span's own rounding)
SPAN_QUANTA = 2.0
#: strips at least this long (m) place their middle line at the row's CENTER: there the centre's
#: 0.01 deg rounding is under 1.5 % of the length, and real 100,000-line rows put their centre
#: 230-530 m off the arc's midpoint
CENTRE_NODE_MIN_M = 20_000.0
#: ...unless it lies farther than this share of the strip from the midpoint (a row in error)
CENTRE_NODE_MAX_SHIFT = 0.05
#: mosaics centred poleward of this latitude (deg) default to polar stereographic
POLAR_LATITUDE_DEG = 60.0
SOUTH_POLAR_CRS, NORTH_POLAR_CRS = "IAU_2015:30135", "IAU_2015:30130"
CORNERS = ("UPPER_LEFT", "UPPER_RIGHT", "LOWER_LEFT", "LOWER_RIGHT")


class IndexPlacementError(InputError):
    """An index row cannot place its product (the message names the file and the row)."""


def row_corners(row: Mapping) -> dict[str, tuple[float, float]] | None:
    """The row's four corners as (lon, lat) degrees, or None when any is N/A."""
    out = {}
    for c in CORNERS:
        lat, lon = row.get(f"{c}_LATITUDE"), row.get(f"{c}_LONGITUDE")
        if lat is None or lon is None:
            return None
        out[c] = (float(lon), float(lat))
    return out


def default_crs(rows: Sequence[Mapping]) -> CRS:
    """A mosaic CRS for frames placed only by the index: polar stereographic poleward of
    :data:`POLAR_LATITUDE_DEG`, else a stereographic projection centred on the rows' mean centre."""
    lats = [r["CENTER_LATITUDE"] for r in rows if r.get("CENTER_LATITUDE") is not None]
    lons = [r["CENTER_LONGITUDE"] for r in rows if r.get("CENTER_LONGITUDE") is not None]
    if not lats:
        raise IndexPlacementError("index rows give no CENTER_LATITUDE: no mosaic CRS can be chosen; give --crs")
    lat = float(np.mean(lats))
    if abs(lat) >= POLAR_LATITUDE_DEG:
        return _crs(SOUTH_POLAR_CRS if lat < 0 else NORTH_POLAR_CRS)
    v = np.mean([_unit(lo, la) for lo, la in zip(lons, lats)], axis=0)
    lon = math.degrees(math.atan2(v[1], v[0])) % 360.0
    return _crs(f"+proj=stere +lat_0={lat:.4f} +lon_0={lon:.4f} +k=1 +x_0=0 +y_0=0 +R={MOON_RADIUS_M:.0f} +units=m")


def _crs(text: str) -> CRS:
    from pyproj import CRS as PCRS

    return CRS.from_wkt(PCRS.from_user_input(text).to_wkt())


def placement_from_row(frame: Frame, row: Mapping, crs: CRS) -> StripPlacement:
    """The placement of ``frame`` from its index ``row`` in ``crs`` (raises
    :class:`IndexPlacementError` when the row does not describe this raster)."""
    corners = row_corners(row)
    pid = row.get("PRODUCT_ID")
    if corners is None:
        raise IndexPlacementError(f"{frame.path}: index row {pid} has no corner coordinates (N/A)")
    check_size(frame, row, corners)
    strip = _strip_model({c: _unit(*corners[c]) for c in CORNERS}, f"{frame.path}: index row {pid}",
                         _centre(row))
    w, h = frame.width, frame.height
    from pyproj import Transformer

    to_map = Transformer.from_crs(_geodetic(crs), crs.to_wkt(), always_xy=True)

    def forward(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = strip(y / max(h - 1, 1), x / max(w - 1, 1))
        lon = np.degrees(np.arctan2(p[..., 1], p[..., 0]))
        lat = np.degrees(np.arcsin(np.clip(p[..., 2] / np.linalg.norm(p, axis=-1), -1, 1)))
        mx, my = to_map.transform(lon, lat)
        return np.asarray(mx), np.asarray(my)

    error = prior_error_m(row)
    return StripPlacement.from_function(crs, w, h, forward, source="index footprint", error_m=error,
                                        margin_m=max(MIN_INDEX_MARGIN_M, PAIR_ERROR_FACTOR * error))


def _strip_model(vec: Mapping[str, np.ndarray], what: str, centre: np.ndarray | None = None):
    """The strip as ``(t, s) -> unit vectors``: line fraction ``t`` (0 first line, 1 last) along
    the great circle through the centres of its first and last lines, sample fraction ``s`` (0
    first sample, 1 last) along a constant across-track vector (the mean of the first and last
    lines', in the track's moving frame). Averaging the four rounded corners so, the footprint
    keeps the shape of a real strip (parallel sides, even line spacing) instead of a quadrilateral
    bent by each corner's rounding, which no registration model could undo. On a long strip the
    lines need not be evenly spaced along the arc (the ground speed changes over an elliptical
    orbit): there the row's ``centre`` (unit vector) sets where the middle line falls
    (:func:`_line_to_arc`). ``vec``: the corners' unit vectors by name; ``what`` starts the error
    message."""
    c0, c1 = _norm(vec["UPPER_LEFT"] + vec["UPPER_RIGHT"]), _norm(vec["LOWER_LEFT"] + vec["LOWER_RIGHT"])
    axis = np.cross(c0, c1)
    if np.linalg.norm(axis) < 1e-12:
        raise IndexPlacementError(f"{what} puts the first and last lines at the same point"
                                  " (0.01 deg corners are too coarse for a frame this short)")
    axis = axis / np.linalg.norm(axis)
    to_arc = _line_to_arc(c0, c1, axis, centre)

    def frame_at(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        track = _norm(np.cross(axis, c))
        return track, np.cross(c, track)

    across = []
    for c, (lo, hi) in ((c0, ("UPPER_LEFT", "UPPER_RIGHT")), (c1, ("LOWER_LEFT", "LOWER_RIGHT"))):
        track, normal = frame_at(c)
        a = vec[hi] - vec[lo]
        across.append((float(a @ track), float(a @ normal)))
    alpha, beta = np.mean(across, axis=0)

    def strip(t: np.ndarray, s: np.ndarray) -> np.ndarray:
        c = _slerp(c0, c1, to_arc(np.asarray(t, float))[..., None])
        c = c / np.linalg.norm(c, axis=-1, keepdims=True)
        track = np.cross(axis, c)
        track = track / np.linalg.norm(track, axis=-1, keepdims=True)
        normal = np.cross(c, track)
        offset = (np.asarray(s, float)[..., None] - 0.5) * (alpha * track + beta * normal)
        return c + offset

    return strip


def _norm(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _centre(row: Mapping) -> np.ndarray | None:
    """The row's CENTER_LONGITUDE / CENTER_LATITUDE as a unit vector (None when not given)."""
    lon, lat = row.get("CENTER_LONGITUDE"), row.get("CENTER_LATITUDE")
    return None if lon is None or lat is None else _unit(float(lon), float(lat))


def _line_to_arc(c0: np.ndarray, c1: np.ndarray, axis: np.ndarray, centre: np.ndarray | None):
    """Line fraction -> arc fraction from ``c0`` to ``c1``: the identity, or on a strip longer
    than :data:`CENTRE_NODE_MIN_M` the quadratic through (0, 0), (0.5, u_c), (1, 1), where u_c is
    the arc fraction of ``centre`` projected on the track (kept within
    :data:`CENTRE_NODE_MAX_SHIFT` of 0.5, where the map stays monotonic and plausible)."""
    total = math.acos(float(np.clip(c0 @ c1, -1.0, 1.0)))
    if centre is None or total * MOON_RADIUS_M < CENTRE_NODE_MIN_M:
        return lambda t: t
    on_track = _norm(centre - (centre @ axis) * axis)
    u_c = math.atan2(float(np.cross(c0, on_track) @ axis), float(c0 @ on_track)) / total
    if abs(u_c - 0.5) > CENTRE_NODE_MAX_SHIFT:
        return lambda t: t
    bend = 4.0 * (u_c - 0.5)
    return lambda t: t + bend * t * (1.0 - t)


def prior_error_m(row: Mapping) -> float:
    """Expected error (m) of an index footprint: the corners' rounding, relief displacement
    (:data:`RELIEF_M` x tan emission) and pointing."""
    lat = math.radians(float(row.get("CENTER_LATITUDE") or 0.0))
    q = math.radians(CORNER_QUANTUM_DEG) * MOON_RADIUS_M
    rounding = math.hypot(q, q * math.cos(lat))
    emission = row.get("EMISSION_ANGLE")
    relief = RELIEF_M * math.tan(math.radians(float(emission))) if emission is not None else RELIEF_M
    return rounding + relief + POINTING_ERROR_M


def check_size(frame: Frame, row: Mapping, corners: Mapping[str, tuple[float, float]]) -> None:
    """Raise :class:`IndexPlacementError` when the row's size or corner span disagrees with the
    raster (a crop, another product's row, or corners of another summing mode)."""
    pid = row.get("PRODUCT_ID")
    lines, samples = row.get("IMAGE_LINES"), row.get("LINE_SAMPLES")
    if (lines, samples) != (frame.height, frame.width):
        raise IndexPlacementError(f"{frame.path}: index row {pid} says {lines} x {samples} (lines x samples) but "
                                  f"the file holds {frame.height} x {frame.width}: its corners do not describe this raster")
    res = row.get("RESOLUTION")
    if not res:
        return
    across = np.mean([_arc_m(corners["UPPER_LEFT"], corners["UPPER_RIGHT"]),
                      _arc_m(corners["LOWER_LEFT"], corners["LOWER_RIGHT"])])
    along = np.mean([_arc_m(corners["UPPER_LEFT"], corners["LOWER_LEFT"]),
                     _arc_m(corners["UPPER_RIGHT"], corners["LOWER_RIGHT"])])
    slack = SPAN_QUANTA * math.radians(2 * CORNER_QUANTUM_DEG) * MOON_RADIUS_M
    for what, span, nominal, tol in (("across", across, samples * res, ACROSS_TOLERANCE),
                                     ("along", along, lines * res, ALONG_TOLERANCE)):
        if abs(span - nominal) > tol * nominal + slack:
            raise IndexPlacementError(
                f"{frame.path}: index row {pid} corners span {span:.0f} m {what} track but {samples if what == 'across' else lines} "
                f"pixels at its RESOLUTION {res} m are {nominal:.0f} m: the corners do not describe this product")


def orientation_notes(frame: Frame, row: Mapping, placement: StripPlacement) -> list[str]:
    """Disagreements between the placed footprint's orientation and the row's flight direction,
    and between the row's frame id and the label's (one-line warnings; the corners are used as
    they are)."""
    notes, pid = [], row.get("PRODUCT_ID")
    c = placement.pixel_to_map(np.array([[0, 0], [frame.width - 1, 0], [0, frame.height - 1]], float))
    east_north = _local_east_north(placement.crs, c)
    a, b = east_north[1] - east_north[0], east_north[2] - east_north[0]
    mirrored = a[0] * b[1] - a[1] * b[0] > 0  # a north-up image (x east, y south) has a negative cross product
    direction = row.get("LRO_FLIGHT_DIRECTION")
    if direction in ("+X", "-X") and mirrored != (direction == "+X"):
        notes.append(f"{frame.name}: index row {pid} corners make the image {'a mirror image' if mirrored else 'a rotation'} "
                     f"of the ground, unexpected for flight direction {direction}; the corners are used")
    # ORBIT_NODE is not checked against the lines' direction: the real rows of a far-side pass
    # (orbit 73, longitude 174) say "A" while their lines run south, so the flag names the
    # orbit's half, not the local direction of travel
    fid, own = row.get("NAC_FRAME_ID"), frame.product.frame_id if frame.product else None
    if fid and own and fid.upper() != own.upper():
        notes.append(f"{frame.name}: index row {pid} is for the {fid} camera, the label says {own}")
    return notes


def with_index_placement(frames: Sequence[Frame], rows: Mapping[str, Mapping], ids: Sequence[str],
                         crs: CRS) -> list[Frame]:
    """``frames`` with an index placement in ``crs`` for every frame without map georeferencing
    whose row is in ``rows`` (keyed by ``ids``, the frames' product ids). Georeferenced frames
    and frames missing from the index are returned unchanged."""
    out = []
    for f, pid in zip(frames, ids):
        row = rows.get(pid)
        if f.georeferenced or row is None:
            out.append(f)
            continue
        placement = placement_from_row(f, row, crs)
        for note in orientation_notes(f, row, placement):
            log.warning("%s", note)
        out.append(replace(f, crs=crs, transform=placement.affine(), placement=placement))
    return out


def index_placer(index, index_label, crs: CRS | None):
    """The ``place`` step of :func:`nacmosaic.frames.open_frames` for ``build --index``: reads
    the rows of the given frames once (kept on the returned callable as ``.rows``, keyed by
    product id, for the sun step), places every unprojected frame found, leaves out with a
    warning every unprojected frame the index lacks, and refuses mixed summing. The CRS is
    ``crs``, else the first georeferenced frame's, else :func:`default_crs` of the rows."""
    from nacmosaic.index_sun import frame_product_id, index_rows

    def place(frames: list[Frame]) -> list[Frame]:
        ids = [frame_product_id(f) for f in frames]
        rows = index_rows(ids, index, index_label)
        place.rows = rows
        target = crs or next((f.crs for f in frames if f.georeferenced), None)
        found = [rows[i] for f, i in zip(frames, ids) if i in rows and not f.georeferenced]
        if target is None and found:
            target = default_crs(found)
        placed = with_index_placement(frames, rows, ids, target) if found else list(frames)
        kept = []
        for f, pid in zip(placed, ids):
            if f.placed:
                kept.append(f)
                continue
            log.warning("%s: product %s has no map georeferencing and is not in the index %s: left out of the "
                        "mosaic (nothing places it; add its index row or map-project it)", f.name, pid, index)
        if not kept:
            raise InputError(f"none of the frames can be placed: none has map georeferencing or a row in {index}")
        check_summing(kept)
        return kept

    place.rows = {}
    return place


def search_margin_m(frames: Sequence[Frame], requested_m: float) -> float:
    """The search margin (m) a build uses: ``requested_m``, raised to cover the largest index
    prior's margin (each index-placed frame's ``placement.margin_m``)."""
    return max([requested_m] + [f.placement.margin_m for f in frames if f.placement is not None])


def check_summing(frames: Sequence[Frame]) -> None:
    """Refuse index-placed frames of mixed cross-track summing: one line naming a frame of each."""
    modes: dict[int, str] = {}
    for f in frames:
        if f.placement is not None and f.product is not None and f.product.summing is not None:
            modes.setdefault(f.product.summing, f.name)
    if len(modes) > 1:
        seen = ", ".join(f"{m} ({name})" for m, name in sorted(modes.items()))
        raise InputError(f"mixed cross-track summing modes among the unprojected frames: {seen}; their pixels "
                         "differ 2x in width across track: build each mode separately, or map-project them first")


# ---------------------------------------------------------------------------------------------
# Sphere arithmetic (unit vectors; lon/lat degrees, planetocentric)


def _unit(lon: float, lat: float) -> np.ndarray:
    lo, la = math.radians(lon), math.radians(lat)
    return np.array([math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la)])


def _slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points at fraction ``t`` (any shape + (1,), extrapolating outside 0-1) along the great
    circle from ``a`` to ``b`` (vectors (..., 3)), scaled as unit vectors."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    cos = np.clip(np.sum(a * b, axis=-1, keepdims=True), -1.0, 1.0)
    omega = np.arccos(cos)
    small = omega < 1e-12
    sin = np.where(small, 1.0, np.sin(omega))
    wa = np.where(small, 1 - t, np.sin((1 - t) * omega) / sin)
    wb = np.where(small, t, np.sin(t * omega) / sin)
    return wa * a + wb * b


def _arc_m(p: tuple[float, float], q: tuple[float, float]) -> float:
    return float(np.arccos(np.clip(np.dot(_unit(*p), _unit(*q)), -1, 1)) * MOON_RADIUS_M)


def _geodetic(crs: CRS) -> str:
    from pyproj import CRS as PCRS

    return PCRS.from_wkt(crs.to_wkt()).geodetic_crs.to_wkt()


def _local_east_north(crs: CRS, pts: np.ndarray) -> np.ndarray:
    """Map points (N, 2) as east/north metres of an orthographic view centred on the first point
    (x east, y north there, also right at a pole's edge where longitudes fan out)."""
    from pyproj import Transformer

    lon, lat = Transformer.from_crs(crs.to_wkt(), _geodetic(crs), always_xy=True).transform(pts[:, 0], pts[:, 1])
    ortho = _crs(f"+proj=ortho +lat_0={lat[0]:.9f} +lon_0={lon[0]:.9f} +R={MOON_RADIUS_M:.0f} +units=m")
    x, y = Transformer.from_crs(_geodetic(crs), ortho.to_wkt(), always_xy=True).transform(lon, lat)
    return np.stack([np.asarray(x), np.asarray(y)], 1)
