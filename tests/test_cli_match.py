"""``nacmosaic match`` / ``eval`` / ``explain`` through typer's CliRunner on files written in tmp_path."""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio
from affine import Affine
from typer.testing import CliRunner

from nacmosaic.cli import app
from nacmosaic.match.files import read_matches_csv, read_raster
from test_match import SHIFT, build_patch_model, shifted_pair

runner = CliRunner()


def write_tif(path: Path, array: np.ndarray, nodata=None) -> Path:
    arr = array if array.ndim == 3 else array[None]
    with rasterio.open(path, "w", driver="GTiff", width=arr.shape[2], height=arr.shape[1], count=arr.shape[0],
                       dtype=arr.dtype, transform=Affine(2.0, 0, 1000.0, 0, -2.0, 5000.0), nodata=nodata) as ds:
        ds.write(arr)
    return path


@pytest.fixture(scope="module")
def patch_model(tmp_path_factory) -> Path:
    return build_patch_model(tmp_path_factory.mktemp("model"))


@pytest.fixture()
def upsampled_pair(tmp_path):
    """A 2x-upsampled 16-bit pair: full-resolution shift = 2 * SHIFT."""
    im0, im1 = shifted_pair()
    up = [cv2.resize(im, None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR) for im in (im0, im1)]
    return [write_tif(tmp_path / f"frame{k}.tif", (u * 3000 + 100).astype(np.uint16)) for k, u in enumerate(up)]


def run(*args):
    """(result, lines): the printed lines, or for a failure the one-line error the CLI reports
    (the library error's message when the runner caught it before printing)."""
    result = runner.invoke(app, [str(a) for a in args])
    text = result.output.strip()
    if result.exit_code != 0 and result.exception is not None and not isinstance(result.exception, SystemExit):
        import click

        from nacbase.errors import NacMosaicError

        assert isinstance(result.exception, (NacMosaicError, click.ClickException)), repr(result.exception)
        text = str(result.exception.message if hasattr(result.exception, "message") else result.exception)
    return result, text.splitlines()


def test_match_writes_full_resolution_csv(patch_model, upsampled_pair, tmp_path):
    a, b = upsampled_pair
    out, plot = tmp_path / "m.csv", tmp_path / "pair.png"
    result, _ = run("match", a, b, "-o", out, "--model", patch_model, "--max-size", 192, "--plot", plot)
    assert result.exit_code == 0, result.output
    assert out.read_text().splitlines()[0] == "x0,y0,x1,y1,confidence"
    m = read_matches_csv(out)
    assert len(m) > 100
    err = np.linalg.norm(m.points1 - m.points0 - 2 * np.asarray(SHIFT), axis=1)
    assert np.mean(err < 1.0) > 0.9
    # the file is 384 px wide, read decimated to 192: working cell 8c is full-resolution 16c + 0.5
    assert np.allclose((m.points0 - 0.5) % 16, 0.0)
    picture = cv2.imread(str(plot))
    assert picture is not None and picture.shape[1] > 2 * 192
    # outputs are never overwritten silently
    result, lines = run("match", a, b, "-o", out, "--model", patch_model)
    assert result.exit_code == 1 and "already exists" in lines[-1] and len(lines) == 1
    # --all-matches keeps what the coherence filter dropped (by default): a superset
    raw_csv = tmp_path / "raw.csv"
    result, _ = run("match", a, b, "-o", raw_csv, "--model", patch_model, "--max-size", 192, "--all-matches")
    assert result.exit_code == 0, result.output
    raw = read_matches_csv(raw_csv)
    assert len(raw) > len(m) and {tuple(p) for p in m.points0} < {tuple(p) for p in raw.points0}
    # two-way fine refinement: same image0 points, the shift still recovered
    two = tmp_path / "m2.csv"
    result, _ = run("match", a, b, "-o", two, "--model", patch_model, "--max-size", 192, "--two-way-fine",
                    "--all-matches")
    assert result.exit_code == 0, result.output
    m2 = read_matches_csv(two)
    assert np.array_equal(m2.points0, raw.points0)
    assert np.mean(np.linalg.norm(m2.points1 - m2.points0 - 2 * np.asarray(SHIFT), axis=1) < 1.0) > 0.9
    result, lines = run("match", a, b, "-o", tmp_path / "s.csv", "--matcher", "sift", "--two-way-fine")
    assert result.exit_code == 1 and "--two-way-fine applies to LoFTR matchers" in lines[-1] and len(lines) == 1
    # --max-fine-std keeps a strict subset (the patch model's std: median 0.02, up to 0.65)
    sharp = tmp_path / "sharp.csv"
    result, _ = run("match", a, b, "-o", sharp, "--model", patch_model, "--max-size", 192, "--max-fine-std", 0.1,
                    "--all-matches")
    assert result.exit_code == 0, result.output
    kept = {tuple(p) for p in read_matches_csv(sharp).points0}
    assert 0 < len(kept) < len(raw) and kept < {tuple(p) for p in raw.points0}
    for bad, why in ((["--model", patch_model, "--max-fine-std", 0], "must be positive"),
                     (["--matcher", "sift", "--max-fine-std", 0.9], "--max-fine-std applies to LoFTR matchers"),
                     (["--matcher", "sift", "--threshold", 0.3], "--threshold applies to LoFTR matchers")):
        result, lines = run("match", a, b, "-o", tmp_path / "bad.csv", *bad)
        assert result.exit_code == 1 and why in lines[-1] and len(lines) == 1


