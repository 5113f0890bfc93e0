"""The bad-input corpus (issue 23): what users hit, written case by case into ``tmp_path``.

Every refused case must exit 1 with one ``Error:`` line on stderr naming the file (or flag), no
traceback, and leave the folder exactly as it was: inputs unchanged (hashed before and after),
no partial output, no temporary file, no work folder. Builds run in this process through typer's
CliRunner; a real second process runs only where the case is about two processes (the lock on
``<out>.work/``), and a killed one where it is about what a killed build leaves.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rasterio
from affine import Affine
from typer.testing import CliRunner

from nacmosaic.cli import app
from synth.nac_samples import NacSampleConfig, render_nac_samples

#: six small frames (the renderer's fixed count), suns 10 deg apart: SIFT registers them in ~1 s
SCENE = NacSampleConfig(frame_width=160, frame_height=240, overlap_x=0.5, seed=3,
                        suns=((0.0, 5.0), (10.0, 6.0), (20.0, 5.5), (50.0, 6.0), (40.0, 5.0), (30.0, 4.5)))
#: the two frames every case builds from
PAIR = ("nac_A.tif", "nac_B.tif")
#: seconds a subprocess build may take to reach its lock, or to finish (generous on a busy machine)
SUBPROCESS_TIMEOUT_S = 120
runner = CliRunner()


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("corpus_scene")
    render_nac_samples(root / "frames", root / "truth.json", SCENE)
    return root / "frames"


@pytest.fixture
def inputs(scene, tmp_path) -> list[Path]:
    """This test's own copies of the two frames, in ``tmp_path``."""
    return [Path(shutil.copy(scene / name, tmp_path / name)) for name in PAIR]


# ---------------------------------------------------------------------------------------------
# The factory: each case writes what it needs into the folder and returns (build arguments after
# the frames, the text the error line must hold, extra inputs placed before the output).


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _dark_copy(src: Path, dst: Path) -> Path:
    """``src`` with its pixels replaced by 0/1 noise: all shadow."""
    with rasterio.open(src) as ds:
        profile = ds.profile
        noise = np.random.default_rng(0).integers(0, 2, (ds.height, ds.width)).astype(np.uint8)
    with rasterio.open(dst, "w", **profile) as ds:
        ds.write(noise, 1)
    return dst


def _far_copy(src: Path, dst: Path) -> Path:
    """``src`` moved 30 km east: it overlaps nothing."""
    with rasterio.open(src) as ds:
        profile, data = ds.profile, ds.read(1)
    profile["transform"] = profile["transform"] @ Affine.translation(20000, 0)
    with rasterio.open(dst, "w", **profile) as ds:
        ds.write(data, 1)
    return dst


def _corrupt_bundled_model(folder: Path, monkeypatch) -> Path:
    """A copy of the bundled model with its coarse graph damaged in place (same size, a few bytes
    changed), installed as the bundled model for this test. Returns the damaged graph."""
    from nacmosaic.match import manifest

    src = manifest.MODELS_DIR
    folder.mkdir()
    for name in ("loftr.json", "loftr.coarse.onnx", "loftr.fine.onnx"):
        shutil.copy(src / name, folder / name)
    graph = folder / "loftr.coarse.onnx"
    data = bytearray(graph.read_bytes())
    data[-64:-32] = bytes(32)
    graph.write_bytes(bytes(data))
    monkeypatch.setattr(manifest, "MODELS_DIR", folder)
    return graph


