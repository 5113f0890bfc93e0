"""``nacmosaic build --dem``: frames tied to renders of a DEM under their own suns.

The frames are renders of a 1.5 m DEM (Lommel-Seeliger photometry, noise, bounce light) with
georeferencing errors of 20-60 px; the build gets that DEM averaged to 5 m and renders it with
lunar-Lambert photometry (synth.tie_scene). The quick tests use SIFT and suns 10 deg apart; the
learned matcher on suns 90 deg apart is the slow test.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import rasterio
from affine import Affine
from rasterio.warp import Resampling, calculate_default_transform, reproject
from typer.testing import CliRunner

from nacmosaic.cli import app
from synth.tie_scene import TieSceneConfig, placement_errors, render_tie_scene

#: suns close enough for SIFT between neighbours
CLOSE_SUNS = ((30.0, 8.0), (40.0, 7.0), (50.0, 9.0))
SCENE = TieSceneConfig(suns=CLOSE_SUNS)
#: half a DEM pixel, in frame pixels: how close to the truth every tied frame must land
HALF_DEM_PX = 0.5 * SCENE.coarse_pixel_m / SCENE.fine_pixel_m
#: a polar stereographic grid turned 30 deg from the frames' (IAU_2015:30135 with lon_0 = 30)
TURNED = "+proj=stere +lat_0=-90 +lon_0=30 +k=1 +x_0=0 +y_0=0 +R=1737400 +units=m +no_defs"
runner = CliRunner()


def _build(frames, out: Path, *extra):
    result = runner.invoke(app, ["build", *map(str, frames), "-o", str(out), "--matcher", "sift", *map(str, extra)])
    return result


def _report(out: Path) -> dict:
    return json.loads(out.with_name(out.stem + ".report.json").read_text())


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("tie")
    truth = render_tie_scene(root, SCENE)
    return root, truth, sorted((root / "frames").glob("*.tif"))


@pytest.fixture(scope="module")
def plain(scene):
    root, truth, frames = scene
    out = root / "plain.tif"
    result = _build(frames, out)
    assert result.exit_code == 0, result.output
    return placement_errors(_report(out), truth)


@pytest.fixture(scope="module")
def tied(scene):
    root, _, frames = scene
    out = root / "tied.tif"
    result = _build(frames, out, "--dem", root / "dem_coarse.tif", "--matches-dir", root / "pictures")
    assert result.exit_code == 0, result.output
    return _report(out)


def _write_dem(src: Path, dst: Path, heights=None, crs="keep", transform=None, nodata=None) -> Path:
    with rasterio.open(src) as ds:
        profile = ds.profile
        data = ds.read(1) if heights is None else heights(ds.read(1))
    if crs != "keep":
        profile["crs"] = crs
    if transform is not None:
        profile["transform"] = transform
    if nodata is not None:
        profile["nodata"] = nodata
    with rasterio.open(dst, "w", **profile) as ds:
        ds.write(data.astype(np.float32), 1)
    return dst


def test_dem_ties_put_every_frame_on_the_ground(scene, plain, tied):
    root, truth, _ = scene
    before = plain
    after = placement_errors(tied, truth)
    assert min(before["absolute_px"].values()) > 15  # without --dem the set sits where its anchor says
    for name, err in after["absolute_px"].items():
        assert err < HALF_DEM_PX, f"{name}: {err:.2f} px from the truth (limit {HALF_DEM_PX:.2f})"
    for pair, rel in after["relative_px"].items():  # the ties do not bend the set
        assert rel < before["relative_px"][pair] + 0.3, (pair, rel, before["relative_px"][pair])
    dem = tied["dem"]
    assert dem["used"] == 3 and dem["flagged"] == [] and dem["working_pixel_m"] == pytest.approx(5.0)
    assert 0 < dem["ground_rms_m"] < SCENE.coarse_pixel_m
    for row, rec in zip(dem["frames"], truth["frames"]):
        # the tie alone moves the frame by minus its error (metres east and north)
        ex, ey = rec["error_px"]
        want = np.array([-ex, ey]) * SCENE.fine_pixel_m
        got = np.array([row["implied_shift_m"]["east"], row["implied_shift_m"]["north"]])
        assert np.hypot(*(got - want)) < SCENE.coarse_pixel_m, (row["name"], got, want)
        assert row["status"] == "used" and Path(row["render"]).parent.name == "dem"
        assert (root / "pictures" / f"{Path(row['name']).stem}__{Path(row['render']).stem}.png").is_file()


def test_a_rebuild_reuses_the_renders(scene, tied):
    root, _, frames = scene
    renders = sorted((root / "tied.tif.work" / "dem").glob("*.tif"))
    stamps = [p.stat().st_mtime_ns for p in renders]
    out = root / "tied.tif"
    result = _build(frames, out, "--dem", root / "dem_coarse.tif", "--overwrite")
    assert result.exit_code == 0, result.output
    assert [p.stat().st_mtime_ns for p in renders] == stamps
    assert _report(out)["dem"]["seconds"] < tied["dem"]["seconds"]


def _turned_dem(root: Path, dst: Path) -> Path:
    """The scene's coarse DEM reprojected into :data:`TURNED` at the same pixel size."""
    with rasterio.open(root / "dem_coarse.tif") as src:
        t, w, h = calculate_default_transform(src.crs, TURNED, src.width, src.height, *src.bounds,
                                              resolution=SCENE.coarse_pixel_m)
        out = np.full((h, w), np.nan, np.float32)
        reproject(src.read(1), out, src_transform=src.transform, src_crs=src.crs, dst_transform=t, dst_crs=TURNED,
                  resampling=Resampling.bilinear, dst_nodata=np.nan)
    with rasterio.open(dst, "w", driver="GTiff", width=w, height=h, count=1, dtype="float32", crs=TURNED,
                       transform=t, nodata=np.nan) as ds:
        ds.write(out, 1)
    return dst


