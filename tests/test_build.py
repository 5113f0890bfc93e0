"""End to end: ``nacmosaic build`` on small rendered NAC-like frames (synth.nac_samples at a smaller
size), checked against the truth the frames were rendered with, plus bad-input handling.

The test scene steps the sun azimuth 10 deg between neighbours (SIFT's comfort zone); the
committed samples spread it over 180 deg for the learned matcher.
"""

from __future__ import annotations

import csv
import json
import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pyproj
import pytest
import rasterio
from affine import Affine
from typer.testing import CliRunner

from nacmosaic.cli import app
from synth.nac_samples import NacSampleConfig, dem_from_truth, render_nac_samples
from rasterkit import copy_without_georeferencing

SUNS = ((0.0, 5.0), (10.0, 6.0), (20.0, 5.5), (50.0, 6.0), (40.0, 5.0), (30.0, 4.5))
SCENE = NacSampleConfig(frame_width=320, frame_height=480, overlap_x=0.5, suns=SUNS, seed=3)
LUNAR = "IAU_2015:30135"
runner = CliRunner()


def _invoke(args):
    result = runner.invoke(app, [str(a) for a in args])
    return result


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    truth = render_nac_samples(root / "frames", root / "truth.json", SCENE)
    return root, truth


@pytest.fixture(scope="module")
def built(scene):
    root, truth = scene
    frames = sorted((root / "frames").glob("*.tif"))
    out = root / "mosaic.tif"
    result = _invoke(["build", *frames, "-o", out, "--matcher", "sift", "--crs", LUNAR,
                      "--matches-dir", root / "matches"])
    assert result.exit_code == 0, result.output
    report = json.loads((root / "mosaic.report.json").read_text())
    return root, truth, out, report


def _truth_offset(truth, report):
    """The mosaic is tied to its anchor frame, whose own georeferencing error it inherits: the
    map offset (metres) between where the anchor puts a point and where the point truly is."""
    anchor = report["anchors"][0]
    rec = next(f for f in truth["frames"] if f["file"] == anchor)
    written, true = Affine(*rec["written_transform"]), Affine(*rec["true_transform"])
    return np.subtract(written @ (0, 0), true @ (0, 0))


def test_recovered_transforms_match_truth(built):
    root, truth, out, report = built
    offset = _truth_offset(truth, report)
    by_name = {f["name"]: f for f in report["frames"]}
    xs, ys = np.meshgrid(np.linspace(0, SCENE.frame_width, 9), np.linspace(0, SCENE.frame_height, 9))
    pts = np.stack([xs.ravel(), ys.ravel()], 1)
    for rec in truth["frames"]:
        row = by_name[rec["file"]]
        assert row["status"] == "registered", (rec["file"], report["pairs"])
        assert row["affine_fit_max_error_px"] < 0.05
        final, true = Affine(*row["transform"]), Affine(*rec["true_transform"])
        got = np.array([final @ tuple(p) for p in pts])
        want = np.array([true @ tuple(p) for p in pts]) + offset
        rms_px = float(np.sqrt(np.mean(np.sum((got - want) ** 2, axis=1)))) / SCENE.pixel_size
        assert rms_px < 0.5, f"{rec['file']}: RMS {rms_px:.2f} px from the truth"
    # The input errors were 5-50 px, so the build really moved the frames.
    assert max(f["shift_px"]["total"] for f in report["frames"]) > 5