def test_match_grid_shifts(patch_model, upsampled_pair, tmp_path):
    """--grid-shifts 4 pools the 8 px grid's matches with those of its three half-cell shifts: in the
    file's pixels (read at half size) every 8 px instead of every 16."""
    a, b = upsampled_pair
    counts = {}
    for n in (1, 4):
        out = tmp_path / f"g{n}.csv"
        result, _ = run("match", a, b, "-o", out, "--model", patch_model, "--max-size", 192, "--all-matches",
                        "--grid-shifts", n)
        assert result.exit_code == 0, result.output
        m = read_matches_csv(out)
        counts[n] = len(m)
        assert np.allclose((m.points0 - 0.5) % (16 // (2 if n == 4 else 1)), 0.0)
    assert 3.5 * counts[1] <= counts[4] <= 4.5 * counts[1]
    for bad, why in ((["--model", patch_model, "--grid-shifts", 3], "must be 1, 2 or 4"),
                     (["--matcher", "sift", "--grid-shifts", 2], "--grid-shifts applies to LoFTR matchers")):
        result, lines = run("match", a, b, "-o", tmp_path / "bad.csv", *bad)
        assert result.exit_code == 1 and why in lines[-1] and len(lines) == 1


def test_match_sift_on_png(tmp_path):
    im0, im1 = shifted_pair(240, 320)
    paths = []
    for k, im in enumerate((im0, im1)):
        p = tmp_path / f"f{k}.png"
        cv2.imwrite(str(p), np.round(im * 255).astype(np.uint8))
        paths.append(p)
    out = tmp_path / "sift.csv"
    result, _ = run("match", *paths, "-o", out, "--matcher", "sift")
    assert result.exit_code == 0, result.output
    m = read_matches_csv(out)
    assert len(m) > 20
    assert np.mean(np.linalg.norm(m.points1 - m.points0 - np.asarray(SHIFT), axis=1) < 1.0) > 0.9


def test_reading_a_png_warns_about_nothing(tmp_path):
    """A PNG has no geotransform; matching does not need one, so rasterio's warning is not shown."""
    p = tmp_path / "plain.png"
    cv2.imwrite(str(p), np.full((40, 48), 128, np.uint8))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        image = read_raster(p)
    assert image.data.shape == (40, 48) and image.mask.all()


def test_band_choice_and_errors(patch_model, tmp_path):
    im0, _ = shifted_pair()
    three = write_tif(tmp_path / "multi.tif", np.stack([(im0 * 1000).astype(np.uint16)] * 3))
    one = write_tif(tmp_path / "one.tif", (im0 * 1000).astype(np.uint16))
    result, lines = run("match", three, one, "-o", tmp_path / "x.csv", "--matcher", "sift")
    assert result.exit_code == 1 and "has 3 bands; choose one with --band" in lines[-1] and len(lines) == 1
    result, lines = run("match", three, one, "-o", tmp_path / "x.csv", "--matcher", "sift", "--band", 3)
    assert result.exit_code == 1 and "--band 3 does not exist (the file has 1 band(s))" in lines[-1]
    result, _ = run("match", three, one, "-o", tmp_path / "x.csv", "--matcher", "sift", "--band", 1)
    assert result.exit_code == 0, result.output
    tiny = write_tif(tmp_path / "tiny.tif", np.arange(200, dtype=np.uint8).reshape(5, 40))
    result, lines = run("match", one, tiny, "-o", tmp_path / "y.csv", "--model", patch_model)
    assert result.exit_code == 1 and "smaller than the model's stride" in lines[-1] and len(lines) == 1
    assert "tiny.tif: image of 40x5 pixels" in lines[-1]  # named by file, not as the matcher's image1
    junk = tmp_path / "junk.tif"
    junk.write_bytes(b"definitely not a raster")
    result, lines = run("match", junk, one, "-o", tmp_path / "z.csv", "--matcher", "sift")
    # (GDAL may log its own complaint before the error line)
    assert result.exit_code == 1 and "junk.tif: not a raster format" in lines[-1]
    bad_model = tmp_path / "bad.json"
    bad_model.write_text('{"coarse": {"file": "nope.onnx", "sha256": "00"}, "fine": {"file": "nope2.onnx"}}')
    result, lines = run("match", one, one, "-o", tmp_path / "w.csv", "--model", bad_model)
    assert result.exit_code == 1 and "model file is missing" in lines[-1] and len(lines) == 1


def test_nodata_becomes_mask(tmp_path):
    arr = np.arange(64 * 80, dtype=np.float32).reshape(64, 80)
    arr[:, :10] = -9999
    img = read_raster(write_tif(tmp_path / "nd.tif", arr, nodata=-9999), max_size=40)
    assert img.data.shape == (32, 40) and img.scale == (2.0, 2.0)
    assert not img.mask[:, :5].any() and img.mask[:, 6:].all()


def test_eval_cli_reports_sift(tmp_path):
    pytest.importorskip("torch")
    from evalkit import write_tiny_dataset

    data = write_tiny_dataset(tmp_path / "seen")
    result, _ = run("eval", "--data", data, "--matcher", "sift", "-o", tmp_path / "rep")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "rep" / "cells.csv").is_file() and (tmp_path / "rep" / "heatmap_seen.png").is_file()
    result, lines = run("eval", "--data", data, "--matcher", "nope", "-o", tmp_path / "rep2")
    assert result.exit_code == 1 and "unknown matcher 'nope'" in lines[-1]
    # the library names EvalConfig's fields; the CLI shows the flags that set them
    for args, message in ((("--sweep", "0.5,1.5"), "--sweep confidence floors must lie in [0, 1) (got 1.5)"),
                          (("--az-bin", "0"), "--az-bin must be positive (got 0 deg)"),
                          (("--el-bin", "-1"), "--el-bin must be positive (got -1 deg)"),
                          (("--max-pairs", "0"), "--max-pairs must be at least 1 (got 0)"),
                          (("--max-size", "8"), "--max-size must be at least 16 pixels (got 8)"),
                          (("--resume", "--overwrite"), "--resume and --overwrite exclude each other")):
        result, lines = run("eval", "--data", data, "--matcher", "sift", "-o", tmp_path / "rep3", *args)
        assert result.exit_code == 1 and message in lines[-1], (args, lines)
    assert not (tmp_path / "rep3").exists()


def test_explain_attention_is_exact_linear_attention(tmp_path, patch_model):
    torch = pytest.importorskip("torch")
    from training.checkpoint import save_checkpoint
    from training.attention import last_cross_layer, linear_attention_weights
    from training.model import build_model

    torch.manual_seed(0)
    model = build_model("tiny").eval()
    layer = model.loftr_coarse.layers[last_cross_layer(model)]
    x, src = torch.randn(1, 12, 32), torch.randn(1, 20, 32)
    w = linear_attention_weights(layer, x, src, query=5)                       # (S, H)
    h, d = layer.nhead, layer.dim
    q = layer.q_proj(x).unflatten(-1, (h, d))
    k = layer.k_proj(src).unflatten(-1, (h, d))
    v = layer.v_proj(src).unflatten(-1, (h, d))
    message = layer.attention(q, k, v)[0, 5]                                   # (H, D): kornia's own result
    assert torch.allclose(torch.einsum("sh,shd->hd", w, v[0]), message, atol=1e-5)
    assert torch.allclose(w.sum(0), torch.ones(h))

    a, b = (write_tif(tmp_path / f"e{k}.tif", (im * 255).astype(np.uint8)) for k, im in enumerate(shifted_pair()))
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, model)
    out = tmp_path / "attn.png"
    result, _ = run("explain", a, b, "--point", "80,64", "-o", out, "--checkpoint", ckpt, "--top", 10)
    assert result.exit_code == 0, result.output
    assert cv2.imread(str(out)) is not None
    # without a checkpoint, a model whose manifest holds no config to rebuild: its confidence row only
    result, lines = run("explain", a, b, "--point", "80,64", "-o", tmp_path / "conf.png", "--model", patch_model)
    assert result.exit_code == 0, result.output
    assert any("confidence only, its manifest holds no model config" in line for line in lines), lines
    result, lines = run("explain", a, b, "--point", "900,64", "-o", tmp_path / "x.png", "--model", patch_model)
    assert result.exit_code == 1 and "--point 900,64 lies outside e0.tif" in lines[-1]
    result, lines = run("explain", a, b, "--point", "80,64", "-o", tmp_path / "x.png", "--top", 0)
    assert result.exit_code == 1 and "--top must be at least 1 (got 0)" in lines[-1]
    result, lines = run("explain", a, b, "--point", "80;64", "-o", tmp_path / "x.png", "--model", patch_model)
    assert result.exit_code == 1 and "expected X,Y" in lines[-1]