def test_dem_in_another_crs_is_reprojected(scene, tmp_path):
    root, truth, frames = scene
    dem = _turned_dem(root, tmp_path / "dem_turned.tif")
    mosaic = tmp_path / "m.tif"
    result = _build(frames, mosaic, "--dem", dem)
    assert result.exit_code == 0, result.output
    report = _report(mosaic)
    errors = placement_errors(report, truth)["absolute_px"]
    assert max(errors.values()) < HALF_DEM_PX, errors
    assert report["dem"]["working_pixel_m"] == pytest.approx(SCENE.coarse_pixel_m, rel=0.01)
    for row, rec in zip(report["dem"]["frames"], truth["frames"]):
        assert row["sun_grid"]["azimuth_deg"] == pytest.approx(rec["sun"]["azimuth_deg"])


@pytest.mark.slow
def test_a_mosaic_grid_turned_from_the_frames_turns_each_sun(scene, tmp_path):
    """With the mosaic in a grid turned 30 deg from the frames' (``--crs``), each sun azimuth is
    turned into it before the render."""
    root, truth, frames = scene
    dem = _turned_dem(root, tmp_path / "dem_turned.tif")
    mosaic = tmp_path / "m.tif"
    result = _build(frames, mosaic, "--dem", dem, "--crs", TURNED)
    assert result.exit_code == 0, result.output
    report = _report(mosaic)
    errors = placement_errors(report, truth, crs=TURNED)["absolute_px"]
    assert max(errors.values()) < HALF_DEM_PX, errors
    turn = [(row["sun_grid"]["azimuth_deg"] - rec["sun"]["azimuth_deg"] + 180) % 360 - 180
            for row, rec in zip(report["dem"]["frames"], truth["frames"])]
    assert turn == pytest.approx([_turn_deg()] * 3, abs=0.5)


def _turn_deg() -> float:
    """How far azimuths turn from the scene's grid into TURNED near the pole: the difference of
    the two grids' convergence (grid azimuth of true north), -30 deg."""
    from rasterio.crs import CRS

    from nacmosaic.sun import grid_convergence_deg

    a, b = CRS.from_user_input(SCENE.crs), CRS.from_user_input(TURNED)
    turn = grid_convergence_deg(b, 0.0, -89.99) - grid_convergence_deg(a, 0.0, -89.99)
    return (turn + 180) % 360 - 180