def test_mosaic_pixels_line_up_with_a_render(built):
    from skimage.registration import phase_cross_correlation
    from synth.render import Sun, render_ortho

    root, truth, out, report = built
    offset = _truth_offset(truth, report)
    dem = dem_from_truth(truth)
    with rasterio.open(out) as ds:
        mosaic = ds.read(1).astype(np.float32)
        valid = ds.read_masks(1) > 0
        mt = ds.transform
    inv_dem = ~dem.transform
    rows, cols = np.mgrid[0:mosaic.shape[0], 0:mosaic.shape[1]].astype(np.float64)
    # A mosaic pixel at map m shows the ground point truly at m - offset.
    mx = mt.a * (cols + 0.5) + mt.c - offset[0]
    my = mt.e * (rows + 0.5) + mt.f - offset[1]
    dx = (inv_dem.a * mx + inv_dem.c - 0.5).astype(np.float32)
    dy = (inv_dem.e * my + inv_dem.f - 0.5).astype(np.float32)
    by_name = {f["name"]: f for f in report["frames"]}
    checked = 0
    for rec in truth["frames"]:
        sun = Sun(**rec["sun"])
        ref = render_ortho(dem.heights, dem.pixel_size, sun).image.astype(np.float32)
        ref_on_mosaic = cv2.remap(ref, dx, dy, cv2.INTER_LINEAR)
        # A window at the frame's (corrected) centre, where the frame itself is composited.
        final = Affine(*by_name[rec["file"]]["transform"])
        cx, cy = final @ (SCENE.frame_width / 2, SCENE.frame_height / 2)
        c, r = ~mt @ (cx, cy)
        c, r = int(c), int(r)
        win = (slice(r - 64, r + 64), slice(c - 64, c + 64))
        assert valid[win].all()
        shift, _, _ = phase_cross_correlation(ref_on_mosaic[win], mosaic[win], upsample_factor=20)
        assert np.hypot(*shift) < 0.5, f"{rec['file']}: mosaic off the render by {shift} px"
        checked += 1
    assert checked == 6


def test_output_is_a_lunar_cog(built):
    root, truth, out, report = built
    with rasterio.open(out) as ds:
        assert ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG"
        assert ds.profile["tiled"] and ds.block_shapes[0] == (512, 512)
        assert ds.overviews(1), "internal overviews missing"
        assert ds.nodata is not None
        assert ds.dtypes[0] == "uint8"
        wkt = ds.crs.to_wkt()
        data = ds.read(1)
        valid = ds.read_masks(1) > 0
    assert _same_definition(pyproj.CRS.from_wkt(wkt), pyproj.CRS(LUNAR))
    assert not _same_definition(pyproj.CRS.from_wkt(wkt), pyproj.CRS("IAU_2015:30130"))  # north polar
    # nodata outside the frames, data inside, and no valid pixel equal to nodata.
    assert 0.5 < valid.mean() < 1.0
    assert not np.any(data[valid] == 0)
    assert (root / "mosaic.preview.png").stat().st_size > 1000


def _same_definition(a: pyproj.CRS, b: pyproj.CRS) -> bool:
    """Same body and projection: equal ellipsoids and identical coordinates for sample points
    (a GeoTIFF stores no IAU code and may spell the projection as an equivalent variant)."""
    ea, eb = a.ellipsoid, b.ellipsoid
    if not (np.isclose(ea.semi_major_metre, eb.semi_major_metre) and np.isclose(ea.inverse_flattening, eb.inverse_flattening)):
        return False
    geo = b.geodetic_crs
    lon, lat = np.meshgrid(np.linspace(-180, 170, 8), np.linspace(-89.9, -80, 5))
    pa = pyproj.Transformer.from_crs(geo, a, always_xy=True).transform(lon.ravel(), lat.ravel())
    pb = pyproj.Transformer.from_crs(geo, b, always_xy=True).transform(lon.ravel(), lat.ravel())
    return bool(np.allclose(pa, pb, atol=1e-3))


def test_report_records_pairs_and_suns(built):
    root, truth, out, report = built
    assert report["matcher"] == "sift" and report["model"] == "homography"
    accepted = [p for p in report["pairs"] if p["accepted"]]
    assert len(accepted) >= 5  # a spanning tree of six frames
    for p in accepted:
        assert p["inliers"] >= 25 and p["rms_px"] < 1.0
        assert p["sun_azimuth_difference_deg"] is not None
    ab = next(p for p in report["pairs"] if p["frames"] == ["nac_A.tif", "nac_B.tif"])
    assert ab["sun_azimuth_difference_deg"] == pytest.approx(10.0)
    for f in report["frames"]:
        assert f["sun"]["source"] == "label"
        assert set(f["shift_m"]) == {"east", "north", "total"}
    pictures = list((root / "matches").glob("*.png"))
    assert len(pictures) >= len(accepted)
    assert len(report["groups"]) == 1


