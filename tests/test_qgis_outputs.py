"""The GIS side outputs of ``nacmosaic build``: ``<out>.footprints.gpkg`` (frame outlines and
pairs) and ``<out>.qgs`` (a QGIS project), checked against the build's report, the mosaic's own
pixels and, where a QGIS with Python is installed, QGIS itself.

Small frames (synth.nac_samples at 160 x 240 px, suns 10 deg apart) built with SIFT, plus one
frame moved 30 km away, which the build leaves out.
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pyogrio
import pyogrio.raw
import pyproj
import pytest
import rasterio
from affine import Affine
from typer.testing import CliRunner

from nacmosaic.cli import app
from nacmosaic.iau_crs import iau_code, same_definition
from nacmosaic.qgis_project import STRETCH_CUT, write_qgis_project
from synth.nac_samples import NacSampleConfig, render_nac_samples

SUNS = ((0.0, 5.0), (10.0, 6.0), (20.0, 5.5), (50.0, 6.0), (40.0, 5.0), (30.0, 4.5))
SCENE = NacSampleConfig(frame_width=160, frame_height=240, overlap_x=0.5, suns=SUNS, seed=3)
LUNAR = "IAU_2015:30135"
#: how far the left-out frame is moved east (metres): far beyond any overlap
FAR_M = 30000.0
runner = CliRunner()


def _far_copy(src: Path, dst: Path) -> Path:
    with rasterio.open(src) as ds:
        profile, data, tags = ds.profile, ds.read(1), ds.tags()  # the tags hold the sun
    profile["transform"] = Affine.translation(FAR_M, 0) @ profile["transform"]
    with rasterio.open(dst, "w", **profile) as out:
        out.write(data, 1)
        out.update_tags(**tags)
    return dst


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("qgis_scene")
    render_nac_samples(root / "frames", root / "truth.json", SCENE)
    frames = [root / "frames" / f"nac_{n}.tif" for n in "ABC"]
    far = _far_copy(root / "frames" / "nac_D.tif", root / "frames" / "far.tif")
    out = root / "out" / "m.tif"
    result = runner.invoke(app, ["build", *map(str, frames), str(far), "-o", str(out), "--matcher", "sift"])
    assert result.exit_code == 3, result.output  # written, with far.tif left out (unregistered)
    report = json.loads((root / "out" / "m.report.json").read_text())
    return root, out, report


def _layer(path: Path, layer: str):
    meta, _, geometry, fields = pyogrio.raw.read(path, layer=layer)
    return meta, geometry, dict(zip(meta["fields"], fields))


def _wkb_points(wkb: bytes, header: int) -> np.ndarray:
    """The (x, y) points of a one-ring polygon (header 13 bytes) or a line string (9 bytes)."""
    return np.frombuffer(wkb[header:], dtype="<f8").reshape(-1, 2)


def test_footprints_hold_every_frame_where_the_build_put_it(built):
    root, out, report = built
    gpkg = out.with_name("m.footprints.gpkg")
    assert sorted(pyogrio.list_layers(gpkg)[:, 0]) == ["frames", "pairs"]
    meta, geometry, cols = _layer(gpkg, "frames")
    assert iau_code(meta["crs"], [(0.0, 0.0), (1000.0, 1000.0)]) == LUNAR  # the mosaic's CRS
    with sqlite3.connect(gpkg) as db:  # registered under its IAU code, which GIS software shows
        assert db.execute("SELECT DISTINCT organization, organization_coordsys_id FROM gpkg_spatial_ref_sys "
                          "JOIN gpkg_geometry_columns USING (srs_id)").fetchall() == [("IAU_2015", 30135)]
    rows = {r["name"]: r for r in report["frames"]}
    assert list(cols["name"]) == [r["name"] for r in report["frames"]]
    for k, name in enumerate(cols["name"]):
        row = rows[name]
        assert cols["status"][k] == row["status"] and cols["file"][k] == row["file"]
        assert cols["sun_azimuth_deg"][k] == pytest.approx(row["sun"]["azimuth_deg"])
        assert cols["sun_elevation_deg"][k] == pytest.approx(row["sun"]["elevation_deg"])
        assert cols["sun_source"][k] == "label"
        ring = _wkb_points(geometry[k], 13)
        assert np.array_equal(ring[0], ring[-1])
        x, y = ring[:, 0], ring[:, 1]
        assert 0.5 * np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]) > 0  # counter-clockwise exterior ring
        if row["status"] == "excluded":  # left out: its input georeferencing, no shift, no pairs
            want, tol_m = Affine(*row["input_transform"]), 1e-6
            assert np.isnan(cols["shift_m"][k]) and cols["pairs"][k] == 0 and np.isnan(cols["rms_px"][k])
        else:
            # the report's transform is the Affine best fitting the correction, within this error per axis
            want, tol_m = Affine(*row["transform"]), np.sqrt(2) * row["affine_fit_max_error_px"] * SCENE.pixel_size + 1e-6
            assert cols["shift_m"][k] == pytest.approx(row["shift_m"]["total"])
            assert cols["pairs"][k] >= 1 and 0 < cols["rms_px"][k] < 1.0
        corners = np.array([want @ c for c in ((0, 0), (SCENE.frame_width, 0), (SCENE.frame_width, SCENE.frame_height),
                                               (0, SCENE.frame_height))])
        for c in corners:  # every pixel corner of the frame is a vertex of its outline
            assert np.min(np.hypot(*(ring - c).T)) < tol_m
    assert cols["status"][list(cols["name"]).index("far.tif")] == "excluded"
    assert max(cols["shift_m"][~np.isnan(cols["shift_m"])]) > 5 * SCENE.pixel_size  # the build moved frames


def test_pair_lines_join_the_frame_centres_of_accepted_pairs(built):
    root, out, report = built
    _, geometry, cols = _layer(out.with_name("m.footprints.gpkg"), "pairs")
    accepted = [p for p in report["pairs"] if p["accepted"]]
    assert len(geometry) == len(accepted) >= 2
    centres = {}
    for f in report["frames"]:
        if f["status"] != "excluded":
            centres[f["name"]] = np.array(Affine(*f["transform"]) @ (SCENE.frame_width / 2, SCENE.frame_height / 2))
    for k, p in enumerate(accepted):
        assert [cols["frame_i"][k], cols["frame_j"][k]] == p["frames"]
        assert cols["inliers"][k] == p["inliers"] and cols["rms_px"][k] == pytest.approx(p["rms_px"])
        line = _wkb_points(geometry[k], 9)
        # the corrected centre pixel, through the report's best-fitting Affine (within its fit error)
        assert np.allclose(line, [centres[n] for n in p["frames"]], atol=0.05 * SCENE.pixel_size)


def _project(out: Path) -> ET.Element:
    return ET.parse(out.with_name("m.qgs")).getroot()


def test_project_loads_mosaic_and_footprints_by_relative_paths(built):
    root, out, report = built
    project = _project(out)
    sources = {ml.findtext("layername"): ml.findtext("datasource") for ml in project.iter("maplayer")}
    assert sources == {"m": "./m.tif", "frames": "./m.footprints.gpkg|layername=frames",
                       "pairs": "./m.footprints.gpkg|layername=pairs"}
    for source in sources.values():
        assert (out.parent / source.split("|")[0]).is_file()
    tree = [n.get("name") for n in project.find("layer-tree-group").iter("layer-tree-layer")]
    assert tree == ["frames", "pairs", "m"]  # footprints drawn above the mosaic
    assert project.findtext("properties/Paths/Absolute") == "false"


def test_project_names_the_iau_crs_and_measures_planimetrically(built):
    root, out, report = built
    project = _project(out)
    assert project.findtext("projectCrs/spatialrefsys/authid") == LUNAR
    wkt = project.findtext("projectCrs/spatialrefsys/wkt")
    assert pyproj.CRS(wkt).to_authority() == ("IAU_2015", "30135")
    for ml in project.iter("maplayer"):
        assert ml.findtext("srs/spatialrefsys/authid") == LUNAR
    assert project.findtext("properties/Measure/Ellipsoid") == "NONE"
    assert project.findtext("properties/Measurement/DistanceUnits") == "meters"
    # stored extents trusted (3.22: <trust>, 3.26+: <projectFlags>): no WGS 84 extent is derived on load
    assert project.find("trust").get("active") == "1"
    assert project.find("projectFlags").get("set") == "TrustStoredLayerStatistics"


def test_project_stretches_the_mosaic_by_a_cumulative_cut(built):
    root, out, report = built
    raster = next(ml for ml in _project(out).iter("maplayer") if ml.get("type") == "raster")
    renderer = raster.find("pipe/rasterrenderer")
    assert renderer.get("type") == "singlebandgray"
    origin = renderer.find("minMaxOrigin")
    assert origin.findtext("limits") == "CumulativeCut"
    assert (float(origin.findtext("cumulativeCutLower")), float(origin.findtext("cumulativeCutUpper"))) == STRETCH_CUT
    with rasterio.open(out) as ds:  # small enough that the statistics read every pixel
        data, valid = ds.read(1), ds.read_masks(1) > 0
    lo, hi = np.percentile(data[valid], [100 * c for c in STRETCH_CUT])
    got_lo = float(renderer.findtext("contrastEnhancement/minValue"))
    got_hi = float(renderer.findtext("contrastEnhancement/maxValue"))
    assert (got_lo, got_hi) == pytest.approx((lo, hi))
    assert data[valid].min() <= got_lo < got_hi < data[valid].max()  # a real stretch, not the full range


def test_existing_side_outputs_need_overwrite(built, tmp_path):
    root, out, report = built
    frames = [root / "frames" / f"nac_{n}.tif" for n in "AB"]
    target = tmp_path / "m.tif"
    for name in ("m.footprints.gpkg", "m.qgs"):
        side = tmp_path / name
        side.write_text("keep me")
        result = runner.invoke(app, ["build", *map(str, frames), "-o", str(target), "--matcher", "sift"])
        assert result.exit_code != 0 and name in result.output and "--overwrite" in result.output
        assert side.read_text() == "keep me" and not target.exists()
        side.unlink()


def test_a_crs_without_an_iau_code_is_written_by_definition(tmp_path):
    custom = pyproj.CRS("+proj=stere +lat_0=-90 +lon_0=10 +R=1737400 +units=m")
    pts = [(0.0, 0.0), (1000.0, 1000.0)]
    assert iau_code(custom.to_wkt(), pts) is None
    assert iau_code(pyproj.CRS(LUNAR).to_wkt(), pts) == LUNAR
    assert iau_code(pyproj.CRS("IAU_2015:30130").to_wkt(), pts) == "IAU_2015:30130"  # north, not south
    mosaic = tmp_path / "c.tif"
    data = np.arange(64 * 64, dtype=np.uint16).reshape(64, 64) + 1
    with rasterio.open(mosaic, "w", driver="GTiff", width=64, height=64, count=1, dtype="uint16", nodata=0,
                       crs=rasterio.crs.CRS.from_wkt(custom.to_wkt()), transform=Affine(2, 0, 100, 0, -2, 500)) as ds:
        ds.write(data, 1)
    write_qgis_project(tmp_path / "c.qgs", mosaic, None)
    project = ET.parse(tmp_path / "c.qgs").getroot()
    assert project.findtext("projectCrs/spatialrefsys/authid") == ""
    assert same_definition(pyproj.CRS(project.findtext("projectCrs/spatialrefsys/wkt")), custom, pts)
    assert [ml.findtext("datasource") for ml in project.iter("maplayer")] == ["./c.tif"]


def _qgis_python() -> str | None:
    """A Python interpreter on PATH, other than this one, that imports QGIS's ``qgis.core``."""
    here = Path(sys.executable).resolve()
    for folder in os.environ.get("PATH", "").split(os.pathsep):
        exe = shutil.which("python3", path=folder)
        if exe is None or Path(exe).resolve() == here:
            continue
        try:
            done = subprocess.run([exe, "-c", "import qgis.core"], capture_output=True, timeout=60)
        except (OSError, subprocess.TimeoutExpired):
            continue
        if done.returncode == 0:
            return exe
    return None


def test_qgis_opens_the_project(built):
    root, out, report = built
    exe = _qgis_python()
    if exe is None:
        pytest.skip("no Python with QGIS's qgis package on PATH")
    done = subprocess.run([exe, str(Path(__file__).with_name("qgis_open_check.py")), str(out.with_name("m.qgs"))],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert got["read"] and got["crs"] == LUNAR and got["ellipsoid"] == "NONE"
    # loading asks for no transform to EPSG:4326 (the red "No transform available" bar in the desktop)
    assert not [m for m in got["messages"] if "EPSG:4326" in m], got["messages"]
    assert got["measured_m"] == pytest.approx(1000.0, abs=1e-6)  # planimetric, not the 2426 km of the ellipsoid
    assert got["tree"] == ["frames", "pairs", "m"]
    layers = {v["name"]: v for v in got["layers"].values()}
    assert all(v["valid"] and v["crs"] == LUNAR for v in layers.values())
    assert layers["frames"]["features"] == len(report["frames"])
    assert layers["pairs"]["features"] == sum(p["accepted"] for p in report["pairs"])
    assert layers["m"]["renderer"] == "singlebandgray" and layers["m"]["min"] < layers["m"]["max"]
