"""``<out>.footprints.gpkg``: where the build put each frame and which pairs tie them, as a
GeoPackage for a GIS (written through pyogrio, atomically).

Layer ``frames``: one polygon per input frame, its outline after the build's correction (its
input georeferencing for a frame left out), in the mosaic CRS (metres), with what the report
says about it. Layer ``pairs``: one line per accepted pair, between the two frames' corrected
centres. Frame points are pixel-centre coordinates (docs/conventions.md); an outline runs along
the outer pixel edges, the centre is ``((width - 1) / 2, (height - 1) / 2)``.
"""

from __future__ import annotations

import struct
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from nacbase.atomic import atomic_output, write_failure
from nacmosaic.frames import Frame
from nacmosaic.grid import EDGE_POINTS, MosaicGrid, frame_to_grid
from nacmosaic.iau_crs import crs_wkt_for_output
from nacmosaic.transforms import apply

if TYPE_CHECKING:
    from nacmosaic.report import BuildRecord

FRAMES_LAYER = "frames"
PAIRS_LAYER = "pairs"
#: GeoPackage version written: GDAL 3.12 defaults to 1.4, which the GDAL 3.6 of QGIS 3.22 (Debian 12)
#: opens with a "may only be partially supported" warning; these layers need nothing newer than 1.2
GPKG_VERSION = "1.2"
#: GDAL re-reads the SRS it just stored for the first layer in a slightly different WKT and says it
#: registers a new entry when the second layer uses it; it reuses the one entry all the same
_SRS_NOTE = "Passed SRS uses .* identification, but its definition is not compatible"
#: pyogrio's note on a layer without a CRS (a mosaic in pixel coordinates, whose frames have no
#: georeferencing): the report already says so, and the layers are right in those coordinates
_NO_CRS_NOTE = "'crs' was not provided"
#: WKB: little-endian byte order flag and the geometry type codes (ISO / OGC simple features)
_WKB_LITTLE_ENDIAN = 1
_WKB_LINESTRING = 2
_WKB_POLYGON = 3


def footprints_path(output: Path) -> Path:
    """``mosaic.tif`` -> ``mosaic.footprints.gpkg``."""
    return output.with_name(output.stem + ".footprints.gpkg")


def frame_outline(frame: Frame, grid: MosaicGrid, correction: np.ndarray | None, n: int = EDGE_POINTS) -> np.ndarray:
    """The frame's outer pixel edges as a closed ring in map metres of ``grid.crs``, (4 (n - 1) + 1, 2),
    counter-clockwise on the map (the simple-features exterior ring). ``correction``: the
    frame's 3x3 in grid pixels (None = its input georeferencing)."""
    w, h = frame.width - 0.5, frame.height - 0.5
    t = np.linspace(0.0, 1.0, n)[:-1]
    sides = [((-0.5, -0.5), (w, -0.5)), ((w, -0.5), (w, h)), ((w, h), (-0.5, h)), ((-0.5, h), (-0.5, -0.5))]
    ring = np.concatenate([np.outer(1 - t, a) + np.outer(t, b) for a, b in sides])
    ring = np.vstack([ring, ring[:1]])
    m = _to_map(frame, grid, correction, ring)
    return m if _signed_area(m) > 0 else m[::-1]


def frame_centre(frame: Frame, grid: MosaicGrid, correction: np.ndarray | None) -> np.ndarray:
    """The frame's centre pixel after ``correction`` (None = as input), map metres (x, y)."""
    centre = np.array([[(frame.width - 1) / 2, (frame.height - 1) / 2]])
    return _to_map(frame, grid, correction, centre)[0]


def _to_map(frame: Frame, grid: MosaicGrid, correction: np.ndarray | None, points_xy: np.ndarray) -> np.ndarray:
    g = frame_to_grid(frame, grid, points_xy)
    if correction is not None:
        g = apply(correction, g)
    mx, my = grid.pixel_to_map(g[:, 0], g[:, 1])
    return np.stack([mx, my], 1)


def _signed_area(ring: np.ndarray) -> float:
    """Shoelace area of a closed ring (map units squared; > 0 = counter-clockwise with y up)."""
    x, y = ring[:, 0], ring[:, 1]
    return float(0.5 * np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]))


def polygon_wkb(ring: np.ndarray) -> bytes:
    """A one-ring polygon as 2-D WKB."""
    pts = np.ascontiguousarray(ring, dtype="<f8")
    return struct.pack("<BIII", _WKB_LITTLE_ENDIAN, _WKB_POLYGON, 1, len(pts)) + pts.tobytes()


def linestring_wkb(points: np.ndarray) -> bytes:
    """A line string as 2-D WKB."""
    pts = np.ascontiguousarray(points, dtype="<f8")
    return struct.pack("<BII", _WKB_LITTLE_ENDIAN, _WKB_LINESTRING, len(pts)) + pts.tobytes()