def test_dem_covering_part_of_the_set_and_a_frame_without_sun(scene, tmp_path):
    """Frames outside the DEM, or with no sun, are tied through their neighbours (and named)."""
    root, truth, frames = scene
    part = tmp_path / "dem_part.tif"
    with rasterio.open(root / "dem_coarse.tif") as src:
        cols = 120  # 600 m: frame 0 (120-600 m) whole, frame 2's window (596-1276 m) not at all
        profile = dict(src.profile, width=cols)
        data = src.read(1)[:, :cols]
    with rasterio.open(part, "w", **profile) as ds:
        ds.write(data, 1)
    sunless = tmp_path / "sunless_1.tif"
    with rasterio.open(frames[1]) as src:
        profile, data = src.profile, src.read(1)
    with rasterio.open(sunless, "w", **profile) as ds:  # no INCIDENCE_ANGLE / SUB_SOLAR_AZIMUTH tags
        ds.write(data, 1)
    out = tmp_path / "m.tif"
    result = _build([frames[0], sunless, frames[2]], out, "--dem", part)
    assert result.exit_code == 0, result.output
    report = _report(out)
    status = {row["name"]: row["status"] for row in report["dem"]["frames"]}
    assert status == {"tie_0.tif": "used", "sunless_1.tif": "no sun", "tie_2.tif": "outside the DEM"}
    assert "sunless_1.tif: no sun known" in result.output
    assert "tie_2.tif: not covered by the DEM" in result.output
    truth = json.loads(json.dumps(truth))  # the module's truth, renamed frame 1 in a copy
    truth["frames"][1]["file"] = "sunless_1.tif"
    errors = placement_errors(report, truth)["absolute_px"]
    assert max(errors.values()) < 2 * HALF_DEM_PX, errors  # one tie only, carried along the chain


def test_dem_with_nodata_holes(scene, tmp_path):
    root, truth, frames = scene
    nodata = -32768.0

    def holes(h):
        h = h.copy()
        for r, c in ((20, 20), (30, 70), (25, 115)):  # one 12 x 12 DEM-pixel hole under each frame
            h[r:r + 12, c:c + 12] = nodata
        return h

    dem = _write_dem(root / "dem_coarse.tif", tmp_path / "dem_holes.tif", holes, nodata=nodata)
    out = tmp_path / "m.tif"
    result = _build(frames, out, "--dem", dem)
    assert result.exit_code == 0, result.output
    report = _report(out)
    assert report["dem"]["used"] == 3
    errors = placement_errors(report, truth)["absolute_px"]
    assert max(errors.values()) < HALF_DEM_PX, errors
    with rasterio.open(report["dem"]["frames"][0]["render"]) as ds:
        assert 0 < (ds.read_masks(1) == 0).mean() < 0.2  # the hole is nodata in the render


# ---------------------------------------------------------------------------------------------
# Bad DEMs: one line each, nothing written


def _refused(result, out: Path, *needles) -> None:
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.strip().splitlines() if line.startswith("Error")]
    assert len(lines) == 1 and result.output.strip().splitlines()[-1] == lines[0], result.output
    for n in needles:
        assert n in lines[0], lines[0]
    assert not out.exists() and not out.with_name(out.stem + ".report.json").exists()
    assert not [p for p in out.parent.glob(".*") if p.is_file()], "temporary files left behind"


@pytest.mark.parametrize("case, needles", [
    ("far", ("--dem", "overlaps none of the frames")),
    ("no_crs", ("--dem", "has no CRS")),
    ("kilometres", ("--dem", "nearly flat", "kilometres")),
    ("millimetres", ("--dem", "more than the Moon's whole relief")),
])
def test_bad_dem_is_a_one_line_error(scene, tmp_path, case, needles):
    root, _, frames = scene
    src = root / "dem_coarse.tif"
    dst = tmp_path / f"dem_{case}.tif"
    if case == "far":
        with rasterio.open(src) as ds:
            t = ds.transform
        _write_dem(src, dst, transform=Affine(t.a, 0, t.c + 200_000.0, 0, t.e, t.f))
    elif case == "no_crs":
        _write_dem(src, dst, crs=None)
    elif case == "kilometres":
        _write_dem(src, dst, heights=lambda h: h / 1000.0)
    else:
        _write_dem(src, dst, heights=lambda h: h * 1000.0)
    out = tmp_path / "m.tif"
    _refused(_build(frames, out, "--dem", dst), out, str(dst), *needles)