def test_rebuild_reuses_cached_pairs(built):
    root, truth, out, report = built
    cache = sorted((root / "mosaic.tif.work" / "pairs").glob("*.npz"))
    assert len(cache) == len(report["pairs"])
    stamps = [p.stat().st_mtime_ns for p in cache]
    frames = sorted((root / "frames").glob("*.tif"))
    again = root / "again"
    again.mkdir()
    shutil.copytree(root / "mosaic.tif.work", again / "mosaic.tif.work")
    result = _invoke(["build", *frames, "-o", again / "mosaic.tif", "--matcher", "sift", "--crs", LUNAR])
    assert result.exit_code == 0, result.output
    rep2 = json.loads((again / "mosaic.report.json").read_text())
    assert [p["inliers"] for p in rep2["pairs"]] == [p["inliers"] for p in report["pairs"]]
    # Same keys, files untouched: the pairs were read back, not registered again.
    assert [p.stat().st_mtime_ns for p in sorted((again / "mosaic.tif.work" / "pairs").glob("*.npz"))] == stamps


@pytest.mark.slow
def test_reference_map_ties_the_mosaic_to_the_truth(scene, tmp_path):
    """With a correctly georeferenced basemap (a render of the DEM) as --reference, frames land on
    their true positions in absolute terms, not just relative to an anchor."""
    from synth.render import Sun, render_ortho

    root, truth = scene
    dem = dem_from_truth(truth)
    ref = tmp_path / "basemap.tif"
    with rasterio.open(ref, "w", driver="GTiff", width=dem.shape[1], height=dem.shape[0], count=1, dtype="uint8",
                       crs=dem.crs, transform=dem.transform) as ds:
        ds.write(render_ortho(dem.heights, dem.pixel_size, Sun(10.0, 6.0)).image, 1)
    out = tmp_path / "m.tif"
    result = _invoke(["build", *_three(scene), "-o", out, "--matcher", "sift", "--reference", ref, "--model", "affine"])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "m.report.json").read_text())
    assert report["reference"] == str(ref) and report["anchors"] == ["basemap.tif"]
    xs, ys = np.meshgrid(np.linspace(0, SCENE.frame_width, 5), np.linspace(0, SCENE.frame_height, 5))
    for row in report["frames"]:
        rec = next(f for f in truth["frames"] if f["file"] == row["name"])
        final, true = Affine(*row["transform"]), Affine(*rec["true_transform"])
        d = np.array([np.subtract(final @ p, true @ p) for p in zip(xs.ravel(), ys.ravel())]) / SCENE.pixel_size
        rms = float(np.sqrt(np.mean(np.sum(d ** 2, axis=1))))
        assert rms < 0.5, f"{row['name']}: {rms:.2f} px from the truth"
        # It moved by its known error: shift = -error (pixels, x right / y down).
        assert [row["shift_px"]["x"], row["shift_px"]["y"]] == pytest.approx([-e for e in rec["error_px"]], abs=0.5)


