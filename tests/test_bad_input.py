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
from rasterkit import copy_without_georeferencing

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
        "negative-min-inliers": (["--min-inliers", "-3"], "--min-inliers -3: must be at least 1"),
        "sun-csv-wrong-header": (["--sun", _write(root / "sun1.csv", b"name,az,el\nnac_A.tif,10,5\n")],
                                 "sun1.csv: header name,az,el lacks file,azimuth_deg,elevation_deg"),
        # without a header its one row would be read as the header, and the table would be empty
        "sun-csv-no-header": (["--sun", _write(root / "sun2.csv", b"nac_A.tif,10,5\n")], "sun2.csv: header"),
        "sun-csv-no-rows": (["--sun", _write(root / "sun3.csv", b"file,azimuth_deg,elevation_deg\n")],
                            "sun3.csv: has a header but no rows"),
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
         "isolated-with-require-connected", "corrupt-bundled-model", "negative-min-inliers",
         "sun-csv-wrong-header", "sun-csv-no-header", "sun-csv-no-rows"]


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
    assert "See previous exception" not in lines[0]  # GDAL's wrapper, naming an exception never shown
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
    if first.returncode != 0:
        # 130, or ended by SIGINT itself (-2 here), which a shell also reports as 130: seen under load,
        # when Python re-raises the signal at exit after the handler has printed its line
        assert first.returncode in (130, -signal.SIGINT) and "Traceback" not in stderr, (first.returncode, stderr)
        assert stderr.strip().splitlines()[-1] == "interrupted: run the same command again to resume"
    assert not leftovers(tmp_path), stderr
    # the lock is free again: the same command now completes
    result = runner.invoke(app, ["build", *map(str, inputs), "-o", str(out), "--matcher", "sift", "--overwrite"])
    assert result.exit_code == 0, result.output


# ---------------------------------------------------------------------------------------------
# Outputs that cannot be written, commands whose extra is missing, sizes that cannot fit


def _mount_tmpfs(folder: Path, options: str) -> bool:
    """Mount a tmpfs with ``options`` on ``folder``; False where this process may not mount."""
    folder.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(folder)],
                          capture_output=True, check=False).returncode == 0


@pytest.fixture
def read_only_dir(tmp_path):
    """A folder nothing can be created in: a read-only tmpfs as root (root ignores file modes),
    else a folder without write permission."""
    folder = tmp_path / "read_only"
    mounted = _mount_tmpfs(folder, "ro,size=64k")
    if not mounted:
        if os.geteuid() == 0:
            pytest.skip("running as root without mount: cannot make a folder root may not write in")
        folder.chmod(0o555)
    yield folder
    if mounted:
        subprocess.run(["umount", str(folder)], check=True)
    else:
        folder.chmod(0o755)


def _read_only_case(command: str, inputs: list[Path], folder: Path) -> list:
    a, b = inputs
    return {
        "build": ["build", a, b, "--matcher", "sift", "-o", folder / "m.tif"],
        "build-new-subfolder": ["build", a, b, "--matcher", "sift", "-o", folder / "new" / "m.tif"],
        "match": ["match", a, b, "--matcher", "sift", "-o", folder / "m.csv"],
        "synth-dem": ["synth", "dem", "--size", "32", "--out", folder / "dem.tif"],
        "synth-render": ["synth", "render", a, "--azimuth", "10", "--elevation", "5", "--out", folder / "r.png"],
    }[command]


@pytest.mark.parametrize("command", ["build", "build-new-subfolder", "match", "synth-dem", "synth-render"])
def test_read_only_output_folder_is_refused_before_any_work(command, inputs, read_only_dir, tmp_path):
    before = snapshot(tmp_path)
    t0 = time.perf_counter()
    result = runner.invoke(app, [str(a) for a in _read_only_case(command, inputs, read_only_dir)])
    line = assert_one_line_error(result, f"cannot write in {read_only_dir}")
    assert time.perf_counter() - t0 < 5, "refused only after doing the work"  # matching takes longer
    assert line.startswith(f"Error: {read_only_dir}")
    assert snapshot(tmp_path) == before


