"""The along-track model (issue 20): the spline basis and its gauge, the adjustment of strips with
drift and jitter from synthetic correspondences, and the displaced pull compositing samples
through. Strips are 400 x 4000 grid pixels, north up, frame pixels = grid pixels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rasterio
from affine import Affine

from nacmosaic.adjust import Constraint, adjust
from nacmosaic.adjust_alongtrack import AlongTrack
from nacmosaic.alongtrack import (Displacement, DisplacedPull, basis, gauge_basis, is_strip, n_coefficients)
from nacmosaic.alongtrack_plot import render_displacement
from nacmosaic.frames import open_frame
from nacmosaic.grid import MosaicGrid
from nacmosaic.transforms import apply
from nacmosaic.warp import warp_to_grid
from synth.pointing import PointingErrorConfig, pointing_error

WIDTH, LINES, STEP = 400, 4000, 300  # strips 300 px apart: 100 px overlaps
SPACING = 256.0
#: a 1 m/px north-up georeferencing shared by the test frame and its grid
FRAME_TRANSFORM = Affine(1.0, 0.0, 1000.0, 0.0, -1.0, 5000.0)


def _errors():
    """Per strip the true error: a point its input placement puts at p truly lies at p + e(p_y).
    Strip 0 (the anchor) and strip 2 have none beyond a shift; strip 1 drifts 10 px and jitters
    0.5 px RMS at periods of 1500-3000 lines (inside the spline's bandwidth at SPACING)."""
    e1 = pointing_error(LINES, PointingErrorConfig(drift_px=10, jitter_px=0.5, jitter_period_lines=(1500, 3000),
                                                   seed=1)).total
    return [np.zeros((LINES, 2)), e1, np.zeros((LINES, 2))], [np.zeros(2), np.array([5.0, -3.0]), np.array([-4.0, 7.0])]


def _error_at(errors, shifts, k, y):
    return np.stack([np.interp(y, np.arange(LINES), errors[k][:, a]) for a in (0, 1)], axis=1) + shifts[k]


def _placed(errors, shifts, k, ground):
    """Input placement p of ground points: p + e_k(p_y) = ground (fixed-point)."""
    p = ground.copy()
    for _ in range(30):
        p = ground - _error_at(errors, shifts, k, p[:, 1])
    return p


def _constraints(errors, shifts, n=600, noise=0.2, outliers=30, seed=0):
    rng = np.random.default_rng(seed)
    cons = []
    for k in range(2):
        g = np.column_stack([rng.uniform((k + 1) * STEP + 10, k * STEP + WIDTH - 10, n),
                             rng.uniform(10, LINES - 10, n)])
        pi = _placed(errors, shifts, k, g) + rng.normal(0, noise, g.shape)
        pj = _placed(errors, shifts, k + 1, g) + rng.normal(0, noise, g.shape)
        pj[:outliers] += rng.uniform(-20, 20, (outliers, 2))
        cons.append(Constraint(k, k + 1, pi, pj, pi[:, 1], pj[:, 1]))
    return cons


def _solve(cons, strips):
    centres = np.array([[k * STEP + WIDTH / 2 - 0.5, LINES / 2 - 0.5] for k in range(3)])
    return adjust(3, cons, "homography", {0: np.eye(3)}, centres, np.full(3, LINES / 2), along_track=strips)


def _error_along(sol, errors, shifts, k, with_displacement):
    """Distance (px) between the solved and the true placement along strip k's centre line."""
    y = np.arange(0.0, LINES, 5.0)
    p = np.column_stack([np.full_like(y, k * STEP + WIDTH / 2), y])
    est = apply(sol.transforms[k], p) + (sol.displacements[k].at(y) if with_displacement else 0.0)
    return np.linalg.norm(est - (p + _error_at(errors, shifts, k, y)), axis=1)


def test_basis_is_a_partition_of_unity_and_the_gauge_removes_mean_and_trend():
    t = np.arange(LINES, dtype=np.float64)
    b = basis(np.linspace(-5, LINES + 5, 999), LINES, SPACING).toarray()
    assert np.allclose(b.sum(axis=1), 1.0) and b.shape[1] == n_coefficients(LINES, SPACING)
    for trend in (False, True):
        d = basis(t, LINES, SPACING) @ gauge_basis(LINES, SPACING, trend)
        assert np.abs(d.mean(axis=0)).max() < 1e-12
        if trend:
            assert np.abs(((t - t.mean())[:, None] * d).mean(axis=0)).max() < 1e-9
    assert is_strip(400, 1200, "auto") and not is_strip(400, 1199, "auto")
    assert is_strip(400, 400, "on") and not is_strip(400, 4000, "off")


def test_along_track_model_follows_drift_and_jitter_where_a_homography_cannot():
    errors, shifts = _errors()
    cons = _constraints(errors, shifts)
    plane = _solve(cons, None)
    assert plane.displacements == []  # no strip: the plane-only solver, as before
    assert np.percentile(_error_along(plane, errors, shifts, 1, False), 90) > 2.0
    strips = {f: AlongTrack(LINES, SPACING) for f in (1, 2)}
    sol = _solve(cons, strips)
    for k in (1, 2):  # every part of each strip, not just on average
        assert _error_along(sol, errors, shifts, k, True).max() < 0.5, k
    assert sol.displacements[0] is None  # the fixed anchor gets none
    curve = sol.displacements[1].curve()
    assert curve["max_px"] > 5 and len(curve["lines"]) == len(curve["dx_px"]) == len(curve["dy_px"])


def test_frames_without_drift_get_a_flat_displacement():
    errors, shifts = _errors()
    errors = [np.zeros((LINES, 2))] * 3  # shifts only
    sol = _solve(_constraints(errors, shifts), {f: AlongTrack(LINES, SPACING) for f in (1, 2)})
    for k in (1, 2):
        # within the 0.2 px matching noise, chained from the anchor: the spline does not chase it
        assert sol.displacements[k].curve()["max_px"] < 0.25, k
        assert _error_along(sol, errors, shifts, k, True).max() < 0.25, k


def test_a_strip_end_that_nothing_holds_levels_off_instead_of_carrying_the_jitter_on():
    from nacmosaic.adjust_alongtrack import held_lines

    # Strips 1 and 2 (LE/RE twins, overlapping everywhere) jitter 1 px RMS at periods of 300-1000
    # lines; the anchor holds strip 1 only up to line 3000, so past it the twins float together.
    held_to = 3000
    e = [pointing_error(LINES, PointingErrorConfig(drift_px=2, jitter_px=1.0, jitter_period_lines=(300, 1000),
                                                   seed=s)).total for s in (2, 12)]
    errors, shifts = [np.zeros((LINES, 2)), *e], [np.zeros(2), np.array([5.0, -3.0]), np.array([-4.0, 7.0])]
    cons = _constraints(errors, shifts)
    c0 = cons[0]
    keep = c0.points_i[:, 1] < held_to
    cons[0] = Constraint(0, 1, c0.points_i[keep], c0.points_j[keep], c0.lines_i[keep], c0.lines_j[keep])
    strips = {f: AlongTrack(LINES, SPACING) for f in (1, 2)}
    held = held_lines(cons, strips)
    # strip 2 is held through its twin, where the twin is held
    assert all(0 < held[f][0] < 50 and held_to - 100 < held[f][1] < held_to for f in (1, 2)), held
    sol = _solve(cons, strips)
    y = np.arange(0.0, LINES, 5.0)
    free = np.concatenate([_error_along(sol, errors, shifts, k, True)[y >= held_to] for k in (1, 2)])
    # measured: 1.00 px RMS (1.95 px max); carrying the last slope on (no tension): 2.52 (4.89)
    assert np.sqrt(np.mean(free ** 2)) < 1.5 and free.max() < 3.0


def _frame(tmp_path, width=64, height=240):
    """A north-up GeoTIFF whose pixels are the grid's (:data:`FRAME_TRANSFORM`)."""
    path = tmp_path / "strip.tif"
    yy, xx = np.mgrid[0:height, 0:width]
    img = (100 + 60 * np.sin(xx / 5.0) * np.cos(yy / 7.0)).astype(np.float32)
    with rasterio.open(path, "w", driver="GTiff", width=width, height=height, count=1, dtype="float32",
                       transform=FRAME_TRANSFORM) as ds:
        ds.write(img, 1)
    return open_frame(path), img


def test_displaced_pull_inverts_the_placement_and_samples_once(tmp_path):
    frame, img = _frame(tmp_path)
    grid = MosaicGrid(None, FRAME_TRANSFORM, 64, 240)
    coef = np.zeros((n_coefficients(240, 32.0), 2))
    coef[:, 0] = 1.5 * np.sin(np.arange(len(coef)) / 2.0)  # x shift varying along track
    coef[:, 1] = 0.8 * np.cos(np.arange(len(coef)) / 3.0)
    disp = Displacement(240, 32.0, coef)
    h = np.array([[1.0, 0.0, 2.0], [0.0, 1.0, -1.0], [0.0, 0.0, 1.0]])
    pull = DisplacedPull(np.linalg.inv(h), disp)
    gy, gx = np.mgrid[20:220, 8:56].astype(np.float64)
    sx, sy = pull.source(frame, grid, gx, gy)
    back = apply(h, np.column_stack([sx.ravel(), sy.ravel()])) + disp.at(sy.ravel())
    # the displacement is solved on a lattice and interpolated (LATTICE_TOLERANCE_PX, 0.01 px)
    assert np.abs(back - np.column_stack([gx.ravel(), gy.ravel()])).max() < 0.01 + 2e-4
    warped = warp_to_grid(frame, grid, 8, 20, 48, 200, pull=pull)
    assert np.allclose(warped.src_x, sx) and np.allclose(warped.src_y, sy)
    assert warped.valid.all() and np.isfinite(warped.values).all()


def test_displacement_picture():
    coef = np.zeros((n_coefficients(4000, SPACING), 2))
    coef[:, 0] = np.linspace(-3, 3, len(coef))
    pic = render_displacement(Displacement(4000, SPACING, coef), "strip.tif")
    assert pic.shape == (260, 640, 3) and pic.dtype == np.uint8
    red = (pic[..., 2] > 180) & (pic[..., 0] < 80)
    assert red.sum() > 300  # the dx curve is drawn


@pytest.mark.parametrize("mode", ["sideways"])
def test_bad_mode_is_a_parameter_error(mode):
    from nacbase.errors import ParameterError
    from nacmosaic.alongtrack import check_mode

    with pytest.raises(ParameterError):
        check_mode(mode)


def test_strip_pairs_keep_matches_along_a_bending_overlap():
    from nacmosaic.strip_pairs import estimate_pieces, local_rms
    from nacmosaic.transforms import estimate

    rng = np.random.default_rng(3)
    n = 1500
    p0 = np.column_stack([rng.uniform(300, 400, n), rng.uniform(0, LINES, n)])
    t = p0[:, 1] / LINES
    bend = np.column_stack([6 * np.sin(2 * np.pi * t), 4 * np.cos(3 * np.pi * t)])  # relative drift
    p1 = p0 + [3.0, -2.0] + bend + rng.normal(0, 0.2, p0.shape)
    bad = rng.random(n) < 0.1
    p1[bad] += rng.uniform(-30, 30, (bad.sum(), 2))
    _, one = estimate(p0, p1, "homography", threshold=1.0)
    h, local = estimate_pieces(p0, p1, "homography", threshold=1.0)
    good = ~bad & (np.linalg.norm(p1 - p0 - [3.0, -2.0] - bend, axis=1) < 0.8)
    assert one.sum() < 0.6 * good.sum()  # one plane transform keeps only part of the strip
    assert h is not None and (local & good).sum() > 0.95 * good.sum() and (local & bad).sum() < 0.02 * bad.sum()
    assert local_rms(p0[local], p1[local], "homography") < 0.35  # the noise, not the bend


def test_cli_words_a_bad_along_track_mode_with_its_flag(tmp_path):
    from typer.testing import CliRunner

    from nacmosaic.cli import app

    frame, _ = _frame(tmp_path)
    args = ["build", str(frame.path), "-o", str(tmp_path / "m.tif")]
    res = CliRunner().invoke(app, [*args, "--along-track", "sideways"])
    assert res.exit_code == 1 and "--along-track" in res.output, res.output
    res = CliRunner().invoke(app, [*args, "--knot-spacing", "0"])
    assert res.exit_code == 1 and "--knot-spacing" in res.output, res.output


def _strip_errors(report: dict) -> dict:
    """Per strip the RMS and the largest distance (grid px) between its built and its true
    placement, at its centre column every 4th line (as bench/bench_strips.py measures it)."""
    from rasterio.crs import CRS

    from nacmosaic.grid import frame_to_grid
    from synth.strip_truth import load_truth

    g = report["grid"]
    off = g["offset_in_working_grid"]
    grid = MosaicGrid(CRS.from_wkt(report["crs"]), Affine(*g["transform"]) @ Affine.translation(-off[0], -off[1]), 1, 1)
    out = {}
    for row in report["frames"]:
        frame, truth = open_frame(row["file"]), load_truth(row["file"])
        ys = np.arange(0, frame.height, 4.0)
        pts = np.column_stack([np.full_like(ys, frame.width / 2), ys])
        est = apply(np.array(row["correction_grid_px"]), frame_to_grid(frame, grid, pts))
        if "along_track" in row:
            a = row["along_track"]
            est = est + Displacement(a["frame_lines"], a["knot_spacing_lines"], np.array(a["coefficients_px"])).at(ys)
        gx, gy = grid.map_to_pixel(*truth.true_map(pts).T)
        e = np.linalg.norm(est - np.column_stack([gx, gy]), axis=1)
        out[row["name"]] = (float(np.sqrt(np.mean(e ** 2))), float(e.max()))
    return out


@pytest.mark.slow  # about a minute: three rendered strips, two builds with the learned matcher
def test_build_follows_the_drift_of_simulated_strips(tmp_path):
    from nacmosaic.build import BuildConfig, build_mosaic
    from nacmosaic.register import RegistrationConfig
    from synth.strip import StripConfig, write_strip

    paths = []
    # The anchor s0 has no pointing error, so the truth is absolute. Four drift harmonics over
    # 2000 lines bend far faster than over a real strip's 52,224: knots every 256 lines.
    for k, az in enumerate((0.0, 0.0, 30.0)):
        err = PointingErrorConfig(drift_px=0.0 if k == 0 else 4.0, jitter_px=0.0 if k == 0 else 0.3,
                                  jitter_period_lines=(1200.0, 2400.0), seed=k)
        cfg = StripConfig(width=320, lines=2000, offset_x_m=k * 112.0, sun_azimuth_deg=az, sun_elevation_deg=15.0,
                          error=err, dem_seed=4, shadow_reach_px=64, block_lines=512)
        paths.append(tmp_path / f"s{k}.tif")
        write_strip(paths[-1], cfg)
    errors = {}
    for mode in ("off", "auto"):
        out = tmp_path / mode / "m.tif"
        out.parent.mkdir()
        config = BuildConfig(anchor="s0.tif", knot_spacing_lines=256.0, registration=RegistrationConfig(along_track=mode))
        report = build_mosaic(paths, out, config)
        errors[mode] = _strip_errors(report)
    assert all("along_track" in f for f in report["frames"][1:]) and "along_track" not in report["frames"][0]
    assert len(report["along_track"]["plots"]) == 2 and all(Path(p).is_file() for p in report["along_track"]["plots"])
    for name in ("s1.tif", "s2.tif"):
        (rms_off, max_off), (rms_on, max_on) = errors["off"][name], errors["auto"][name]
        # measured: off 1.35 / 1.26 px RMS (3.3 px max), along track 0.32 / 0.69 px RMS (1.0 / 1.8
        # px max; 0.25 / 0.62 before the tension prior: no match holds the last ~290 lines, and
        # this drift bends 3.5 times faster than a real strip's, so levelling off costs there);
        # what is left sits mostly in those ends and in s2's cross-sun pair
        assert max_off > 2.0 and rms_on < 0.75 and rms_on < 0.6 * rms_off and max_on < 0.6 * max_off, errors


def test_strip_refinement_windows_tile_the_whole_overlap_ends_included():
    from nacmosaic.strip_pairs import refine_window_count, window_centres

    size, rng = 384, np.random.default_rng(5)
    # A north-up LE/RE band 64 px wide, x drifting by 0.01 px per line, whose coarse inliers
    # cover only its middle half (the ends in shadow at the working resolution, say).
    box = (600, 0, 860, LINES + 400)
    y = rng.uniform(1100, 3300, 300)
    anchors = np.column_stack([700 + 0.01 * y + rng.uniform(0, 64, len(y)), y])
    c = window_centres(box, anchors, size)
    assert len(c) == refine_window_count(box, size) == int(np.ceil((LINES + 400) / size))
    starts, ends = c[:, 1] - size / 2, c[:, 1] + size / 2
    # no gap anywhere: every line of the box, ends included, lies in a window (so every knot span
    # of any spacing gets matches wherever the band is lit), with no more overlap than it takes
    assert starts[0] == box[1] and ends[-1] == box[3] and np.all(starts[1:] <= ends[:-1])
    assert np.all(ends[:-1] - starts[1:] < size / (len(c) - 1))
    # across the band, windows follow it where the anchors are and its fitted line beyond them
    assert np.all(np.abs(c[:, 0] - (732 + 0.01 * c[:, 1])) < 12), c
    # a long overlap along x (a strip pair crossing the grid's rows) is tiled along x
    x = rng.uniform(0, 3000, 200)
    c2 = window_centres((0, 100, 3000, 700), np.column_stack([x, 200 + 0.1 * x]), size)
    assert np.allclose(c2[[0, -1], 0], [size / 2, 3000 - size / 2]) and np.all(np.abs(c2[:, 1] - 200 - 0.1 * c2[:, 0]) < 25)


def test_a_strip_window_refines_no_fewer_matches_than_its_pair_keeps():
    from nacbase.errors import ParameterError
    from nacmosaic.register import RegistrationConfig
    from nacmosaic.strip_pairs import POINTS_PER_WINDOW, STRIP_WINDOW_MATCHES

    RegistrationConfig(strip_window_matches=STRIP_WINDOW_MATCHES).validate()
    RegistrationConfig(strip_window_matches=None).validate()
    with pytest.raises(ParameterError) as err:
        RegistrationConfig(strip_window_matches=POINTS_PER_WINDOW - 1).validate()
    assert err.value.parameter == "strip_window_matches"


@pytest.mark.slow  # about 40 s: two rendered 400 x 4000 strips, one build with the learned matcher
def test_refinement_along_a_narrow_le_re_overlap_holds_the_strip_ends(tmp_path):
    """An LE/RE pair (64 px overlap) whose RE strip drifts 6 px and jitters 1 px RMS at periods
    of 1000-3000 lines, the LE error-free (the anchor): the build places the RE strip within
    0.5 px RMS over its whole length and in its first and last tenth of lines separately.
    Measured before the refinement windows tiled strip overlaps (they sat on spread coarse
    inliers and a square window on the band was skipped as under a fifth covered, so the pair
    kept only its coarse matches): 0.63 px RMS, first / middle / last tenth 0.33 / 0.64 / 0.78,
    1.17 px max; after: 0.23, 0.27 / 0.23 / 0.20, 0.49 px max."""
    report = _build_le_re(tmp_path, drift_px=6.0, jitter_px=1.0, seeds=(1, 2), dem_seed=7)
    assert "along_track" in report["frames"][1] and report["pairs"][0]["accepted"]
    per_line = _line_errors(report["frames"][1], report)
    tenth = len(per_line) // 10
    rms = lambda e: float(np.sqrt(np.mean(e ** 2)))  # noqa: E731
    found = (rms(per_line), rms(per_line[:tenth]), rms(per_line[-tenth:]))
    assert max(found) < 0.5, found


@pytest.mark.slow  # about 35 s: two rendered 400 x 4000 strips, one build with the learned matcher
def test_an_le_re_pair_bending_by_tens_of_pixels_holds_on_its_first_registration(tmp_path):
    """An LE/RE pair whose RE strip drifts 30 px (a shape 11.6 px from any straight line: what a
    full-length NAC strip's drift does over 52,224 lines): the pair's single transform sends
    refinement windows pixels off their match. Before each window was warped by the local fit
    of the coarse matches near it, the first registration failed and only the dense retry
    (4 grid shifts, 126 s for the test) rescued it here (at full size it failed too); now the
    first holds (3457 matches, 35 s) and places the RE strip at 0.47 px RMS (the dense retry's
    twice as many matches: 0.32)."""
    report = _build_le_re(tmp_path, drift_px=30.0, jitter_px=0.5, seeds=(0, 2), dem_seed=11)
    pair = report["pairs"][0]
    assert pair["accepted"] and pair["grid_shifts"] == 1, pair  # 1: the plain matcher, no dense retry
    per_line = _line_errors(report["frames"][1], report)
    assert float(np.sqrt(np.mean(per_line ** 2))) < 0.75


def _build_le_re(tmp_path: Path, drift_px: float, jitter_px: float, seeds: tuple[int, int], dem_seed: int) -> dict:
    """Render an LE/RE pair of 400 x LINES strips overlapping by 64 px, the LE error-free (the
    anchor), the RE with ``drift_px`` of drift and ``jitter_px`` RMS jitter at 1000-3000-line
    periods, and build it; returns the build report."""
    from nacmosaic.build import BuildConfig, build_mosaic
    from synth.strip import StripConfig, write_strip

    width, overlap = 400, 64
    paths = []
    for k in range(2):
        err = PointingErrorConfig(drift_px=0.0 if k == 0 else drift_px, jitter_px=0.0 if k == 0 else jitter_px,
                                  jitter_period_lines=(1000.0, 3000.0), seed=seeds[k])
        cfg = StripConfig(width=width, lines=LINES, offset_x_m=k * (width - overlap) * 0.5, sun_azimuth_deg=0.0,
                          sun_elevation_deg=15.0, error=err, dem_seed=dem_seed, shadow_reach_px=64)
        paths.append(tmp_path / f"{'LR'[k]}E.tif")
        write_strip(paths[-1], cfg)
    return build_mosaic(paths, tmp_path / "m.tif", BuildConfig(anchor="LE.tif"))


def _line_errors(row: dict, report: dict) -> np.ndarray:
    """RMS over 10 / 50 / 90 % across of a built strip's distance (grid px) from its truth, every
    4th line (as bench/bench_strips.py measures it)."""
    from rasterio.crs import CRS

    from nacmosaic.grid import frame_to_grid
    from synth.strip_truth import load_truth

    g = report["grid"]
    off = g["offset_in_working_grid"]
    grid = MosaicGrid(CRS.from_wkt(report["crs"]), Affine(*g["transform"]) @ Affine.translation(-off[0], -off[1]), 1, 1)
    frame, truth = open_frame(row["file"]), load_truth(row["file"])
    a = row["along_track"]
    ys = np.arange(0, frame.height, 4.0)
    d = Displacement(a["frame_lines"], a["knot_spacing_lines"], np.array(a["coefficients_px"])).at(ys)
    errs = []
    for share in (0.1, 0.5, 0.9):
        pts = np.column_stack([np.full_like(ys, share * (frame.width - 1)), ys])
        est = apply(np.array(row["correction_grid_px"]), frame_to_grid(frame, grid, pts)) + d
        gx, gy = grid.map_to_pixel(*truth.true_map(pts).T)
        errs.append(np.linalg.norm(est - np.column_stack([gx, gy]), axis=1))
    return np.sqrt(np.mean(np.square(errs), axis=0))


def test_plot_folder_obeys_overwrite_and_is_replaced_whole(tmp_path):
    from nacbase.errors import OutputError
    from nacmosaic.alongtrack_plot import check_plots_dir, plots_dir, write_displacement_plots
    from nacmosaic.build import BuildConfig, build_mosaic
    from nacmosaic.report import BuildRecord
    from nacmosaic.solve import Solution

    frame, _ = _frame(tmp_path)
    out = tmp_path / "m.tif"
    folder = plots_dir(out)
    folder.mkdir()
    (folder / "old_frame.png").write_bytes(b"an earlier build's picture")
    with pytest.raises(OutputError, match="--overwrite"):
        build_mosaic([frame.path], out, BuildConfig())  # refused before any work
    assert check_plots_dir(out, overwrite=True) == folder
    stale = tmp_path / ".m.alongtrack.k3x9_q2z"  # what a killed run left
    stale.mkdir()
    coef = np.zeros((n_coefficients(240, 32.0), 2))
    coef[:, 0] = np.linspace(-1, 1, len(coef))
    record = BuildRecord([frame.path], out, BuildConfig(overwrite=True), "sift", frames=[frame])
    record.solution = Solution([np.eye(3)], [[0]], [0], 0, {}, "", [Displacement(240, 32.0, coef)])
    paths = write_displacement_plots(record, out)
    assert paths == [folder / "strip.png"] and sorted(p.name for p in folder.iterdir()) == ["strip.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.alongtrack", "strip.tif"]  # nothing hidden left
    record.solution.displacements = [None]  # a build without strips: the old pictures are not of it
    assert write_displacement_plots(record, out) == [] and not folder.exists()
    folder.with_suffix(".alongtrack").write_text("not a folder")
    with pytest.raises(OutputError, match="not a folder"):
        check_plots_dir(out, overwrite=True)


def test_affine_fit_error_counts_a_strips_displacement(tmp_path):
    from nacmosaic.report import final_geotransform

    frame, _ = _frame(tmp_path)
    grid = MosaicGrid(None, FRAME_TRANSFORM, 64, 240)
    h = np.array([[1.0, 0.0, 2.0], [0.0, 1.0, -1.0], [0.0, 0.0, 1.0]])
    aff, dev = final_geotransform(frame, grid, h)
    assert dev < 1e-9 and np.allclose((aff.c, aff.f), (FRAME_TRANSFORM.c + 2.0, FRAME_TRANSFORM.f + 1.0))
    coef = np.zeros((n_coefficients(240, 32.0), 2))
    coef[:, 0] = 1.5 * np.sin(np.arange(len(coef)) / 2.0)
    disp = Displacement(240, 32.0, coef)
    aff_d, dev_d = final_geotransform(frame, grid, h, disp)
    per_line = np.abs(disp.at(np.arange(240.0))[:, 0])
    assert aff_d == aff and abs(dev_d - per_line.max()) < 0.05, (dev_d, per_line.max())  # was 0 before


def test_displaced_pull_on_a_lattice_matches_the_per_pixel_solve(tmp_path):
    """Compositing solves the displacement on a lattice (every 8th pixel here) and interpolates:
    within LATTICE_TOLERANCE_PX of solving at every pixel, for drift plus 1 px jitter at a
    300-line period on 64-line knots."""
    from nacmosaic.alongtrack import LATTICE_TOLERANCE_PX, INVERSE_TOLERANCE_PX

    frame, _ = _frame(tmp_path, width=300, height=2000)
    grid = MosaicGrid(None, FRAME_TRANSFORM, 300, 2000)
    lines = np.arange(2000, dtype=np.float64)
    true = np.column_stack([6.0 * lines / 2000 + np.sin(2 * np.pi * lines / 300), np.cos(2 * np.pi * lines / 450)])
    disp = Displacement(2000, 64.0, np.linalg.lstsq(basis(lines, 2000, 64.0).toarray(), true, rcond=None)[0])
    h = np.array([[1.0, 0.002, 3.0], [-0.001, 1.0, -2.0], [1e-7, 0.0, 1.0]])
    pull = DisplacedPull(np.linalg.inv(h), disp)
    assert pull.lattice_step == 8
    gy, gx = np.mgrid[100:1900, 20:280].astype(np.float64)
    sx, sy = pull.source(frame, grid, gx, gy)
    d_exact = pull.displacement_at(frame, grid, gx, gy)
    ex = np.linalg.inv(h) @ np.stack([gx - d_exact[..., 0], gy - d_exact[..., 1], np.ones_like(gx)]).reshape(3, -1)
    err = np.hypot(sx.ravel() - ex[0] / ex[2], sy.ravel() - ex[1] / ex[2])
    assert 0 < err.max() < LATTICE_TOLERANCE_PX + INVERSE_TOLERANCE_PX
    back = apply(h, np.column_stack([sx.ravel(), sy.ravel()])) + disp.at(sy.ravel())
    assert np.abs(back - np.column_stack([gx.ravel(), gy.ravel()])).max() < LATTICE_TOLERANCE_PX + 2 * INVERSE_TOLERANCE_PX
    # across the strip's first line, where D stops bending (it holds its end value beyond), the
    # lattice's check finds the kink and solves finer there: still within the tolerance
    gy, gx = np.mgrid[-60:200, 20:280].astype(np.float64)
    sx, sy = pull.source(frame, grid, gx, gy)
    ex, ey = pull._exact(frame, grid, gx, gy)
    assert pull._on_lattice(frame, grid, gx, gy, 8) is None  # the check catches the kink at 8 px
    assert np.hypot(sx - ex, sy - ey).max() <= LATTICE_TOLERANCE_PX


def test_a_strip_windows_local_transform_follows_the_bend_one_transform_misses():
    from nacmosaic.strip_pairs import local_transform
    from nacmosaic.transforms import fit

    rng = np.random.default_rng(4)
    n = 3000
    lines = 50000.0
    # coarse inliers along a 60 px LE/RE band bending by tens of pixels over a full-length strip
    p0 = np.column_stack([rng.uniform(300, 360, n), rng.uniform(0, lines, n)])

    def bend(y):
        t = y / lines
        return np.column_stack([25 * np.sin(2 * np.pi * t), 15 * np.cos(3 * np.pi * t)])

    p1 = p0 + [3.0, -2.0] + bend(p0[:, 1]) + rng.normal(0, 0.5, p0.shape)
    one = fit(p0, p1, "homography")
    centres = np.column_stack([np.full(40, 330.0), np.linspace(500, lines - 500, 40)])
    truth = centres + [3.0, -2.0] + bend(centres[:, 1])
    local = np.array([apply(local_transform(p0, p1, c, 1, "homography", one), c[None])[0] for c in centres])
    assert np.abs(local - truth).max() < 1.0
    assert np.abs(apply(one, centres) - truth).max() > 10.0  # where the pair's one transform sends a window
    # too few points for a piece: the fallback
    assert local_transform(p0[:5], p1[:5], centres[0], 1, "homography", one) is one