def test_tone_gain_compensates_a_darker_frame(scene, tmp_path):
    a, b = _three(scene)[:2]
    dark = tmp_path / "dark_B.tif"
    with rasterio.open(b) as ds:
        profile, data = ds.profile, ds.read(1)
        tags = ds.tags()
    with rasterio.open(dark, "w", **profile) as ds:
        ds.write((data // 2).astype(np.uint8), 1)
        ds.update_tags(**tags)
    out = tmp_path / "m.tif"
    result = _invoke(["build", a, dark, "-o", out, "--matcher", "sift", "--tone", "gain", "--anchor", a.name,
                      "--blend", "none"])
    assert result.exit_code == 0, result.output
    gains = {f["name"]: f["gain"] for f in json.loads((tmp_path / "m.report.json").read_text())["frames"]}
    assert gains[a.name] == pytest.approx(1.0)
    assert 1.5 < gains["dark_B.tif"] < 2.8


# ---------------------------------------------------------------------------------------------
# Other input formats: ISIS3 cubes and PDS3 images, written here, build the same mosaic.


def _three(scene):
    root, truth = scene
    return [root / "frames" / f"nac_{n}.tif" for n in ("A", "B", "C")]


def _write_isis(src: Path, dst: Path, scale: float) -> None:
    with rasterio.open(src) as ds:
        data = ds.read(1).astype(np.float32) * np.float32(scale)  # I/F-like float32
        profile = dict(driver="ISIS3", width=ds.width, height=ds.height, count=1, dtype="float32",
                       crs=ds.crs, transform=ds.transform)
    with rasterio.open(dst, "w", **profile) as out:
        out.write(data, 1)


def _write_pds3(src: Path, dst_img: Path, sun: dict) -> None:
    """A detached-label PDS3 image (16-bit, MSB) with a polar-stereographic map projection and sun
    keywords; GDAL reads PDS3 but cannot write it, so the label is written by hand."""
    with rasterio.open(src) as ds:
        data = ds.read(1).astype(np.uint16) * 200 + 50  # no zeros: PDS 16-bit NULL is 0
        t = ds.transform
    data.astype(">u2").tofile(dst_img)
    h, w = data.shape
    scale = t.a
    label = f"""PDS_VERSION_ID = PDS3
RECORD_TYPE = FIXED_LENGTH
RECORD_BYTES = {2 * w}
FILE_RECORDS = {h}
^IMAGE = "{dst_img.name}"
INCIDENCE_ANGLE = {90.0 - sun['elevation_deg']:.4f} <DEG>
SUB_SOLAR_AZIMUTH = {(sun['azimuth_deg'] - 90.0) % 360.0:.4f} <DEG>
OBJECT = IMAGE
  LINES = {h}
  LINE_SAMPLES = {w}
  SAMPLE_TYPE = MSB_UNSIGNED_INTEGER
  SAMPLE_BITS = 16
  BANDS = 1
END_OBJECT = IMAGE
OBJECT = IMAGE_MAP_PROJECTION
  MAP_PROJECTION_TYPE = "POLAR STEREOGRAPHIC"
  A_AXIS_RADIUS = 1737.4 <KM>
  B_AXIS_RADIUS = 1737.4 <KM>
  C_AXIS_RADIUS = 1737.4 <KM>
  CENTER_LATITUDE = -90.0 <DEG>
  CENTER_LONGITUDE = 0.0 <DEG>
  MAP_SCALE = {scale} <METERS/PIXEL>
  SAMPLE_PROJECTION_OFFSET = {-t.c / scale - 0.5}
  LINE_PROJECTION_OFFSET = {t.f / scale - 0.5}
END_OBJECT = IMAGE_MAP_PROJECTION
END
"""
    dst_img.with_suffix(".lbl").write_text(label)


@pytest.fixture(scope="module")
def tif_three(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("tif3") / "m.tif"
    result = _invoke(["build", *_three(scene), "-o", out, "--matcher", "sift", "--crs", LUNAR, "--anchor", "nac_B.tif"])
    assert result.exit_code == 0, result.output
    with rasterio.open(out) as ds:
        return ds.read(1).astype(np.float64), ds.read_masks(1) > 0, ds.transform, ds.shape


def test_isis3_cubes_build_the_same_mosaic(scene, tif_three, tmp_path):
    root, truth = scene
    cubes, rows = [], []
    for src in _three(scene):
        dst = tmp_path / (src.stem + ".cub")
        _write_isis(src, dst, 0.001)
        cubes.append(dst)
        rec = next(f for f in truth["frames"] if f["file"] == src.name)
        rows.append([dst.name, rec["sun"]["azimuth_deg"], rec["sun"]["elevation_deg"]])
    sun_csv = tmp_path / "sun.csv"
    with open(sun_csv, "w", newline="") as fh:
        csv.writer(fh).writerows([["file", "azimuth_deg", "elevation_deg"], *rows])
    out = tmp_path / "m.tif"
    result = _invoke(["build", *cubes, "-o", out, "--matcher", "sift", "--crs", LUNAR, "--anchor", "nac_B.cub",
                      "--sun", sun_csv])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "m.report.json").read_text())
    assert all(f["sun"]["source"] == "sidecar" for f in report["frames"])
    _assert_same_mosaic(out, tif_three, 1 / 0.001, 0.0)


def test_pds3_images_build_the_same_mosaic(scene, tif_three, tmp_path):
    root, truth = scene
    labels = []
    for src in _three(scene):
        rec = next(f for f in truth["frames"] if f["file"] == src.name)
        img = tmp_path / (src.stem + ".img")
        _write_pds3(src, img, rec["sun"])
        labels.append(img.with_suffix(".lbl"))
    out = tmp_path / "m.tif"
    result = _invoke(["build", *labels, "-o", out, "--matcher", "sift", "--crs", LUNAR, "--anchor", "nac_B.lbl"])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "m.report.json").read_text())
    suns = {f["name"]: f["sun"] for f in report["frames"]}
    assert suns["nac_B.lbl"]["source"] == "label"
    assert suns["nac_B.lbl"]["azimuth_deg"] == pytest.approx(10.0)
    assert suns["nac_B.lbl"]["elevation_deg"] == pytest.approx(6.0)
    _assert_same_mosaic(out, tif_three, 1 / 200, -50 / 200)