def write_footprints(record: "BuildRecord", report: dict, path: Path) -> str | None:
    """Write the GeoPackage of a finished build (``report``: its :func:`build_report` content,
    whose rows give the attributes) to ``path``. Returns the IAU code the layers carry, if any."""
    import pyogrio.raw

    frames_cols, outlines, centres = _frame_columns(record, report)
    pair_cols, lines = _pair_columns(record, report, centres)
    crs = None if record.grid.crs is None else record.grid.crs.to_wkt()
    samples = np.concatenate([np.asarray(o) for o in outlines]) if outlines else np.zeros((0, 2))
    wkt, code = crs_wkt_for_output(crs, samples)
    with atomic_output(path) as tmp, warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_SRS_NOTE)
        warnings.filterwarnings("ignore", message=_NO_CRS_NOTE)
        try:
            for layer, geoms, cols, kind, append in (
                    (FRAMES_LAYER, [polygon_wkb(o) for o in outlines], frames_cols, "Polygon", False),
                    (PAIRS_LAYER, [linestring_wkb(line) for line in lines], pair_cols, "LineString", True)):
                pyogrio.raw.write(str(tmp), np.array(geoms, dtype=object), list(cols.values()), list(cols),
                                  layer=layer, driver="GPKG", geometry_type=kind, crs=wkt, append=append,
                                  dataset_options=None if append else {"VERSION": GPKG_VERSION})
        except (OSError, RuntimeError) as err:  # pyogrio's errors are RuntimeErrors
            raise write_failure(path, err, "write the footprints") from None
    return code


def _frame_columns(record: "BuildRecord", report: dict):
    """The ``frames`` layer's columns (name -> array) and outlines, one per input frame, and the
    corrected centres (map metres) of every registered frame."""
    rows = report["frames"]
    frames, grid, solution = record.frames, record.grid, record.solution
    outlines = [frame_outline(frames[k], grid, solution.transforms[k]) for k in range(len(rows))]
    centres = [frame_centre(f, grid, h) for f, h in zip(frames, solution.transforms)]  # with the reference
    accepted = [(r.i, r.j, p) for r, p in zip(record.results, report["pairs"]) if r.accepted]
    counts = [sum(k in (i, j) for i, j, _ in accepted) for k in range(len(rows))]
    rms = [_frame_rms([p for i, j, p in accepted if k in (i, j)]) for k in range(len(rows))]
    products = [frames[k].product.product_id if frames[k].product is not None else None for k in range(len(rows))]
    sun = [row.get("sun") or {} for row in rows]
    shift = [row.get("shift_m") or {} for row in rows]
    cols = dict(
        name=_text([row["name"] for row in rows]),
        product_id=_text(products),
        file=_text([row["file"] for row in rows]),
        status=_text([row["status"] for row in rows]),
        sun_azimuth_deg=_real([s.get("azimuth_deg") for s in sun]),
        sun_elevation_deg=_real([s.get("elevation_deg") for s in sun]),
        sun_source=_text([s.get("source") for s in sun]),
        shift_east_m=_real([s.get("east") for s in shift]),
        shift_north_m=_real([s.get("north") for s in shift]),
        shift_m=_real([s.get("total") for s in shift]),
        pairs=np.array(counts, dtype=np.int32),
        rms_px=_real(rms),
        rms_m=_real([None if v is None else v * grid.res for v in rms]),
        gain=_real([row.get("gain") for row in rows]),
    )
    return cols, outlines, centres


def _frame_rms(pair_rows: Sequence[dict]) -> float | None:
    """RMS (grid pixels) over a frame's accepted pairs after adjustment, each pair weighted by its
    inliers (the pair RMS is over inliers); None without an accepted pair."""
    got = [(p["inliers"], p["rms_after_adjustment_px"]) for p in pair_rows
           if p.get("rms_after_adjustment_px") is not None and np.isfinite(p["rms_after_adjustment_px"])]
    n = sum(w for w, _ in got)
    if not got or n == 0:
        return None
    return float(np.sqrt(sum(w * r * r for w, r in got) / n))


def _pair_columns(record: "BuildRecord", report: dict, centres: Sequence[np.ndarray]):
    """The ``pairs`` layer's columns and lines (``centres``: of every registered frame, the
    reference map's included)."""
    rows = [(r, p) for r, p in zip(record.results, report["pairs"]) if r.accepted]
    lines = [np.stack([centres[r.i], centres[r.j]]) for r, _ in rows]
    cols = dict(
        frame_i=_text([p["frames"][0] for _, p in rows]),
        frame_j=_text([p["frames"][1] for _, p in rows]),
        matches=np.array([p["matches"] for _, p in rows], dtype=np.int32),
        inliers=np.array([p["inliers"] for _, p in rows], dtype=np.int32),
        rms_px=_real([p["rms_px"] for _, p in rows]),
        rms_adjusted_px=_real([p["rms_after_adjustment_px"] for _, p in rows]),
        sun_azimuth_difference_deg=_real([p["sun_azimuth_difference_deg"] for _, p in rows]),
    )
    return cols, lines


def _text(values) -> np.ndarray:
    """A string column (None = null)."""
    return np.array([None if v is None else str(v) for v in values], dtype=object)


def _real(values) -> np.ndarray:
    """A float column (None and NaN = null)."""
    return np.array([np.nan if v is None else float(v) for v in values], dtype=np.float64)