#: tmpfs sizes at which the two-frame build's disk fills while writing a side output (the
#: GeoPackage or the report), the COG, and the working file
FULL_DISK_SIZES = {"side-output": "256k", "cog": "64k", "scratch": "48k"}


@pytest.mark.parametrize("stage", list(FULL_DISK_SIZES))
def test_full_disk_is_one_line_naming_the_file_and_leaves_no_scratch(stage, inputs, tmp_path):
    full = tmp_path / "full"
    if not _mount_tmpfs(full, f"size={FULL_DISK_SIZES[stage]}"):
        pytest.skip("cannot mount a small tmpfs here (needs root and mount)")
    try:
        out = full / "m.tif"
        # a real process: libtiff would print straight to file descriptor 2, which CliRunner never sees
        proc = subprocess.run([sys.executable, "-m", "nacmosaic.cli", "build", *map(str, inputs), "--matcher",
                               "sift", "-o", str(out)], capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S)
        # besides the build's own log records, one line: libtiff's "_tiffWriteProc: No space left on
        # device." (once per failed block) and GDAL's "Write failed" no longer reach the terminal
        lines = [line for line in proc.stderr.splitlines()
                 if line.strip() and not line.startswith(("INFO ", "WARNING "))]
        assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
        assert len(lines) == 1 and "See previous exception" not in lines[0], lines
        # the mosaic or a side output, whichever filled the disk; what was written is complete
        assert lines[0].startswith(f"Error: no space left on device writing {full / 'm.'}"), lines
        assert lines[0].endswith(" MB free)")
        assert not leftovers(full)
        if out.exists():  # complete, never a COG whose blocks a full disk cut short
            with rasterio.open(out) as ds:
                assert ds.read(1).shape == (ds.height, ds.width)
                assert all(ds.read(1, out_shape=(max(ds.height // f, 1), max(ds.width // f, 1))).size
                           for f in ds.overviews(1))
    finally:
        subprocess.run(["umount", str(full)], check=True)


#: runs the CLI with torch, kornia and onnx unimportable, as on a plain (not [train]) install
_WITHOUT_TRAINING = """
import sys
class Blocker:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "kornia", "onnx"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, Blocker())
for name in [m for m in sys.modules if m.split(".")[0] in ("torch", "kornia", "onnx")]:
    del sys.modules[name]
from nacmosaic.cli import main
sys.argv[0] = "nacmosaic"
main()
"""


@pytest.mark.parametrize("command", ["export", "train-synth", "eval"])
def test_training_commands_without_torch_say_which_extra_to_install(command, tmp_path):
    args = {"export": ["export", tmp_path / "run.pt", "-o", tmp_path / "model"],
            "train-synth": ["train-synth", "--out", tmp_path / "run", "--steps", "1"],
            "eval": ["eval", "--data", tmp_path / "set", "-o", tmp_path / "report"]}[command]
    proc = subprocess.run([sys.executable, "-c", _WITHOUT_TRAINING, *map(str, args)], capture_output=True,
                          text=True, timeout=SUBPROCESS_TIMEOUT_S, check=False)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines == [("Error: this command needs the training extra: pip install -e '.[train]' "
                      "(torch is not installed)")], lines
    assert list(tmp_path.iterdir()) == []


def test_synth_dem_too_large_for_memory_is_refused_up_front(tmp_path):
    t0 = time.perf_counter()
    result = runner.invoke(app, ["synth", "dem", "--size", "200000", "--out", str(tmp_path / "dem.tif")])
    line = assert_one_line_error(result, "--size 200000x200000: needs about")
    assert "bytes" in line and "available" in line
    assert time.perf_counter() - t0 < 2 and list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------
# A mosaic written with frames left out exits 3, naming them, so that a pipeline notices


@pytest.mark.parametrize("case", ["overlaps-nothing", "pair-rejected"])
def test_build_with_unregistered_frames_writes_the_mosaic_and_exits_3(case, inputs, tmp_path):
    out = tmp_path / "m.tif"
    if case == "overlaps-nothing":
        frames, opts, named = [*inputs, _far_copy(inputs[1], tmp_path / "far.tif")], [], ["far.tif"]
    else:  # the one pair falls short of the inliers asked for: neither frame is registered
        frames, opts, named = inputs, ["--min-inliers", "100000"], [p.name for p in inputs]
    result = runner.invoke(app, ["build", *map(str, frames), "--matcher", "sift", *opts, "-o", str(out)])
    assert result.exit_code == 3, result.output
    assert "Traceback" not in result.output
    last = result.stderr.strip().splitlines()[-1]
    assert last == (f"{out}: written, but {len(named)} of {len(frames)} frames were not registered: "
                    f"{', '.join(named)} (exit 3)")
    assert _valid_mosaic(out) > 0 and (tmp_path / "m.report.json").is_file() and not leftovers(tmp_path)


# ---------------------------------------------------------------------------------------------
# Smaller ones: where logs go, a frame given twice, no "RMS nan px"


def test_logs_go_to_stderr_whole_and_stdout_holds_only_the_result(inputs, tmp_path):
    out = tmp_path / "m.tif"
    result = runner.invoke(app, ["build", *map(str, inputs), "--matcher", "sift", "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert result.stdout.strip().splitlines() == [f"{out}: {result.stdout.split(': ', 1)[1].strip()}"]
    assert "frames registered" in result.stdout and "pair " not in result.stdout
    pair_lines = [line for line in result.stderr.splitlines() if "pair nac_A.tif - nac_B.tif" in line]
    # one whole line per message off a terminal: "RMS 0.55 px" is never split over two
    assert len(pair_lines) == 1 and pair_lines[0].startswith("INFO") and pair_lines[0].endswith(" px)")


def test_a_frame_given_twice_is_used_once_with_a_warning(inputs, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "m.tif"
    again = f"./{inputs[0].name}"  # the same file under another spelling
    result = runner.invoke(app, ["build", *map(str, inputs), again, "--matcher", "sift", "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert "2/2 frames registered" in result.stdout
    assert f"{Path(again)}: given more than once (the same file as {inputs[0]}); using it once" in result.stderr
    report = json.loads((tmp_path / "m.report.json").read_text())
    assert [f["name"] for f in report["frames"]] == list(PAIR) and len(report["pairs"]) == 1


def test_a_pair_without_a_fit_is_logged_without_rms_nan(caplog):
    from nacmosaic.build import _log_pair
    from nacmosaic.register import PairRegistration

    frames = [type("F", (), {"name": name})() for name in PAIR]
    with caplog.at_level("INFO"):
        _log_pair(frames, PairRegistration(0, 1, False, "no matches"))  # rms: NaN, as register_pair leaves it
    assert "nan" not in caplog.text.lower() and "(0 matches, 0 inliers, no fit)" in caplog.text


def test_a_mosaic_over_the_size_threshold_is_announced_before_compositing(inputs, tmp_path, monkeypatch):
    from nacmosaic import compose

    monkeypatch.setattr(compose, "LARGE_MOSAIC_PIXELS", 1000)  # the two small frames count as large
    out = tmp_path / "m.tif"
    result = runner.invoke(app, ["build", *map(str, inputs), "--matcher", "sift", "--tile", "128", "-o", str(out)])
    assert result.exit_code == 0, result.output
    with rasterio.open(out) as ds:
        size = f"the mosaic is {ds.width} x {ds.height} px"
    report = json.loads((tmp_path / "m.report.json").read_text())
    warning = next(line for line in result.stderr.splitlines() if "the mosaic is" in line)
    assert warning.startswith("WARNING") and size in warning
    assert f"{report['compose']['tiles_composed']} of {report['compose']['tiles']} tiles hold frame data" in warning
    assert "GB of disk" in warning


# ---------------------------------------------------------------------------------------------
# match: inputs with nothing to match, per-file bands, an interrupted match


def _single_band_like(src: Path, dst: Path, data: np.ndarray, **extra) -> Path:
    with rasterio.open(src) as ds:
        profile = ds.profile
    profile.update(dtype=data.dtype.name, count=data.shape[0] if data.ndim == 3 else 1, **extra)
    with rasterio.open(dst, "w", **profile) as ds:
        ds.write(data if data.ndim == 3 else data[None])
    return dst


def _match_case(name: str, root: Path, frames: list[Path]) -> tuple[list, str]:
    """(match arguments, the text the error line must hold) of each refused match case."""
    a, b = frames
    shape = (SCENE.frame_height, SCENE.frame_width)
    out = ["-o", root / "m.csv", "--matcher", "sift"]
    if name == "all-black":
        return [a, _single_band_like(a, root / "black.tif", np.zeros(shape, np.uint8)), *out], \
            "black.tif: band 1 holds one value (0) in every valid pixel: nothing to match"
    if name == "all-nan":
        return [a, _single_band_like(a, root / "nan.tif", np.full(shape, np.nan, np.float32)), *out], \
            "nan.tif: band 1 holds only nodata or NaN: nothing to match"
    if name == "all-nan-nodata":
        nan = _single_band_like(a, root / "nan_nd.tif", np.full(shape, np.nan, np.float32), nodata=float("nan"))
        return [a, nan, *out], "nan_nd.tif: band 1 holds only nodata or NaN"
    if name == "all-nodata":
        return [_single_band_like(a, root / "nd.tif", np.zeros(shape, np.uint8), nodata=0), b, *out], \
            "nd.tif: band 1 holds only nodata or NaN"
    if name in ("band-zero", "band-three-parts", "band-words"):
        text = {"band-zero": "0", "band-three-parts": "1,1,1", "band-words": "one"}[name]
        return [a, b, *out, "--band", text], f"--band {text!r}: expected N (both files) or N,M (one per file)"
    if name == "band-missing-in-second":
        return [a, b, *out, "--band", "1,2"], f"{b}: --band 2 does not exist (the file has 1 band(s))"
    raise KeyError(name)


MATCH_CASES = ["all-black", "all-nan", "all-nan-nodata", "all-nodata", "band-zero", "band-three-parts",
               "band-words", "band-missing-in-second"]


@pytest.mark.parametrize("name", MATCH_CASES)
def test_match_input_with_nothing_to_match_is_refused_cleanly(name, inputs, tmp_path):
    args, needle = _match_case(name, tmp_path, inputs)
    before = snapshot(tmp_path)
    result = runner.invoke(app, ["match", *map(str, args)])
    assert_one_line_error(result, needle)
    assert snapshot(tmp_path) == before


def test_match_takes_one_band_per_file(inputs, tmp_path):
    a, b = inputs
    with rasterio.open(b) as ds:
        pixels = ds.read(1)
    # the second file holds b's picture in its band 2 only (band 1 is noise)
    noise = np.random.default_rng(1).integers(0, 255, pixels.shape).astype(pixels.dtype)
    two = _single_band_like(b, tmp_path / "two.tif", np.stack([noise, pixels]))
    for band in ("1,2", ",2"):
        out = tmp_path / f"m{band.replace(',', '_')}.csv"
        result = runner.invoke(app, ["match", str(a), str(two), "-o", str(out), "--matcher", "sift", "--band", band])
        assert result.exit_code == 0, result.output
        assert len(out.read_text().splitlines()) > 20  # header + matches between a and b's picture
    result = runner.invoke(app, ["match", str(a), str(a), "-o", str(tmp_path / "same.csv"), "--matcher", "sift",
                                 "--band", "1"])  # the old form: one band for both files
    assert result.exit_code == 0, result.output


def test_an_interrupted_match_exits_130_with_one_line_and_writes_nothing(inputs, tmp_path, monkeypatch):
    from nacmosaic.match import files

    def interrupted(*args, **kwargs):  # Ctrl-C arriving while the CSV is written
        raise KeyboardInterrupt

    monkeypatch.setattr(files, "write_matches_csv", interrupted)
    before = snapshot(tmp_path)
    result = runner.invoke(app, ["match", *map(str, inputs), "-o", str(tmp_path / "m.csv"), "--matcher", "sift"])
    lines = [line for line in result.stderr.splitlines() if line.strip() and not line.startswith("INFO")]
    assert result.exit_code == 130 and "Traceback" not in result.output, result.output
    assert lines == ["interrupted: nothing was written; run the same command again to match"]
    assert snapshot(tmp_path) == before


def test_match_on_a_full_disk_is_one_line(inputs, tmp_path):
    full = tmp_path / "full"
    if not _mount_tmpfs(full, "size=64k"):
        pytest.skip("cannot mount a small tmpfs here (needs root and mount)")
    try:
        fd = os.open(full / "filler", os.O_WRONLY | os.O_CREAT)
        try:  # fill the disk to its last byte
            while os.write(fd, b"\0" * 512):
                pass
        except OSError:
            pass
        finally:
            os.close(fd)
        result = runner.invoke(app, ["match", *map(str, inputs), "-o", str(full / "m.csv"), "--matcher", "sift"])
        lines = [line for line in result.stderr.splitlines() if line.strip() and not line.startswith("INFO")]
        assert result.exit_code == 1 and "Traceback" not in result.output, result.output
        assert len(lines) == 1 and lines[0].startswith(f"Error: no space left on device writing {full / 'm.csv'} ("), lines
        assert lines[0].endswith(" MB free)") and sorted(p.name for p in full.iterdir()) == ["filler"]
    finally:
        subprocess.run(["umount", str(full)], check=True)


# ---------------------------------------------------------------------------------------------
# build: a frame too small to register, --fresh, a header far larger than its data


def _cut_out(src: Path, dst: Path, window) -> Path:
    """``window`` of ``src`` as a georeferenced frame of its own: a frame inside another."""
    with rasterio.open(src) as ds:
        profile, data = ds.profile, ds.read(1, window=window)
        transform = ds.transform @ Affine.translation(window.col_off, window.row_off)
    profile.update(width=window.width, height=window.height, transform=transform, tiled=False)
    profile.pop("blockxsize", None), profile.pop("blockysize", None)
    with rasterio.open(dst, "w", **profile) as ds:
        ds.write(data, 1)
    return dst


def test_a_five_pixel_frame_inside_another_is_named_too_small_to_register(inputs, tmp_path):
    from rasterio.windows import Window

    tiny = _cut_out(inputs[0], tmp_path / "tiny.tif", Window(60, 100, 5, 5))
    out = tmp_path / "m.tif"
    result = runner.invoke(app, ["build", *map(str, inputs), str(tiny), "--matcher", "sift", "-o", str(out)])
    assert result.exit_code == 3, result.output
    assert "no common valid pixels" not in result.stderr
    assert ("tiny.tif is 5 x 5 px in the mosaic grid: too small to register (a pair needs at least 16 x 16 px "
            "of common ground)") in result.stderr
    assert result.stderr.strip().splitlines()[-1] == (f"{out}: written, but 1 of 3 frames were not registered: "
                                                      "tiny.tif (exit 3)")


def test_fresh_clears_the_pair_cache_and_overwrite_keeps_it(inputs, tmp_path):
    out = tmp_path / "m.tif"
    base = ["build", *map(str, inputs), "--matcher", "sift", "-o", str(out)]
    assert runner.invoke(app, base).exit_code == 0
    again = runner.invoke(app, [*base, "--overwrite"])
    assert again.exit_code == 0 and "(cached)" in again.stderr  # same inputs, model and settings
    first_bytes = out.read_bytes()
    fresh = runner.invoke(app, [*base, "--overwrite", "--fresh"])
    assert fresh.exit_code == 0, fresh.output
    assert "(cached)" not in fresh.stderr
    assert f"--fresh: 1 cached pair result(s) removed from {out}.work/pairs" in fresh.stderr
    assert out.read_bytes() == first_bytes  # registering again gives the same mosaic
    assert len(list((tmp_path / "m.tif.work" / "pairs").glob("*.npz"))) == 1  # stored again


def test_a_header_far_larger_than_its_data_composes_only_the_data(inputs, tmp_path):
    """A frame claiming 6000 x 6000 px with pixels only in its top-left corner (a sparse GeoTIFF:
    the rest is never stored): only the tiles its data reaches are composed."""
    from rasterio.windows import Window

    big = tmp_path / "big.tif"
    with rasterio.open(inputs[0]) as ds:
        profile, data = ds.profile, ds.read(1)
    profile.update(width=6000, height=6000, nodata=0, SPARSE_OK=True)
    with rasterio.open(big, "w", **profile) as ds:
        ds.write(np.maximum(data, 1), 1, window=Window(0, 0, data.shape[1], data.shape[0]))
    out = tmp_path / "m.tif"
    result = runner.invoke(app, ["build", str(big), "--matcher", "sift", "--tile", "512", "-o", str(out)])
    assert result.exit_code == 0, result.output
    counts = json.loads((tmp_path / "m.report.json").read_text())["compose"]
    assert counts["tiles"] == 12 * 12 and counts["tiles_composed"] == 1 and counts["tiles_with_data"] == 1
    with rasterio.open(out) as ds:
        assert ds.shape == (6000, 6000)
        corner = ds.read(1, window=Window(0, 0, data.shape[1], data.shape[0]))
    assert np.array_equal(corner, np.maximum(data, 1)) and not leftovers(tmp_path)


@pytest.mark.parametrize("kind", ["uint16", "float32"])
def test_frames_in_other_units_are_not_taken_for_shadow(kind, inputs, tmp_path):
    """A 16-bit (x200) or float I/F (/255) copy of one frame beside an 8-bit one: the all-shadow
    check compares each frame only with frames of its own units, so neither is refused."""
    a, b = inputs
    with rasterio.open(a) as ds:
        pixels = ds.read(1).astype(np.float64)
    scaled = (pixels * 200).astype(np.uint16) if kind == "uint16" else (pixels / 255).astype(np.float32)
    other = _single_band_like(a, tmp_path / f"a_{kind}.tif", scaled)
    result = runner.invoke(app, ["build", str(other), str(b), "--matcher", "sift", "-o", str(tmp_path / "m.tif")])
    assert result.exit_code == 0, result.output
    assert "2/2 frames registered" in result.stdout
    assert f"the frames come in different units (1 in {kind} DN, 1 in uint8 DN)" in result.stderr
    with rasterio.open(tmp_path / "m.tif") as ds:
        assert ds.dtypes[0] == "float32"  # a type that holds both
        mosaic = ds.read(1, masked=True).compressed()
    # one scale: the 8-bit frame is brought into the other's units (the anchor's) by its range ratio
    units = json.loads((tmp_path / "m.report.json").read_text())["units"]
    assert units["units"] == f"{kind} DN" and units["reference_frame"] == other.name
    (group,) = units["scaled"].values()
    assert group["frames"] == [b.name]
    assert group["factor"] == pytest.approx(200 if kind == "uint16" else 1 / 255, rel=0.1)
    gains = {f["name"]: f["gain"] for f in json.loads((tmp_path / "m.report.json").read_text())["frames"]}
    assert gains == {other.name: 1.0, b.name: group["factor"]}  # what compositing multiplies by
    assert mosaic.max() <= scaled.max() * 1.5  # no 8-bit values left unscaled beside I/F, no overshoot


def test_a_frame_without_georeferencing_listed_first_leaves_the_mosaic_its_crs(inputs, tmp_path):
    a, b = inputs
    bare = copy_without_georeferencing(b, tmp_path / "bare_B.tif")
    out = tmp_path / "m.tif"
    result = runner.invoke(app, ["build", str(bare), str(a), "--matcher", "sift", "-o", str(out)])
    assert result.exit_code == 0, result.output
    with rasterio.open(out) as ds, rasterio.open(a) as ref:
        assert ds.crs == ref.crs
    # anchored to the georeferenced frame: it stays where its georeferencing puts it
    rows = {f["name"]: f for f in json.loads((tmp_path / "m.report.json").read_text())["frames"]}
    assert abs(rows[a.name]["shift_px"]["x"]) < 0.5 and abs(rows[a.name]["shift_px"]["y"]) < 0.5
    assert rows[bare.name]["status"] == "registered"
