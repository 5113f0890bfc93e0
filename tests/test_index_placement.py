"""Placement priors from the cumulative index for unprojected products: the strip mapping and its
inverse, rows in the real 903-byte layout, CDR-layout products placed only by their rows, the
one-line refusals, and (slow) a build from priors 200-500 m off that recovers the true footprints."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest
from affine import Affine
from rasterio.crs import CRS

from nacbase.errors import InputError, NacMosaicError
from nacmosaic.frames import open_frame, open_frames, same_crs, source_coords
from nacmosaic.grid import frame_to_map, mosaic_grid
from nacmosaic.index_placement import (
    IndexPlacementError,
    index_placer,
    orientation_notes,
)
from nacmosaic.index_samples import (
    footprint_row,
    placement_errors,
    rotated_map,
    write_index,
)
from nacmosaic.products.cdr_write import CdrHeader, write_cdr
from nacmosaic.products.cumindex import find_rows, read_layout
from nacmosaic.products.cumindex_rows import column_formats, format_row

FIX = Path(__file__).parent / "fixtures" / "lroc-index"
LABEL = FIX / "CUMINDEX_0066C.LBL"
CRS_SOUTH = CRS.from_string("IAU_2015:30135")
PX = 1.5
#: a frame 36 km from the pole, off the grid's central meridian (grid north != true north)
ORIGIN = (20000.0, 30000.0)


def _truth(c0: int, r0: int, w: int, h: int):
    """The true pixel -> map mapping of a frame cut at DEM column c0, row r0, turned 180 deg."""
    t = Affine(PX, 0, ORIGIN[0] + c0 * PX, 0, -PX, ORIGIN[1] - r0 * PX)
    return rotated_map(t, w, h)


def _write(tmp_path: Path, frames: list[dict]) -> Path:
    """CDRs and an index for ``frames`` (dicts: pid, image, truth, error_m, summing, rows_hw)."""
    rows = []
    for f in frames:
        h, w = f["image"].shape
        write_cdr(tmp_path / f"{f['pid']}.IMG", f["image"], CdrHeader(f["pid"], summing=f.get("summing", 1)))
        if f.get("in_index", True):
            rh, rw = f.get("rows_hw", (h, w))
            rows.append(footprint_row(f["pid"][:-1] + "E", rw, rh, f["truth"], CRS_SOUTH, (30.0, 10.0),
                                      f.get("error_m", (0.0, 0.0))))
    table, _ = write_index(tmp_path / "CUMINDEX.TAB", LABEL, rows)
    return table


def _small(tmp_path: Path, extra: dict | None = None) -> list[dict]:
    """Two 300 x 600 CDR frames side by side (100 px overlap); ``extra``: per frame index, keys
    of :func:`_write` to override."""
    rng = np.random.default_rng(0)
    out = []
    for k, c0 in enumerate((0, 200)):
        f = dict(pid=f"M80000000{k}LC", image=rng.uniform(0.02, 0.1, (600, 300)), truth=_truth(c0, 0, 300, 600))
        f.update((extra or {}).get(k, {}))
        out.append(f)
    return out


def test_rows_written_in_the_real_layout_round_trip_the_real_rows():
    layout, formats = read_layout(LABEL), column_formats(LABEL)
    data = (FIX / "CUMINDEX_head200.TAB").read_bytes()
    for k in range(0, len(data), layout.row_bytes):
        raw = data[k:k + layout.row_bytes]
        assert format_row(layout, layout.parse_row(raw), formats) == raw


def test_cdr_is_placed_by_its_row_along_the_true_footprint(tmp_path):
    frames = _small(tmp_path)
    table = _write(tmp_path, frames)
    placed = open_frames([tmp_path / "M800000000LC.IMG"], None, index_placer(table, None, None))
    f = placed[0]
    assert f.placement is not None and not f.georeferenced and same_crs(f.crs, CRS_SOUTH)
    xs, ys = np.meshgrid(np.linspace(0, 299, 5), np.linspace(0, 599, 7))
    p = np.stack([xs.ravel(), ys.ravel()], 1)
    m = frame_to_map(f, p, f.crs)
    # 0.01 deg corners at -88.8 deg: the prior is within the rounding (<= 152 m) of the truth
    err = np.linalg.norm(m - frames[0]["truth"](p), axis=1)
    assert err.max() < 160.0
    x, y = source_coords(f, m[:, 0], m[:, 1], f.crs)
    np.testing.assert_allclose(np.stack([x, y], 1), p, atol=1e-6)  # the inverse is exact
    assert 400 <= f.placement.margin_m and f.placement.error_m > 150
    # a turned (ascending -X) image: a rotation, lines north; the grid is north-up
    assert orientation_notes(f, find_rows(table, read_layout(table.with_suffix(".LBL")), ["M800000000LE"])
                             ["M800000000LE"], f.placement) == []
    grid = mosaic_grid(placed)
    assert grid.transform.e < 0


def test_strip_mapping_follows_a_long_strip_line_by_line(tmp_path):
    """A 52224-line strip: the node lattice reproduces the great-circle strip to a millimetre
    and inverts it exactly, where one homography is metres off."""
    from nacmosaic.index_placement import _strip_model, _unit
    from nacmosaic.strip_placement import StripPlacement

    # 52 km across meridians at -80 deg (a great circle off the pole bends in a polar projection)
    vec = {"UPPER_LEFT": _unit(10.0, -80.0), "UPPER_RIGHT": _unit(10.0, -80.08),
           "LOWER_LEFT": _unit(20.0, -80.0), "LOWER_RIGHT": _unit(20.0, -80.08)}
    strip = _strip_model(vec, "strip")
    from pyproj import Transformer

    from nacmosaic.index_placement import _geodetic

    to_map = Transformer.from_crs(_geodetic(CRS_SOUTH), CRS_SOUTH.to_wkt(), always_xy=True)
    w, h = 2532, 52224

    def forward(x, y):
        q = strip(y / (h - 1), x / (w - 1))
        lon = np.degrees(np.arctan2(q[..., 1], q[..., 0]))
        lat = np.degrees(np.arcsin(q[..., 2] / np.linalg.norm(q, axis=-1)))
        return to_map.transform(lon, lat)

    sp = StripPlacement.from_function(CRS_SOUTH, w, h, forward)
    rng = np.random.default_rng(1)
    p = np.stack([rng.uniform(0, w - 1, 500), rng.uniform(0, h - 1, 500)], 1)
    exact = np.stack(forward(p[:, 0], p[:, 1]), 1)
    assert np.abs(sp.pixel_to_map(p) - exact).max() < 1e-3
    x, y = sp.map_to_pixel(exact[:, 0], exact[:, 1])
    assert np.abs(np.stack([x, y], 1) - p).max() < 1e-3  # the lattice's own interpolation error
    lattice = sp.pixel_to_map(p)
    x, y = sp.map_to_pixel(lattice[:, 0], lattice[:, 1])
    assert np.abs(np.stack([x, y], 1) - p).max() < 1e-6  # the inverse of the lattice mapping is exact
    import cv2
    hom, _ = cv2.findHomography(p, exact, 0)
    assert np.abs(cv2.perspectiveTransform(p[None], hom)[0] - exact).max() > 1.0


def test_georeferenced_frames_keep_their_transform(tmp_path):
    import rasterio

    path = tmp_path / "g.tif"
    t = Affine(1.5, 0, -900, 0, -1.5, 900)
    with rasterio.open(path, "w", driver="GTiff", width=32, height=32, count=1, dtype="uint8", crs=CRS_SOUTH,
                       transform=t) as ds:
        ds.write(np.full((1, 32, 32), 50, np.uint8))
    f = open_frame(path)
    assert f.placement is None
    np.testing.assert_array_equal(frame_to_map(f, np.array([[0.0, 0.0]]), CRS_SOUTH), [[-899.25, 899.25]])


def test_index_lacking_a_frame_leaves_it_out_with_a_warning(tmp_path, caplog):
    frames = _small(tmp_path, {1: dict(in_index=False)})
    table = _write(tmp_path, frames)
    with caplog.at_level(logging.WARNING):
        kept = open_frames(sorted(tmp_path.glob("*.IMG")), None, index_placer(table, None, None))
    assert [f.name for f in kept] == ["M800000000LC.IMG"]
    msg = [r.getMessage() for r in caplog.records if "M800000001LC" in r.getMessage()]
    assert len(msg) == 1 and "not in the index" in msg[0] and "left out" in msg[0] and "\n" not in msg[0]


@pytest.mark.parametrize("case, match", [
    ("size", "says 700 x 300 .* holds 600 x 300"),
    ("corners", "corners span .* along track"),
    ("summing", "mixed cross-track summing modes"),
    ("none", "none of the frames can be placed"),
])
def test_bad_index_input_is_one_line_and_nothing_is_written(tmp_path, case, match):
    from nacmosaic.build import BuildConfig, build_mosaic

    extra = {"size": {1: dict(rows_hw=(700, 300))},
             "corners": {1: dict(truth=_stretched(_truth(200, 0, 300, 600)))},
             "summing": {1: dict(summing=2)},
             "none": {0: dict(in_index=False), 1: dict(in_index=False)}}[case]
    table = _write(tmp_path, _small(tmp_path, extra))
    out = tmp_path / "out" / "m.tif"
    with pytest.raises(NacMosaicError, match=match) as err:
        build_mosaic(sorted(tmp_path.glob("*.IMG")), out, BuildConfig(index=table, matcher="sift"))
    assert "\n" not in str(err.value)
    assert isinstance(err.value, (InputError, IndexPlacementError))
    assert not out.exists() and not out.with_name("m.report.json").exists()


def _stretched(to_map):
    """A mapping four times as long along track (corners of another product's size: beyond the
    pushbroom's along-track freedom of 50 % plus the corners' rounding)."""
    def f(p):
        q = np.asarray(p, float).copy()
        q[:, 1] = q[:, 1] * 4.0
        return to_map(q)
    return f


@pytest.mark.slow
def test_build_from_priors_200_to_500_m_off_recovers_the_true_footprints(tmp_path):
    """Three CDRs cut from one rendered DEM (turned 180 deg, as ascending NAC images), each with
    an index row 200-500 m off and rounded to 0.01 deg: the mosaic's frames agree with the truth
    to < 0.5 px relative RMS, and each moved about its relative prior error."""
    from nacmosaic.build import BuildConfig, build_mosaic
    from synth.dem import generate_dem
    from synth.render import Sun, render_ortho

    w, h, step = 320, 640, 200
    dem = generate_dem((h + 40, 2 * step + w + 40), PX, seed=5, config="nac", crs="IAU_2015:30135",
                       centre=(ORIGIN[0] + (2 * step + w + 40) * PX / 2, ORIGIN[1] - (h + 40) * PX / 2))
    t0 = dem.transform
    image = render_ortho(dem.heights, PX, Sun(30.0, 12.0), noise_std=0.005, seed=1).image.astype(float)
    errors = ((220.0, -120.0), (-150.0, 260.0), (160.0, 330.0))  # 251, 300, 366 m
    frames = []
    for k, c0 in enumerate((20, 20 + step, 20 + 2 * step)):
        crop = image[20:20 + h, c0:c0 + w][::-1, ::-1] * 4e-4
        truth = rotated_map(t0 @ Affine.translation(c0, 20), w, h)
        frames.append(dict(pid=f"M70000000{k}LC", image=crop, truth=truth, error_m=errors[k]))
    table = _write(tmp_path, frames)
    out = tmp_path / "m.tif"
    report = build_mosaic(sorted(tmp_path.glob("M*.IMG")), out, BuildConfig(index=table, matcher="sift"))
    assert all(r["status"] == "registered" for r in report["frames"])
    placed = open_frames(report["inputs"], None, index_placer(table, None, None))
    errs = placement_errors(report, placed, {f"{f['pid']}.IMG": f["truth"] for f in frames})
    for name, e in errs.items():
        assert 200 <= e["prior_m"] <= 520, (name, e)
        assert e["relative_rms_px"] < 0.5, (name, e)
    assert all(r["prior"]["source"] == "index footprint" and r["prior"]["search_margin_m"] >= 500
               for r in report["frames"])
    (tmp_path / "errors.json").write_text(json.dumps(errs))


def test_reseat_moves_index_placed_frames_by_their_pair_fit(tmp_path):
    """Before the adjustment an index-placed frame is moved by its accepted pair's fit: after it
    the pair's fit is the identity, the points agree, and the report's move counts from the prior."""
    from nacmosaic.index_reseat import moved_from_prior_m, reseat
    from nacmosaic.register import PairRegistration
    from nacmosaic.transforms import apply

    table = _write(tmp_path, _small(tmp_path))
    frames = open_frames(sorted(tmp_path.glob("*.IMG")), None, index_placer(table, None, None))
    grid = mosaic_grid(frames)
    h = np.array([[1.02, 0.01, 40.0], [-0.01, 0.99, -25.0], [0.0, 0.0, 1.0]])  # i -> j, grid pixels
    pi = np.array([[10.0, 20.0], [200.0, 50.0], [120.0, 400.0], [30.0, 300.0]])
    pj = apply(h, pi)
    r = PairRegistration(0, 1, True, "ok", h=h, points_i=pi, points_j=pj)
    moved, results, moves = reseat(frames, [r], grid)
    assert set(moves) == {1} and moved[0] is frames[0]  # the best-connected first frame is the root
    np.testing.assert_allclose(results[0].h, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(results[0].points_j, pi, atol=1e-9)
    centre = np.array([[(frames[1].width - 1) / 2, (frames[1].height - 1) / 2]])
    before, after = frame_to_map(frames[1], centre, grid.crs)[0], frame_to_map(moved[1], centre, grid.crs)[0]
    assert moved_from_prior_m(moved[1], grid, np.eye(3)) == pytest.approx(np.hypot(*(after - before)), rel=1e-9)
    assert moved_from_prior_m(moved[1], grid, np.eye(3)) > 20 * PX


def _real_nac_rows(first: int | None = None) -> list[dict]:
    layout = read_layout(LABEL)
    data = (FIX / "CUMINDEX_head200.TAB").read_bytes()[:None if first is None else first * layout.row_bytes]
    rows = [layout.parse_row(data[k:k + layout.row_bytes]) for k in range(0, len(data), layout.row_bytes)]
    return [r for r in rows if r["NAC_FRAME_ID"]]


def _placement_complaints(row: dict) -> list[str]:
    """What keeps the real index row ``row`` from placing its product cleanly: a refusal, an
    orientation note, or a placed centre farther from the row's CENTER than its rounding."""
    from pyproj import Transformer

    from nacmosaic.frames import Frame
    from nacmosaic.index_placement import MOON_RADIUS_M, default_crs, placement_from_row
    from nacmosaic.products.product import CDR, Product

    path = Path(f"{row['PRODUCT_ID']}.IMG")
    frame = Frame(path, None, Affine.identity(), row["LINE_SAMPLES"], row["IMAGE_LINES"], "int16", None, None,
                  False, Product(path, CDR, product_id=row["PRODUCT_ID"], frame_id=row["NAC_FRAME_ID"]))
    crs = default_crs([row])
    try:
        placement = placement_from_row(frame, row, crs)
    except NacMosaicError as e:
        return [f"refused: {e}"]
    out = list(orientation_notes(frame, row, placement))
    centre = placement.pixel_to_map(np.array([[(frame.width - 1) / 2, (frame.height - 1) / 2]]))[0]
    to_map = Transformer.from_crs(CRS.from_string("+proj=longlat +R=1737400 +no_defs").to_wkt(), crs.to_wkt(),
                                  always_xy=True)
    expected = np.array(to_map.transform(row["CENTER_LONGITUDE"], row["CENTER_LATITUDE"]))
    off = float(np.hypot(*(centre - expected)))
    if off >= math.radians(0.015) * MOON_RADIUS_M:
        out.append(f"centre {off:.0f} m from the row's CENTER")
    return out


def test_the_real_nac_rows_place_their_products_without_complaint():
    """Every NAC row among the first 12 rows of the real fixture (-X, ascending; 5120- and
    52224-line products) passes the size check and the orientation checks, and its placed centre
    is the row's CENTER within the coordinates' rounding."""
    rows = _real_nac_rows(first=12)
    assert len(rows) == 10
    for row in rows:
        assert _placement_complaints(row) == [], row["PRODUCT_ID"]


def test_all_200_real_rows_place_their_nac_products_without_complaint():
    """All 184 NAC rows of the 200 real ones: 5,000- to 104,448-line products, near and far side,
    near the south pole (a row whose RESOLUTION is the mean of 0.86-1.67 m), each placed with its
    middle line at the row's CENTER on strips over 20 km."""
    rows = _real_nac_rows()
    assert len(rows) == 184
    complaints = {r["PRODUCT_ID"]: c for r in rows if (c := _placement_complaints(r))}
    assert complaints == {}