def _case(name: str, root: Path, frames: list[Path], monkeypatch) -> tuple[list, str, list]:
    sift = ["--matcher", "sift"]
    out = root / "m.tif"
    simple = {
        "non-raster": lambda: _write(root / "notes.tif", b"this is not a raster\n"),
        "truncated": lambda: _write(root / "cut.tif", frames[1].read_bytes()[:1500]),
        "empty": lambda: _write(root / "empty.tif", b""),
        "missing": lambda: root / "missing.tif",
        "directory": lambda: (root / "folder.tif").mkdir() or root / "folder.tif",
        "all-shadow": lambda: _dark_copy(frames[1], root / "dark.tif"),
    }
    if name in simple:
        extra = simple[name]()
        return [*sift, "-o", out], extra.name, [extra]
    options = {
        "bad-blend": (["--blend", "median"], "--blend"), "small-tile": (["--tile", "8"], "--tile"),
        "bad-tone": (["--tone", "hdr"], "--tone"), "bad-crs": (["--crs", "NOT:A_CRS"], "--crs"),
        "bad-anchor": (["--anchor", "zzz.tif"], "--anchor"), "no-refine": (["--refine-passes", "0"], "--refine-passes"),
        "missing-index": (["--index", root / "CUMINDEX.TAB"], "CUMINDEX.TAB"),
        "bad-matcher": (["--matcher", "nope"], "nope"),
    }
    if name in options:
        opts, needle = options[name]
        return [*sift, *opts, "-o", out], needle, []
    if name == "output-is-input-dot":
        monkeypatch.chdir(root)
        return [*sift, "-o", f"./{frames[0].name}"], frames[0].name, []
    if name == "output-is-input-symlink":
        (root / "link.tif").symlink_to(frames[0])
        return [*sift, "-o", root / "link.tif"], "link.tif", []
    if name in ("output-exists", "report-exists", "preview-exists"):
        existing = {"output-exists": out, "report-exists": root / "m.report.json",
                    "preview-exists": root / "m.preview.png"}[name]
        existing.write_bytes(b"an earlier result")
        return [*sift, "-o", out], existing.name, []
    if name == "isolated-with-require-connected":  # fails after the build has started work
        far = _far_copy(frames[1], root / "far.tif")
        return [*sift, "--require-connected", "-o", out], "far.tif", [far]
    if name == "corrupt-bundled-model":
        graph = _corrupt_bundled_model(root / "models", monkeypatch)
        expected = json.loads((graph.parent / "loftr.json").read_text())["coarse"]["sha256"]
        return ["-o", out], f"{graph}: sha256 mismatch (expected {expected[:12]}", []
    raise KeyError(name)


CASES = ["non-raster", "truncated", "empty", "missing", "directory", "all-shadow", "bad-blend", "small-tile",
         "bad-tone", "bad-crs", "bad-anchor", "no-refine", "missing-index", "bad-matcher", "output-is-input-dot",
         "output-is-input-symlink", "output-exists", "report-exists", "preview-exists",
         "isolated-with-require-connected", "corrupt-bundled-model"]


# ---------------------------------------------------------------------------------------------
# What every refused case must show


def snapshot(root: Path) -> dict[str, object]:
    """Every entry under ``root``: files by sha256, links by target, folders by name."""
    found: dict[str, object] = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_symlink():
            found[rel] = ("link", os.readlink(p))
        elif p.is_dir():
            found[rel] = "dir"
        else:
            found[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return found


def assert_one_line_error(result, needle: str) -> str:
    """Exit 1, no traceback, one non-empty stderr line: ``Error: ...`` holding ``needle``."""
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert "Traceback" not in result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.exit_code == 1, result.output
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.stderr
    assert needle in lines[0], lines[0]
    return lines[0]


def leftovers(root: Path) -> list[Path]:
    """Temporaries a build may leave: hidden files, scratch files in a work folder."""
    return sorted(p for p in root.rglob("*") if p.is_file() and (
        p.name.startswith(".") or p.name.startswith("scratch.") or p.name == "mosaic.tiles.tif"))


@pytest.mark.parametrize("name", CASES)
def test_bad_input_is_refused_cleanly(name, inputs, tmp_path, monkeypatch):
    args, needle, extra = _case(name, tmp_path, inputs, monkeypatch)
    before = snapshot(tmp_path)
    result = runner.invoke(app, [str(a) for a in ["build", *inputs, *extra, *args]])
    assert_one_line_error(result, needle)
    assert snapshot(tmp_path) == before  # inputs unchanged; no output, temporary or work folder left


# ---------------------------------------------------------------------------------------------
# The bundled model: damaged is an error (above), absent falls back to SIFT and says so


def test_corrupt_bundled_model_still_builds_with_matcher_sift(inputs, tmp_path, monkeypatch):
    _corrupt_bundled_model(tmp_path / "models", monkeypatch)
    result = runner.invoke(app, ["build", *map(str, inputs), "-o", str(tmp_path / "m.tif"), "--matcher", "sift"])
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "m.report.json").read_text())["matcher_fallback"] is None


def test_missing_bundled_model_falls_back_to_sift_visibly(inputs, tmp_path, monkeypatch):
    from nacmosaic.match import manifest

    (tmp_path / "no_models").mkdir()
    monkeypatch.setattr(manifest, "MODELS_DIR", tmp_path / "no_models")
    result = runner.invoke(app, ["build", *map(str, inputs), "-o", str(tmp_path / "m.tif")])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "m.report.json").read_text())
    assert report["matcher"] == "sift" and "no learned model installed" in report["matcher_fallback"]
    assert result.stdout.strip().splitlines()[-1].endswith(f"with sift (fallback: {report['matcher_fallback']})")