def _assert_same_mosaic(path: Path, reference, scale: float, offset: float) -> None:
    ref, ref_valid, ref_t, ref_shape = reference
    with rasterio.open(path) as ds:
        assert ds.shape == ref_shape
        assert ds.transform.almost_equals(ref_t, precision=1e-6)
        data = ds.read(1).astype(np.float64) * scale + offset
        valid = ds.read_masks(1) > 0
    both = valid & ref_valid
    assert both.sum() > 0.95 * ref_valid.sum()
    assert np.median(np.abs(data[both] - ref[both])) <= 1.0
    assert np.mean(np.abs(data[both] - ref[both]) <= 2.0) > 0.98


# ---------------------------------------------------------------------------------------------
# Bad input: one-line errors, nothing written.


def _one_line_error(result, *needles):
    """A non-zero exit whose last output line is the only error line (log lines may precede it)."""
    assert result.exit_code != 0
    lines = result.output.strip().splitlines()
    errors = [line for line in lines if line.startswith("Error")]
    assert len(errors) == 1 and lines[-1] == errors[0], (result.output, repr(result.exception), result.stderr)
    for n in needles:
        assert n in errors[0], errors[0]


def _nothing_written(out: Path) -> None:
    assert not out.exists()
    assert not out.with_name(out.stem + ".report.json").exists()
    assert not [p for p in out.parent.glob(".*") if p.is_file()], "temporary files left behind"


def test_non_raster_input_is_a_one_line_error(scene, tmp_path):
    bad = tmp_path / "notes.tif"
    bad.write_text("this is not a raster\n")
    out = tmp_path / "m.tif"
    result = _invoke(["build", *_three(scene), bad, "-o", out])
    _one_line_error(result, "notes.tif")
    _nothing_written(out)


def test_output_equal_to_an_input_is_refused(scene, tmp_path):
    frames = [shutil.copy(p, tmp_path / p.name) for p in _three(scene)]
    before = Path(frames[0]).read_bytes()
    result = _invoke(["build", *frames, "-o", frames[0]])
    _one_line_error(result, "input")
    assert Path(frames[0]).read_bytes() == before


def test_existing_output_needs_overwrite(scene, tmp_path):
    out = tmp_path / "m.tif"
    out.write_bytes(b"old")
    result = _invoke(["build", *_three(scene), "-o", out])
    _one_line_error(result, "--overwrite")
    assert out.read_bytes() == b"old"


def test_all_shadow_frame_is_a_one_line_error(scene, tmp_path):
    a = _three(scene)[0]
    dark = tmp_path / "dark.tif"
    with rasterio.open(a) as ds:
        profile = ds.profile
        noise = np.random.default_rng(0).integers(0, 2, (ds.height, ds.width)).astype(np.uint8)
    with rasterio.open(dark, "w", **profile) as ds:
        ds.write(noise, 1)
    out = tmp_path / "m.tif"
    result = _invoke(["build", *_three(scene), dark, "-o", out, "--matcher", "sift"])
    _one_line_error(result, "dark.tif", "shadow")
    _nothing_written(out)


def _far_copy(src: Path, dst: Path) -> Path:
    with rasterio.open(src) as ds:
        profile, data = ds.profile, ds.read(1)
    profile["transform"] = profile["transform"] @ Affine.translation(20000, 0)  # 30 km east
    with rasterio.open(dst, "w", **profile) as out:
        out.write(data, 1)
    return dst


def test_frame_overlapping_nothing_errors_with_require_connected(scene, tmp_path):
    far = _far_copy(_three(scene)[2], tmp_path / "far.tif")
    out = tmp_path / "m.tif"
    result = _invoke(["build", *_three(scene)[:2], far, "-o", out, "--matcher", "sift", "--require-connected"])
    _one_line_error(result, "far.tif", "overlaps no other frame")
    _nothing_written(out)


