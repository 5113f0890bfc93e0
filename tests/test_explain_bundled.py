"""``nacmosaic explain`` with the bundled model and no checkpoint: the torch model rebuilt from the
ONNX graphs shows the coarse cross-attention of every layer; without torch, the confidence row only.

Input: a small orthographic render of a procedural DEM, written as a GeoTIFF in tmp_path and
explained against itself (an identical pair: the true cell of every query is the query cell).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio
from affine import Affine

pytest.importorskip("torch")

from nacmosaic.match.files import read_raster  # noqa: E402
from nacmosaic.match.loftr_onnx import LoftrOnnxMatcher  # noqa: E402
from nacmosaic.match.loftr_prepare import prepare_pair  # noqa: E402
from nacmosaic.match.options import LoftrOptions  # noqa: E402
from synth.dem import generate_dem  # noqa: E402
from synth.render import Sun, render_ortho  # noqa: E402
from training.explain import COARSE_STRIDE, explain  # noqa: E402
from training.explain_figure import FIGURE_DPI, PANEL_HEIGHT_INCHES, panel_layout, panel_width  # noqa: E402

#: render size (rows, cols) in pixels: 16 x 20 coarse cells, enough texture for a confident row
RENDER_HW = (128, 160)
#: query point (x, y) full-resolution pixels: on coarse cell (col 10, row 8), away from the border
QUERY = (80.0, 64.0)
#: |torch - ONNX| the rebuilt model's confidence row must stay within (the issue's figure)
CONF_AGREEMENT = 1e-4


def write_render(path: Path) -> Path:
    """An 8-bit render of a 10 m/px highlands DEM, sun 135 deg azimuth, 30 deg elevation."""
    dem = generate_dem(RENDER_HW, 10.0, seed=3)
    image = render_ortho(dem.heights, 10.0, Sun(135.0, 30.0)).image
    with rasterio.open(path, "w", driver="GTiff", width=image.shape[1], height=image.shape[0], count=1,
                       dtype=image.dtype, transform=Affine(10.0, 0, 0.0, 0, -10.0, 0.0)) as ds:
        ds.write(image[None])
    return path


@pytest.fixture(scope="module")
def explained(tmp_path_factory):
    """(render path, figure path, explain's result) for QUERY on the render against itself."""
    folder = tmp_path_factory.mktemp("explain_bundled")
    render = write_render(folder / "render.tif")
    out = folder / "attn.png"
    return render, out, explain(render, render, QUERY, out, top=5)


def test_bundled_explain_draws_every_cross_layer_rebuilt_from_onnx(explained):
    render, out, res = explained
    assert "rebuilt in torch from its ONNX graphs" in res["weights"] and res["seconds_rebuild"] > 0
    titles = res["maps"]
    attention = [t for t in titles if t.startswith("cross-attention")]
    assert len(attention) == 2 and titles[-1].startswith("coarse confidence row")  # lite: two cross layers
    assert "coarse layer 1" in attention[0] and "coarse layer 3" in attention[1]
    # the picture holds A and one panel per row: 2 x 2 panels for a landscape render
    picture = cv2.imread(str(out))
    rows, cols = panel_layout(1 + len(titles), panel_width(RENDER_HW))
    assert (rows, cols) == (2, 2)
    assert picture.shape[1] == round(cols * panel_width(RENDER_HW) * FIGURE_DPI)
    assert picture.shape[0] > round(rows * PANEL_HEIGHT_INCHES * FIGURE_DPI)
    for title in attention:
        row = res["rows"][title]
        assert row.shape == (res["grid"][0] * res["grid"][1],)
        assert np.all(row >= 0) and abs(row.sum() - 1.0) < 1e-6


def test_rebuilt_confidence_row_equals_onnx_and_peaks_on_the_true_cell(explained):
    render, _, res = explained
    col, row = res["query_cell"]
    assert (col * COARSE_STRIDE, row * COARSE_STRIDE) == QUERY
    # the ONNX row computed here, apart from explain's own check
    matcher = LoftrOnnxMatcher(None, LoftrOptions())
    image = read_raster(render)
    pair = prepare_pair(image.data, image.data, image.mask, image.mask, stride=COARSE_STRIDE)
    onnx_row = matcher.coarse_confidence(pair, row * pair.grid[1] + col)
    torch_row = res["rows"][res["maps"][-1]]
    assert np.abs(torch_row - onnx_row).max() <= CONF_AGREEMENT
    assert res["conf_difference"] <= CONF_AGREEMENT
    # identical pair: the confidence row's peak is the query cell itself
    assert int(np.argmax(torch_row)) == row * pair.grid[1] + col


def test_explain_without_torch_says_confidence_only(tmp_path):
    """A process where ``import torch`` fails (as in an install without the train extra) still
    writes the figure, with the ONNX confidence row only, and says why in one log line."""
    render = write_render(tmp_path / "render.tif")
    out = tmp_path / "conf.png"
    script = ("import sys; sys.modules['torch'] = None\n"
              "from nacmosaic.cli import main\n"
              f"sys.argv = ['nacmosaic', 'explain', {str(render)!r}, {str(render)!r}, '--point', '80,64', "
              f"'-o', {str(out)!r}]\n"
              "main()\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    note = [line for line in proc.stderr.splitlines() if "confidence only" in line]
    assert len(note) == 1 and "torch is not installed" in note[0], proc.stderr
    picture = cv2.imread(str(out))
    assert picture.shape[1] == round(2 * panel_width(RENDER_HW) * FIGURE_DPI)  # A and the confidence only
