"""Cumulative-index rows and unprojected CDR-layout products for frames whose true footprint is
known: the samples' ``CUMINDEX.TAB`` and ``cdr/`` (``python -m nacmosaic.index_samples samples``)
and the index-placement tests.

A row's corners are the true map positions of the image's corner pixel centres, shifted by a
chosen prior error (metres, east/north in the map) and rounded to the index's 0.01 deg, as
planetocentric latitude / longitude 0-360 east; its sun columns are the image-axis angles of the
LROC label (clockwise from the image's right edge to north and to the sun). A CDR variant of a
map-projected sample frame is its pixels turned 180 deg (lines running north, samples west: the
look of an ascending ``-X`` NAC image near the south pole) and stored as scaled I/F.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import re
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
from affine import Affine
from rasterio.crs import CRS

from nacbase.atomic import atomic_output
from nacbase.geo import pixel_centre_to_map
from nacbase.rasters import open_raster
from nacmosaic.products.cdr_write import CdrHeader, write_cdr
from nacmosaic.products.cumindex import read_layout
from nacmosaic.products.cumindex_rows import column_formats, write_rows

#: index coordinates are F6.2 degrees
CORNER_DECIMALS = 2
#: I/F per DN of the 8-bit sample renders (a low-sun polar scene peaks near I/F 0.1)
IOF_PER_DN = 4e-4
#: the sample frames turned into CDRs (a row of three, neighbours 36 deg apart in sun azimuth)
CDR_FRAMES = ("A", "B", "C")
#: prior errors of the CDR samples' rows (metres east, north): 200-500 m, the issue's range
CDR_PRIOR_ERRORS_M = ((-180.0, 260.0), (310.0, -120.0), (-90.0, -410.0))
#: the lines of each sample frame kept in its CDR variant (half the frame: the repository ships them)
CDR_LINES = (400, 1200)
#: product ids: the GeoTIFF samples by their file stems, the CDRs by LROC-like ids
CDR_ID = "M90000000{k}{side}C"

PixelMap = Callable[[np.ndarray], np.ndarray]  # frame pixel-centre points (N, 2) -> map metres (N, 2)


def footprint_row(product_id: str, width: int, height: int, to_map: PixelMap, crs: CRS,
                  sun_grid: tuple[float, float], prior_error_m: tuple[float, float] = (0.0, 0.0),
                  resolution: float | None = None, frame_id: str = "LEFT", summing: int = 1,
                  node: str = "A", flight: str = "-X", emission: float = 0.5) -> dict:
    """The index row of a ``width`` x ``height`` image whose true pixel -> map mapping (``crs``)
    is ``to_map``; ``sun_grid``: (azimuth clockwise from grid north, elevation) degrees."""
    from pyproj import CRS as PCRS
    from pyproj import Transformer

    pcrs = PCRS.from_wkt(crs.to_wkt())
    to_ll = Transformer.from_crs(pcrs, pcrs.geodetic_crs, always_xy=True)
    pix = {"UPPER_LEFT": (0, 0), "UPPER_RIGHT": (width - 1, 0), "LOWER_LEFT": (0, height - 1),
           "LOWER_RIGHT": (width - 1, height - 1), "CENTER": ((width - 1) / 2, (height - 1) / 2)}
    pts = to_map(np.array(list(pix.values()), float))
    row: dict = {}
    for (name, _), (mx, my) in zip(pix.items(), pts):
        lon, lat = to_ll.transform(mx + prior_error_m[0], my + prior_error_m[1])
        row[f"{name}_LATITUDE"] = round(float(lat), CORNER_DECIMALS)
        row[f"{name}_LONGITUDE"] = round(float(lon) % 360.0, CORNER_DECIMALS) % 360.0
    centre, right = pts[4], to_map(np.array([[width - 0.5, (height - 1) / 2]]))[0]
    right_az = math.degrees(math.atan2(right[0] - centre[0], right[1] - centre[1]))
    clon, clat = to_ll.transform(*centre)
    north_az = _grid_north_azimuth(pcrs, clon, clat)
    if resolution is None:
        resolution = float(np.hypot(*(to_map(np.array([[1.0, 0.0]])) - to_map(np.array([[0.0, 0.0]])))[0]))
    row.update(PRODUCT_ID=product_id, VOLUME_ID="NACMOSAIC_S", INSTRUMENT_HOST_ID="LRO", INSTRUMENT_ID="LROC",
               TARGET_NAME="MOON", FILE_SPECIFICATION_NAME=f"SAMPLES/{product_id}.IMG", NAC_FRAME_ID=frame_id,
               IMAGE_LINES=height, LINE_SAMPLES=width, RESOLUTION=round(resolution, 3),
               CROSSTRACK_SUMMING=summing, INCIDENCE_ANGLE=round(90.0 - sun_grid[1], 2),
               EMISSION_ANGLE=emission, PHASE_ANGLE=round(90.0 - sun_grid[1] + emission, 2),
               NORTH_AZIMUTH=round((north_az - right_az) % 360.0, 2),
               SUB_SOLAR_AZIMUTH=round((sun_grid[0] - right_az) % 360.0, 2),
               ORBIT_NODE=node, LRO_FLIGHT_DIRECTION=flight)
    return row


def write_index(table: str | Path, template_label: str | Path, rows: Sequence[Mapping]) -> tuple[Path, Path]:
    """Write ``rows`` as ``table`` in the real 903-byte layout, with its label beside it
    (``template_label``'s text, ROWS/FILE_RECORDS/MD5_CHECKSUM set for this table)."""
    table = Path(table)
    layout, formats = read_layout(template_label), column_formats(template_label)
    write_rows(table, layout, formats, rows)
    text = Path(template_label).read_bytes().decode("ascii")
    md5 = hashlib.md5(table.read_bytes()).hexdigest()
    text = re.sub(r"(FILE_RECORDS\s*=\s*)\d+", lambda m: m.group(1) + str(len(rows)), text)
    text = re.sub(r"(\n\s*ROWS\s*=\s*)\d+", lambda m: m.group(1) + str(len(rows)), text)
    text = re.sub(r'(MD5_CHECKSUM\s*=\s*)"[0-9a-f]*"', lambda m: f'{m.group(1)}"{md5}"', text)
    text = re.sub(r'(\^INDEX_TABLE\s*=\s*)"[^"]*"', lambda m: f'{m.group(1)}"{table.name}"', text)
    label = table.with_suffix(".LBL")
    with atomic_output(label) as tmp:
        Path(tmp).write_bytes(text.encode("ascii"))
    return table, label


def _grid_north_azimuth(pcrs, lon: float, lat: float) -> float:
    """Grid azimuth (clockwise from map +y) of true north at (lon, lat)."""
    from nacmosaic.sun import grid_convergence_deg

    return grid_convergence_deg(CRS.from_wkt(pcrs.to_wkt()), lon, lat)


def rotated_map(transform: Affine, width: int, height: int) -> PixelMap:
    """The pixel -> map mapping of an image turned 180 deg from one georeferenced by
    ``transform`` (pixel (x, y) of the turned image is (W-1-x, H-1-y) of the original)."""
    def to_map(pts: np.ndarray) -> np.ndarray:
        p = np.asarray(pts, float)
        return pixel_centre_to_map(transform, np.stack([width - 1 - p[:, 0], height - 1 - p[:, 1]], 1))
    return to_map


def placement_errors(report: Mapping, frames: Sequence, truths: Mapping[str, PixelMap], n: int = 7) -> dict[str, dict]:
    """How far each frame of a build ``report`` lies from the truth (``truths``: frame file name
    -> true pixel -> map mapping; ``frames``: the build's input :class:`~nacmosaic.frames.Frame`
    objects, placed as the build placed them), on an ``n`` x ``n`` lattice of pixel centres per
    frame:

    - ``prior_m``: mean distance (m) of the input placement from the truth;
    - ``relative_rms_px``: RMS distance (frame pixels) of the final placement (input placement,
      then the report's correction) from the truth, after the one homography best mapping the
      truth onto the final positions of all frames together is removed: the anchor's own prior
      error (shift, scale, rotation, and the tilt a footprint from four rounded corners has),
      which no relative registration can see, is taken out, nothing per frame.
    """
    import cv2

    from nacmosaic.grid import frame_to_map
    from nacmosaic.transforms import apply

    g = report["grid"]
    working = Affine(*g["transform"]) @ Affine.translation(-g["offset_in_working_grid"][0],
                                                          -g["offset_in_working_grid"][1])
    by_name = {f.name: f for f in frames}
    names, true, final = [], [], []
    for r in report["frames"]:
        f = by_name.get(r["name"])
        if f is None or r["name"] not in truths or r.get("correction_grid_px") is None:
            continue
        xs, ys = np.meshgrid(np.linspace(0, f.width - 1, n), np.linspace(0, f.height - 1, n))
        p = np.stack([xs.ravel(), ys.ravel()], 1)
        prior = frame_to_map(f, p, f.crs)
        grid_px = np.stack(_map_to_px(working, prior), 1)
        seat = (r.get("prior") or {}).get("reseat_grid_px")
        total = np.asarray(r["correction_grid_px"], float) @ (np.eye(3) if seat is None else np.asarray(seat))
        moved = apply(total, grid_px)
        names.append((r, f, prior))
        true.append(truths[r["name"]](p))
        final.append(pixel_centre_to_map(working, moved))
    t_all, f_all = np.concatenate(true), np.concatenate(final)
    centre = t_all.mean(axis=0)
    hom, _ = cv2.findHomography(t_all - centre, f_all - centre, 0)
    out = {}
    for (r, f, prior), t, fin in zip(names, true, final):
        fitted = cv2.perspectiveTransform((t - centre)[None], hom)[0] + centre
        d = np.linalg.norm(fin - fitted, axis=1)
        out[r["name"]] = dict(prior_m=float(np.linalg.norm(prior - t, axis=1).mean()),
                              relative_rms_px=float(np.sqrt(np.mean(d ** 2)) / f.pixel_size),
                              moved_m=(r.get("prior") or {}).get("moved_m", (r.get("shift_m") or {}).get("total")))
    return out


def _map_to_px(transform: Affine, m: np.ndarray):
    inv = ~transform
    x = inv.a * m[:, 0] + inv.b * m[:, 1] + inv.c - 0.5
    y = inv.d * m[:, 0] + inv.e * m[:, 1] + inv.f - 0.5
    return x, y


def build_frames(report: Mapping) -> list:
    """The frames of a build report, opened and placed as ``build`` does (with its ``--index``)."""
    from nacmosaic.frames import open_frames
    from nacmosaic.index_placement import index_placer

    index = report.get("index")
    crs = CRS.from_wkt(report["crs"]) if report.get("crs") else None
    place = index_placer(index["table"], index.get("label"), crs) if index else None
    return open_frames(report["inputs"], None, place)


def sample_truths(samples: Path) -> dict[str, PixelMap]:
    """The true pixel -> map mapping of every sample frame and CDR variant, by file name."""
    truth = json.loads((samples / "truth.json").read_text())
    out: dict[str, PixelMap] = {}
    for rec in truth["frames"]:
        t = Affine(*rec["true_transform"])
        w = truth["config"]["frame_width"]
        out[rec["file"]] = lambda p, t=t: pixel_centre_to_map(t, np.asarray(p, float))
        if rec["name"] in CDR_FRAMES:
            pid = CDR_ID.format(k=CDR_FRAMES.index(rec["name"]) + 1, side="L")
            out[f"{pid}.IMG"] = _cdr_truth(t, w)
    return out


def _cdr_truth(true_t: Affine, width: int) -> PixelMap:
    """The true mapping of a CDR variant: lines ``CDR_LINES`` of the frame, turned 180 deg."""
    return rotated_map(true_t @ Affine.translation(0, CDR_LINES[0]), width, CDR_LINES[1] - CDR_LINES[0])


def make_samples(samples: Path, template_label: Path) -> dict:
    """Write ``samples/CUMINDEX.TAB`` (+ ``.LBL``) and ``samples/cdr/`` from ``samples/truth.json``
    and the sample frames. Returns what was written, with each CDR's prior error."""
    truth = json.loads((samples / "truth.json").read_text())
    crs = CRS.from_string(truth["config"]["crs"])
    rows, cdrs = [], []
    for rec in truth["frames"]:
        path = samples / "frames" / rec["file"]
        with open_raster(path) as ds:
            w, h = ds.width, ds.height
        true_t = Affine(*rec["true_transform"])
        sun = (rec["sun"]["azimuth_deg"], rec["sun"]["elevation_deg"])
        to_map = lambda p, t=true_t: pixel_centre_to_map(t, np.asarray(p, float))
        rows.append(footprint_row(path.stem.upper(), w, h, to_map, crs, sun))
        if rec["name"] in CDR_FRAMES:
            k = CDR_FRAMES.index(rec["name"]) + 1
            err = CDR_PRIOR_ERRORS_M[k - 1]
            pid = CDR_ID.format(k=k, side="L")
            with open_raster(path) as ds:
                dn = ds.read(1).astype(np.float64)[CDR_LINES[0]:CDR_LINES[1]]
            out = samples / "cdr" / f"{pid}.IMG"
            write_cdr(out, dn[::-1, ::-1] * IOF_PER_DN, CdrHeader(pid))
            rows.append(footprint_row(pid[:-1] + "E", w, dn.shape[0], _cdr_truth(true_t, w), crs, sun, err))
            cdrs.append(dict(file=str(out.relative_to(samples)), product_id=pid, frame=rec["file"],
                             prior_error_m=list(err), prior_error_total_m=round(math.hypot(*err), 1)))
    table, label = write_index(samples / "CUMINDEX.TAB", template_label, rows)
    return dict(index=str(table), label=str(label), rows=len(rows), cdr=cdrs)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Write the samples' cumulative-index rows and CDR variants.")
    parser.add_argument("samples", nargs="?", default="samples", help="the samples folder (truth.json, frames/)")
    parser.add_argument("--label", default="tests/fixtures/lroc-index/CUMINDEX_0066C.LBL",
                        help="a real CUMINDEX.LBL whose column layout the rows follow")
    parser.add_argument("--check", metavar="REPORT", help="instead: compare a build's report.json with the truth")
    args = parser.parse_args(argv)
    if args.check:
        report = json.loads(Path(args.check).read_text())
        errors = placement_errors(report, build_frames(report), sample_truths(Path(args.samples)))
        for name, e in errors.items():
            moved = "-" if e["moved_m"] is None else f"{e['moved_m']:.1f} m"
            print(f"{name}: prior off {e['prior_m']:.1f} m, moved {moved}, relative RMS {e['relative_rms_px']:.3f} px")
        return
    print(json.dumps(make_samples(Path(args.samples), Path(args.label)), indent=2))


if __name__ == "__main__":
    main()