def test_frame_overlapping_nothing_is_excluded_with_a_warning(scene, tmp_path):
    far = _far_copy(_three(scene)[2], tmp_path / "far.tif")
    out = tmp_path / "m.tif"
    result = _invoke(["build", *_three(scene)[:2], far, "-o", out, "--matcher", "sift", "--blend", "feather"])
    assert result.exit_code == 3, result.output  # the mosaic is written, without every frame in it
    assert result.stderr.strip().splitlines()[-1].endswith("not registered: far.tif (exit 3)")
    assert "far.tif: overlaps no other frame" in " ".join(result.output.split())
    report = json.loads((tmp_path / "m.report.json").read_text())
    assert report["excluded"] == ["far.tif"]
    assert next(f for f in report["frames"] if f["name"] == "far.tif")["status"] == "excluded"
    with rasterio.open(out) as ds:  # the mosaic spans the two real frames only
        assert ds.width < 2 * SCENE.frame_width


def test_bad_options_are_one_line_errors(scene, tmp_path):
    out = tmp_path / "m.tif"
    for opt, needle in ((["--model", "spline"], "--model"), (["--blend", "median"], "--blend"),
                        (["--tone", "hdr"], "--tone"), (["--crs", "NOT:A_CRS"], "--crs"),
                        (["--matcher", "nope"], "nope"), (["--anchor", "zzz.tif"], "--anchor"),
                        (["--refine-passes", "0"], "--refine-passes")):
        result = _invoke(["build", *_three(scene), "-o", out, *opt])
        _one_line_error(result, needle)
        _nothing_written(out)


# ---------------------------------------------------------------------------------------------
# The committed samples: the pair A-D has suns 180 deg apart.

SAMPLES = Path(__file__).resolve().parents[1] / "samples"


def _register_samples_pair(matcher_name: str, a: str = "nac_A.tif", b: str = "nac_D.tif", config=None):
    from nacmosaic.frames import frame_stats, open_frames
    from nacmosaic.register import RegistrationConfig, register_pair
    from nacmosaic.match.base import get_matcher
    from nacmosaic.grid import mosaic_grid
    from nacmosaic.overlap import footprint, overlap_pairs

    truth = json.loads((SAMPLES / "truth.json").read_text())
    fa, fb = open_frames([SAMPLES / "frames" / a, SAMPLES / "frames" / b])
    grid = mosaic_grid([fa, fb], margin_m=110)
    (pair,) = overlap_pairs([footprint(fa, grid), footprint(fb, grid)], margin_px=100 / grid.res)
    levels = (frame_stats(fa).shadow_level, frame_stats(fb).shadow_level)
    r = register_pair(fa, fb, grid, pair.window, get_matcher(matcher_name), config or RegistrationConfig(), levels)
    err = {f["file"]: np.array(f["error_px"]) for f in truth["frames"]}
    return r, err[b] - err[a]  # p_b - p_a for a ground point: the difference of the errors


def _need_samples_and_learned_matcher() -> None:
    """Skip unless the committed samples are rendered and the bundled learned matcher loads."""
    from nacbase.errors import NacMosaicError
    from nacmosaic.match.base import get_matcher

    if not (SAMPLES / "truth.json").exists():
        pytest.skip("samples not rendered (python -m synth.nac_samples samples)")
    try:
        get_matcher("loftr")
    except NacMosaicError as err:
        pytest.skip(f"learned matcher not installed: {err}")


def test_samples_pair_180_deg_apart_defeats_sift():
    """What SIFT gives on the 180-deg pair: no consistent matches, the pair is rejected (this is
    the case the learned matcher exists for)."""
    if not (SAMPLES / "truth.json").exists():
        pytest.skip("samples not rendered (python -m synth.nac_samples samples)")
    r, expected = _register_samples_pair("sift")
    sun = {f["file"]: f["sun"]["azimuth_deg"] for f in json.loads((SAMPLES / "truth.json").read_text())["frames"]}
    assert abs(sun["nac_A.tif"] - sun["nac_D.tif"]) == 180
    assert not r.accepted and r.inliers < 25


def test_samples_pair_180_deg_apart_registers_with_the_learned_matcher():
    _need_samples_and_learned_matcher()
    r, expected = _register_samples_pair("loftr")
    assert r.accepted, r.reason
    assert np.allclose(np.median(r.points_j - r.points_i, axis=0), expected, atol=0.5)


