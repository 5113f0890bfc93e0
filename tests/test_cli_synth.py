"""`nacmosaic synth ...` through typer's CliRunner: outputs, one-line errors that write nothing,
and rerun-to-resume."""

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from nacmosaic.cli import app
from synth.dataset import load_dataset
from synth.dem_io import read_dem

runner = CliRunner()


def run(*args):
    return runner.invoke(app, ["synth", *map(str, args)])


def assert_one_line_error(result, *words):
    """Exit code 1 and the error as one complete ``Error: ...`` line, the last of the output
    (log records, e.g. GDAL's, may precede it), naming ``words``."""
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.strip().splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("Error:")]
    assert len(errors) == 1 and lines[-1] == errors[0], result.output
    for w in words:
        assert w in errors[0], errors[0]


def tree_bytes(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def dem_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("dem") / "dem.tif"
    result = run("dem", "--out", path, "--size", "160x128", "--seed", "4")
    assert result.exit_code == 0, result.output
    return path


def test_help_lists_commands_and_their_options():
    result = run("--help")
    assert result.exit_code == 0
    options = {"dem": "--pixel-size", "render": "--shadow-mask", "ortho-pairs": "--min-overlap",
               "persp-pairs": "--image-size", "contact-sheet": "--tile"}
    for cmd, option in options.items():
        assert cmd in result.output
        sub = run(cmd, "--help")
        assert sub.exit_code == 0 and option in sub.output, sub.output


def test_dem_and_render_write_viewable_files(dem_file, tmp_path):
    dem = read_dem(dem_file)
    assert dem.heights.shape == (128, 160) and dem.pixel_size == 10.0
    out, mask = tmp_path / "r.png", tmp_path / "m.png"
    result = run("render", dem_file, "--azimuth", "90", "--elevation", "5", "--out", out, "--shadow-mask", mask)
    assert result.exit_code == 0, result.output
    img, sh = cv2.imread(str(out), cv2.IMREAD_UNCHANGED), cv2.imread(str(mask), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint8 and img.shape == (128, 160) and img.std() > 5
    assert set(np.unique(sh)) <= {0, 255} and 0 < (sh > 0).mean() < 1


def test_render_bad_inputs_write_nothing(dem_file, tmp_path):
    out = tmp_path / "r.png"
    assert_one_line_error(run("render", dem_file, "--azimuth", "0", "--elevation", "95", "--out", out),
                          "--elevation")
    bogus = tmp_path / "terrain.xyz"
    bogus.write_text("not a raster\n")
    assert_one_line_error(run("render", bogus, "--azimuth", "0", "--elevation", "5", "--out", out), "terrain.xyz")
    assert_one_line_error(run("render", dem_file, "--azimuth", "0", "--elevation", "5", "--out", out,
                              "--photometry", "phong"), "--photometry")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["terrain.xyz"]


def test_ortho_pairs_errors_and_resume(dem_file, tmp_path):
    out = tmp_path / "ds"
    assert_one_line_error(run("ortho-pairs", "--out", out, "--dem", dem_file, "--window", "640x480"), "--window")
    assert_one_line_error(run("ortho-pairs", "--out", out, "--size", "64", "--window", "64x4x8"), "--window")
    bogus = tmp_path / "dem.xyz"
    bogus.write_text("nope")
    assert_one_line_error(run("ortho-pairs", "--out", out, "--dem", bogus), "dem.xyz")
    # Library parameters (n_pairs, n_correspondences) are worded with the flags that set them.
    assert_one_line_error(run("ortho-pairs", "--out", out, "--dem", dem_file, "--window", "64x48",
                              "--pairs", "-1"), "--pairs must be >= 0")
    assert_one_line_error(run("ortho-pairs", "--out", out, "--dem", dem_file, "--window", "64x48",
                              "--correspondences", "-2"), "--correspondences must be >= 0")
    assert not out.exists()

    args = ["ortho-pairs", "--out", out, "--dem", dem_file, "--window", "64x48", "--pairs", "3",
            "--seed", "1", "--correspondences", "8"]
    assert run(*args).exit_code == 0
    ds = load_dataset(out)
    assert len(ds) == 3 and ds[0].image0.shape == (48, 64)
    before = tree_bytes(out)
    # Same arguments: resumes (nothing to do) and leaves the same bytes.
    assert run(*args).exit_code == 0 and tree_bytes(out) == before
    other = list(args)
    other[other.index("--seed") + 1] = "2"
    assert_one_line_error(run(*other), "another dataset")
    assert tree_bytes(out) == before
    # A non-empty directory that is not a dataset is refused too.
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    assert_one_line_error(run("ortho-pairs", "--out", tmp_path / "busy", "--dem", dem_file, "--window", "64x48"),
                          "busy")
    assert [p.name for p in (tmp_path / "busy").iterdir()] == ["notes.txt"]


def test_persp_pairs_cli(tmp_path):
    out = tmp_path / "p"
    assert_one_line_error(run("persp-pairs", "--out", out, "--set", "C", "--size", "64"), "--set")
    # Library parameters are worded with the flags that set them.
    assert_one_line_error(run("persp-pairs", "--out", out, "--size", "256", "--pixel-size", "40",
                              "--image-size", "4x36"), "--image-size must be at least 8 px")
    assert_one_line_error(run("persp-pairs", "--out", out, "--size", "256", "--pixel-size", "40",
                              "--cams", "-1"), "--cams must be >= 0")
    assert_one_line_error(run("persp-pairs", "--out", out, "--set", "A", "--size", "64"), "footprint")
    assert not out.exists()
    # 3 km altitude needs about 10 km of DEM: 256 px at 40 m/px.
    args = ["persp-pairs", "--out", out, "--set", "B", "--size", "256", "--pixel-size", "40", "--cams", "1",
            "--image-size", "48x36", "--correspondences", "8"]
    result = run(*args)
    assert result.exit_code == 0, result.output
    meta = json.loads((out / "meta.json").read_text())
    assert meta["kind"] == "perspective" and meta["config"]["max_angle_deg"] == 45.0
    assert meta["counts"]["camera_groups"] == 1 and 0 < meta["counts"]["pairs"] <= 24
    assert load_dataset(out)[0].image1.shape == (36, 48)


def test_contact_sheet_cli(tmp_path):
    out = tmp_path / "sheet.png"
    result = run("contact-sheet", "--out", out, "--size", "96", "--tile", "64")
    assert result.exit_code == 0, result.output
    img = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert img.shape == (2 * (64 + 30) + 4, 3 * 64 + 2 * 4)  # 2 rows x 3 labelled tiles
    # Each tile is the DEM under its own sun azimuth: the renders differ, and the caption strips
    # above them are white paper with dark text.
    tiles = [img[r * 98 + 30:r * 98 + 94, c * 68:c * 68 + 64].astype(float)
             for r in (0, 1) for c in (0, 1, 2)]
    for i, a in enumerate(tiles):
        assert a.std() > 5
        for b in tiles[i + 1:]:
            assert np.abs(a - b).mean() > 2
    caption = img[0:30, 0:64]
    assert np.median(caption) == 255 and caption.min() < 128
    assert_one_line_error(run("contact-sheet", "--out", out, "--size", "96"), "already exists")
    assert_one_line_error(run("contact-sheet", "--out", tmp_path / "s2.png", "--elevation", "-1"), "elevation")
    assert not (tmp_path / "s2.png").exists()
