"""The strip simulator (issue 20, item 1): an edgeless DEM, the pointing error, strips written by
``nacmosaic synth strip`` and their truth. Strips are small (a few hundred samples and lines)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import rasterio
from typer.testing import CliRunner

from nacbase.geo import map_to_pixel_centre
from nacmosaic.cli import app
from synth.dem import generate_dem
from synth.dem_tiles import TiledDem
from synth.pointing import PointingErrorConfig, pointing_error
from synth.render import Sun, render_ortho
from synth.strip_truth import load_truth

PIXEL_M = 0.5
# Block of lines compared against a fresh render: short against the shortest jitter period.
BLOCK = (200, 264)


def _slopes(h: np.ndarray) -> np.ndarray:
    gy, gx = np.gradient(h.astype(np.float64), PIXEL_M)
    return np.hypot(gx, gy)


def _strip(path, *args: str) -> None:
    res = CliRunner().invoke(app, ["synth", "strip", "--out", str(path), "--overwrite", *args])
    assert res.exit_code == 0, res.output


def _shift(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(dx, dy) pixels such that ``b(x) ~ a(x + d)``, by phase correlation."""
    win = cv2.createHanningWindow(a.shape[::-1], cv2.CV_64F)
    (dx, dy), _ = cv2.phaseCorrelate(a.astype(np.float64), b.astype(np.float64), win)
    return -np.array([dx, dy])


def test_tiled_dem_windows_agree_and_slopes_match_generate_dem():
    dem = TiledDem(seed=5)
    a = dem.heights(0, 0, 384, 512)
    b = dem.heights(100, 200, 384, 384)  # overlaps a in rows 100-383, cols 200-511
    assert np.abs(a[100:, 200:] - b[:284, :312]).max() < 0.01  # metres
    # The 99th percentile (the median follows the regional slope of whatever large crater the
    # window sits in, which a map this small from generate_dem cannot have).
    ours = np.percentile(_slopes(a), 99)
    ref = np.percentile(_slopes(generate_dem((384, 512), PIXEL_M, seed=5, config="nac", crs=None).heights), 99)
    assert 0.5 * ref < ours < 1.5 * ref, (ours, ref)
    assert _slopes(a).max() < 6.0  # no spikes (the defect reached 36 m/m)


def test_pointing_error_statistics():
    cfg = PointingErrorConfig(drift_px=12.0, jitter_px=1.5, jitter_period_lines=(300.0, 3000.0), seed=3)
    err = pointing_error(6000, cfg)
    assert np.hypot(*err.drift.T).max() == pytest.approx(12.0)
    assert np.sqrt(np.mean(np.sum(err.jitter ** 2, axis=1))) == pytest.approx(1.5)
    assert np.all((err.jitter_periods >= 300.0) & (err.jitter_periods <= 3000.0))
    # The drift is smooth: its line-to-line change stays far below the jitter's.
    assert np.abs(np.diff(err.drift, 2, axis=0)).max() < 1e-4
    # The jitter's strongest period lies in the configured range.
    power = np.abs(np.fft.rfft(err.jitter[:, 0])) ** 2
    period = 6000 / (1 + np.argmax(power[1:]))
    assert 250.0 <= period <= 3500.0


@pytest.mark.slow  # about 8 s: two strips, each block's DEM window grown by the shadow reach
def test_strip_truth_matches_image_and_overlap(tmp_path):
    a_path, b_path = tmp_path / "a.tif", tmp_path / "b.tif"
    common = ["--width", "192", "--lines", "400", "--drift-px", "6", "--jitter-px", "1", "--dem-seed", "2",
              "--azimuth", "90", "--elevation", "20"]
    _strip(a_path, *common, "--seed", "1")
    _strip(b_path, *common, "--seed", "2", "--offset-x-m", "32", "--offset-y-m", "20")
    ta, tb = load_truth(a_path), load_truth(b_path)
    with rasterio.open(a_path) as ds:
        img_a = ds.read(1).astype(np.float64)
        assert ds.transform == ta.nominal_transform  # the georeferencing does not know the error
    with rasterio.open(b_path) as ds:
        img_b = ds.read(1).astype(np.float64)
    assert np.mean(img_a == 0) < 0.2 and img_a.std() > 20  # lit terrain, not black with specks

    # A block of A against a fresh render of the DEM on the nominal grid: shifted by the truth.
    y0, y1 = BLOCK
    dem = TiledDem(seed=2)
    pad = 16
    heights = dem.heights(y0 - pad, -pad, y1 - y0 + 2 * pad, 192 + 2 * pad)
    fresh = render_ortho(heights, PIXEL_M, Sun(90.0, 20.0), bounce=0.05).radiance[pad:-pad, pad:-pad]
    expected = ta.error[y0:y1].mean(axis=0)
    assert np.abs(_shift(fresh, img_a[y0:y1]) - expected).max() < 0.2, (_shift(fresh, img_a[y0:y1]), expected)

    # Where A's truth puts a block of A on the ground, B's truth says where B shows it.
    ys, xs = np.mgrid[y0:y1, 80:176].astype(np.float64)
    ground = ta.true_map(np.stack([xs.ravel(), ys.ravel()], axis=1))
    nominal_b = map_to_pixel_centre(tb.nominal_transform, ground)
    pts_b = nominal_b.copy()
    for _ in range(5):  # invert B's error: image point p shows nominal p + e(p_y)
        pts_b = nominal_b - tb.error[np.clip(np.round(pts_b[:, 1]).astype(int), 0, 399)]
    pts_b = nominal_b - np.stack([np.interp(pts_b[:, 1], np.arange(400), tb.error[:, k]) for k in (0, 1)], axis=1)
    warped = cv2.remap(img_b.astype(np.float32), pts_b[:, 0].reshape(xs.shape).astype(np.float32),
                       pts_b[:, 1].reshape(xs.shape).astype(np.float32), cv2.INTER_CUBIC)
    block_a = img_a[y0:y1, 80:176]  # B (64 px east) shows these at columns 16-112
    assert np.abs(_shift(block_a, warped)).max() < 0.2
    # Read noise is independent between strips: compare the ground, not the noise.
    smooth = [cv2.GaussianBlur(im.astype(np.float32), (0, 0), 2.0) for im in (block_a, warped)]
    assert np.corrcoef(smooth[0].ravel(), smooth[1].ravel())[0, 1] > 0.8

    # No repetition: a patch of A is found in itself but nowhere far along the strip.
    patch = img_a[20:84, 64:128].astype(np.float32)
    assert cv2.matchTemplate(img_a[:120].astype(np.float32), patch, cv2.TM_CCOEFF_NORMED).max() > 0.99
    assert cv2.matchTemplate(img_a[200:].astype(np.float32), patch, cv2.TM_CCOEFF_NORMED).max() < 0.5