# ---------------------------------------------------------------------------------------------
# Outliers


def test_a_tie_that_disagrees_with_its_neighbours_is_flagged_and_left_out():
    """Three frames in a row, exact pairs, ties to the truth, one tie 8 px off: it is flagged and
    the set lands on the truth through the other two."""
    from nacmosaic.dem_check import DemSource
    from nacmosaic.dem_tie import DemTie, DemTies, solve_with_ties
    from nacmosaic.frames import Frame
    from nacmosaic.grid import MosaicGrid
    from nacmosaic.register import PairRegistration
    from nacmosaic.solve import adjust_frames

    grid = MosaicGrid(None, Affine(1, 0, 0, 0, -1, 300), 420, 300)
    lefts = (10, 140, 270)
    frames = [Frame(Path(f"f{k}.tif"), None, Affine(1, 0, x, 0, -1, 250), 140, 200, "uint8", None, None, True)
              for k, x in enumerate(lefts)]
    frames += [Frame(Path(f"r{k}.tif"), None, Affine(1, 0, x - 20, 0, -1, 270), 180, 240, "float32", None, None,
                     True) for k, x in enumerate(lefts)]
    truth = [np.array([3.0, -2.0]), np.array([-4.0, 5.0]), np.array([6.0, 1.0])]  # where each frame truly is
    rng = np.random.default_rng(0)

    def pts(k, n=60):
        return np.column_stack([rng.uniform(lefts[k], lefts[k] + 140, n), rng.uniform(50, 250, n)])

    pairs = []
    for i in (0, 1):
        p = np.column_stack([rng.uniform(lefts[i + 1], lefts[i] + 140, 60), rng.uniform(50, 250, 60)])
        pairs.append(PairRegistration(i, i + 1, True, "ok", 60, 60, 0.0, np.eye(3), p, p + truth[i] - truth[i + 1]))
    ties = DemTies(DemSource(Path("dem.tif"), "", "", 5.0, (0, 0, 1, 1), (0, 1, 2), 50.0), 2.0,
                   grid.decimated(2.0))
    for k in range(3):
        p = pts(k, 16)
        off = truth[k] + (np.array([8.0, 0.0]) if k == 2 else 0.0) + rng.normal(0, 0.3, p.shape)
        r = PairRegistration(k, 3 + k, True, "ok", 16, 16, 0.4, np.eye(3), p, p + off)
        ties.ties.append(DemTie(k, "used", render_index=3 + k, result=r, name=f"f{k}.tif"))

    def solve(results, ground, excluded):
        return adjust_frames(frames, [*pairs, *results], "translation", None, None, excluded, False, grid,
                             ground=ground)

    solution = solve_with_ties(solve, ties, [])
    assert [t.status for t in ties.ties] == ["used", "used", "flagged"]
    assert "disagrees with its neighbours" in ties.ties[2].reason
    for k in range(3):
        assert solution.transforms[k][:2, 2] == pytest.approx(truth[k], abs=0.3), k


# ---------------------------------------------------------------------------------------------
# The learned matcher, suns 90 deg apart (the domain the build is for)


@pytest.mark.slow
def test_learned_matcher_ties_frames_lit_90_deg_apart(tmp_path):
    from nacmosaic.match.manifest import bundled_manifest_path

    if bundled_manifest_path() is None:
        pytest.skip("no learned model installed")
    truth = render_tie_scene(tmp_path, TieSceneConfig())
    frames = sorted((tmp_path / "frames").glob("*.tif"))
    out = {}
    for name, extra in (("plain", []), ("tied", ["--dem", tmp_path / "dem_coarse.tif"])):
        path = tmp_path / f"{name}.tif"
        result = runner.invoke(app, ["build", *map(str, frames), "-o", str(path), *map(str, extra)])
        assert result.exit_code == 0, result.output
        out[name] = placement_errors(_report(path), truth)
    assert max(out["tied"]["absolute_px"].values()) < HALF_DEM_PX, out
    for pair, rel in out["tied"]["relative_px"].items():
        assert rel < out["plain"]["relative_px"][pair] + 0.3, out