def test_a_pair_short_of_inliers_is_registered_again_on_a_denser_grid():
    """A-E (suns 144 deg apart) is one of the samples' weakest pairs. Asked for one inlier more
    than the 8 px grid gives, it is matched again with the dense variant (coarse grid at 4
    half-cell shifts, two-way, filtered) and accepted there, within 1 px of the truth. (C-D, at
    108 deg, the weakest, gets fewer inliers on the dense grid than on the plain one: the retry
    is a second chance, not a guarantee.)"""
    from dataclasses import replace

    from nacmosaic.register import RegistrationConfig

    _need_samples_and_learned_matcher()
    once, expected = _register_samples_pair("loftr", "nac_A.tif", "nac_E.tif",
                                            replace(RegistrationConfig(), dense_retry=False))
    assert once.accepted and once.grid_shifts == 1
    demanding = replace(RegistrationConfig(), min_inliers=once.inliers + 1)
    again, _ = _register_samples_pair("loftr", "nac_A.tif", "nac_E.tif", demanding)
    assert again.accepted, again.reason
    assert again.grid_shifts == 4 and again.inliers > once.inliers
    assert np.allclose(np.median(again.points_j - again.points_i, axis=0), expected, atol=1.0)


def test_frame_without_georeferencing_is_placed_by_registration(scene, tmp_path):
    a, b = _three(scene)[:2]
    bare = copy_without_georeferencing(b, tmp_path / "bare_B.tif")
    out = tmp_path / "m.tif"
    # B lies 160 px east of A; without georeferencing it starts on top of A.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = _invoke(["build", a, bare, "-o", out, "--matcher", "sift", "--model", "translation",
                          "--search-margin", "400"])
    assert result.exit_code == 0, result.output
    assert "bare_B.tif has no georeferencing" in " ".join(result.output.split())
    # said once in our words, not again by rasterio on every read of the file
    assert not [w for w in caught if issubclass(w.category, rasterio.errors.NotGeoreferencedWarning)]
    rows = {f["name"]: f for f in json.loads((tmp_path / "m.report.json").read_text())["frames"]}
    assert rows["bare_B.tif"]["georeferenced"] is False and rows["bare_B.tif"]["status"] == "registered"
    step = SCENE.frame_width * (1 - SCENE.overlap_x)
    assert rows["bare_B.tif"]["shift_px"]["x"] == pytest.approx(step, abs=0.3)
    assert rows["bare_B.tif"]["shift_px"]["y"] == pytest.approx(0.0, abs=0.3)


@pytest.mark.slow
def test_samples_build_with_the_learned_matcher_recovers_the_truth(tmp_path):
    """The README's main job: all six committed samples (suns 0-180 deg apart) register with the
    bundled learned matcher, and every frame lands within 0.5 px RMS of its true position."""
    _need_samples_and_learned_matcher()
    truth = json.loads((SAMPLES / "truth.json").read_text())
    out = tmp_path / "mosaic.tif"
    result = _invoke(["build", *sorted((SAMPLES / "frames").glob("*.tif")), "-o", out])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "mosaic.report.json").read_text())
    assert report["matcher"] == "loftr"
    offset = _truth_offset(truth, report)
    by_name = {f["name"]: f for f in report["frames"]}
    width, height = truth["config"]["frame_width"], truth["config"]["frame_height"]
    xs, ys = np.meshgrid(np.linspace(0, width, 9), np.linspace(0, height, 9))
    pts = np.stack([xs.ravel(), ys.ravel()], 1)
    pixel = truth["config"]["pixel_size"]
    for rec in truth["frames"]:
        row = by_name[rec["file"]]
        assert row["status"] == "registered", (rec["file"], report["pairs"])
        final, true = Affine(*row["transform"]), Affine(*rec["true_transform"])
        got = np.array([final @ tuple(p) for p in pts])
        want = np.array([true @ tuple(p) for p in pts]) + offset
        rms_px = float(np.sqrt(np.mean(np.sum((got - want) ** 2, axis=1)))) / pixel
        assert rms_px < 0.5, f"{rec['file']}: RMS {rms_px:.2f} px from the truth"
    wide = [p for p in report["pairs"] if p["accepted"] and p["sun_azimuth_difference_deg"] >= 144]
    assert wide, "no pair with >= 144 deg azimuth difference was accepted"