def test_explain_query_on_patch_model_points_at_truth(tmp_path, patch_model):
    pytest.importorskip("torch")
    from training.explain import explain

    a, b = (write_tif(tmp_path / f"q{k}.tif", (im * 255).astype(np.uint8)) for k, im in enumerate(shifted_pair()))
    res = explain(a, b, (80.0, 64.0), tmp_path / "q.png", model_path=patch_model, top=5)
    assert res["query_working_xy"] == (80, 64)
    # the strongest confidence for the cell at (80, 64) is the cell nearest (90, 58): (88, 56)
    assert np.allclose(res["top_locations"][0], (88, 56))


def test_build_help_names_the_match_command_of_its_dense_retry(patch_model, upsampled_pair, tmp_path):
    """``build --help`` tells a user that its dense retry matches as ``match --grid-shifts N
    --two-way-fine --max-fine-std S``: that command gives exactly the retry's matches."""
    import re

    from nacmosaic.match.base import get_matcher
    from nacmosaic.match.coherence import CoherentMatcher

    result = runner.invoke(app, ["build", "--help"], terminal_width=400)
    assert result.exit_code == 0
    text = " ".join(result.output.replace("\u2502", " ").split())  # rich's panel borders wrap the text
    quoted = re.search(r"as match (--grid-shifts \d+ --two-way-fine --max-fine-std [\d.]+)\)", text)
    assert quoted, text
    a, b = upsampled_pair
    out = tmp_path / "dense.csv"
    result, _ = run("match", a, b, "-o", out, "--model", patch_model, "--max-size", 192, *quoted.group(1).split())
    assert result.exit_code == 0, result.output
    got = read_matches_csv(out)
    ra, rb = read_raster(a, max_size=192), read_raster(b, max_size=192)
    retry = CoherentMatcher(get_matcher(f"onnx:{patch_model}", max_size=192).dense_variant())
    want = retry.match(ra.data, rb.data, ra.mask, rb.mask).scaled(ra.scale, rb.scale)
    assert len(want) > 100 and len(got) == len(want)
    assert np.allclose(got.points0, want.points0, atol=1e-3) and np.allclose(got.points1, want.points1, atol=1e-3)


def test_cli_and_its_option_defaults_load_no_model_runtime():
    """The help texts read the LoFTR defaults from :mod:`nacmosaic.match.options`; importing the
    CLI (and so printing ``--help``) loads no ONNX Runtime, OpenCV, torch or training."""
    import subprocess
    import sys

    code = ("import sys, nacmosaic.cli, nacmosaic.match.options; "
            "print(','.join(m for m in ('onnxruntime', 'cv2', 'torch', 'training') if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.strip() == "", result.stdout + result.stderr[-500:]