# ---------------------------------------------------------------------------------------------
# Two processes, one output; killed runs


def _start_build(frames: list[Path], out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "nacmosaic.cli", "build", *map(str, frames), "-o", str(out),
                             "--matcher", "sift"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_lock(proc: subprocess.Popen, out: Path) -> None:
    """Until ``proc`` holds the lock of ``out``'s work folder (its pid is in the lock file)."""
    lock = out.with_name(out.name + ".work") / "build.lock"
    deadline = time.monotonic() + SUBPROCESS_TIMEOUT_S
    while time.monotonic() < deadline:
        if lock.is_file() and lock.read_text().strip() == str(proc.pid):
            return
        if proc.poll() is not None:
            pytest.fail(f"the first build ended before it locked its work folder: {proc.communicate()}")
        time.sleep(0.01)
    proc.kill()
    pytest.fail("the first build never locked its work folder")


def _valid_mosaic(path: Path) -> float:
    """The share of the mosaic's pixels holding data."""
    with rasterio.open(path) as ds:
        return float((ds.read_masks(1) > 0).mean())


def test_second_build_on_the_same_output_is_refused_while_the_first_runs(inputs, tmp_path):
    out = tmp_path / "m.tif"
    first = _start_build(inputs, out)
    try:
        _wait_for_lock(first, out)
        os.kill(first.pid, signal.SIGSTOP)  # hold the first build mid-run, lock held
        try:
            before = snapshot(tmp_path)
            result = runner.invoke(app, ["build", *map(str, inputs), "-o", str(out), "--matcher", "sift"])
            after = snapshot(tmp_path)
        finally:
            os.kill(first.pid, signal.SIGCONT)
        stdout, stderr = first.communicate(timeout=SUBPROCESS_TIMEOUT_S)
    finally:
        if first.poll() is None:
            first.kill()
    line = assert_one_line_error(result, str(out))
    assert "another build is writing this output" in line
    assert after == before  # the second build touched none of the first one's files
    assert first.returncode == 0, stderr
    assert "2/2 frames registered" in stdout
    assert _valid_mosaic(out) > 0.5 and not leftovers(tmp_path)


def test_a_killed_build_neither_blocks_nor_litters_the_next(inputs, tmp_path):
    out = tmp_path / "m.tif"
    first = _start_build(inputs, out)
    _wait_for_lock(first, out)
    first.kill()  # SIGKILL: no clean-up runs; the kernel drops its lock
    first.wait(timeout=SUBPROCESS_TIMEOUT_S)
    work = out.with_name(out.name + ".work")
    # what a run killed while writing the COG leaves (names as nacbase.atomic and WorkLock make them)
    planted = [tmp_path / ".m.k1ll3d_x.tif", tmp_path / ".m.k1ll3d_x.tif.ovr.tmp",
               tmp_path / ".m.report.k1ll3d_x.report.json", work / "scratch.mosaic.tiles.k1ll3d_x.tif",
               work / "mosaic.tiles.tif"]
    for p in planted:
        p.write_bytes(b"half written")
    keep = tmp_path / ".hidden_notes.txt"  # a hidden file that is no temporary of this output
    keep.write_text("mine")
    result = runner.invoke(app, ["build", *map(str, inputs), "-o", str(out), "--matcher", "sift"])
    assert result.exit_code == 0, result.output
    assert _valid_mosaic(out) > 0.5
    assert leftovers(tmp_path) == [keep]


def test_ctrl_c_mid_build_leaves_no_temporaries(inputs, tmp_path):
    out = tmp_path / "m.tif"
    first = _start_build(inputs, out)
    _wait_for_lock(first, out)
    first.send_signal(signal.SIGINT)
    _, stderr = first.communicate(timeout=SUBPROCESS_TIMEOUT_S)
    assert first.returncode != 0 or out.is_file(), stderr  # interrupted, or it had just finished
    assert not leftovers(tmp_path), stderr
    # the lock is free again: the same command now completes
    result = runner.invoke(app, ["build", *map(str, inputs), "-o", str(out), "--matcher", "sift", "--overwrite"])
    assert result.exit_code == 0, result.output
