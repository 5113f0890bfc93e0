"""``nacmosaic build`` on Dask: a local cluster of 2 worker processes (1 thread each, loopback only)
gives the same bytes as the serial build, survives a worker process killed mid-build, and a build
stopped mid-way resumes from ``<out>.work/`` with or without workers.

The frames are small renders (6 frames of 320 x 480 px, suns 10 deg apart) matched with the
bundled learned matcher, so the workers build their own ONNX Runtime sessions; tiles of 256 px
give the compositing stage 12 tasks. Every test here starts processes, hence ``slow``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from nacbase.errors import NacMosaicError
from nacmosaic.build import BuildConfig, build_mosaic
from nacmosaic.compose import ComposeConfig
from nacmosaic.engine import DaskEngine
from synth.nac_samples import NacSampleConfig, render_nac_samples

pytestmark = pytest.mark.slow

SUNS = ((0.0, 5.0), (10.0, 6.0), (20.0, 5.5), (50.0, 6.0), (40.0, 5.0), (30.0, 4.5))
SCENE = NacSampleConfig(frame_width=320, frame_height=480, overlap_x=0.5, suns=SUNS, seed=3)
LUNAR = "IAU_2015:30135"
#: compositing tile (px): the 721 x 817 px mosaic becomes 12 tile tasks
TILE = 256
#: the report fields allowed to differ between two builds of the same frames: the wall time,
#: and the output path (each build here writes to its own folder)
RUN_FIELDS = ("seconds", "output")
#: a pair's cache file: the key's 20 hex digits (atomic writes use dot-prefixed temporary names)
PAIR_FILE = re.compile(r"^[0-9a-f]{20}\.npz$")


def _config(**kw) -> BuildConfig:
    return BuildConfig(crs=LUNAR, compose=ComposeConfig(tile=TILE), **kw)


def _cli_args(frames, out, *extra):
    return [*map(str, frames), "-o", str(out), "--crs", LUNAR, "--tile", str(TILE), *extra]


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    from nacmosaic.match.manifest import bundled_manifest_path

    if bundled_manifest_path() is None:
        pytest.skip("the bundled learned matcher is not installed")
    root = tmp_path_factory.mktemp("dask_scene")
    render_nac_samples(root / "frames", root / "truth.json", SCENE)
    return sorted((root / "frames").glob("*.tif"))


@pytest.fixture(scope="module")
def serial(frames, tmp_path_factory):
    out = tmp_path_factory.mktemp("serial") / "mosaic.tif"
    report = build_mosaic(frames, out, _config())
    assert sum(p["accepted"] for p in report["pairs"]) >= 8, report["pairs"]
    return out


def _same_build(out: Path, reference: Path) -> None:
    """Mosaic and preview byte for byte, report field for field apart from :data:`RUN_FIELDS`."""
    assert out.read_bytes() == reference.read_bytes(), "mosaic bytes differ"
    preview = lambda p: p.with_name(p.stem + ".preview.png")  # noqa: E731
    assert preview(out).read_bytes() == preview(reference).read_bytes(), "preview bytes differ"
    report = lambda p: json.loads(p.with_name(p.stem + ".report.json").read_text())  # noqa: E731
    got, want = report(out), report(reference)
    assert set(got) == set(want)
    for field in sorted(set(got) - set(RUN_FIELDS)):
        assert got[field] == want[field], f"report field {field!r} differs"


def _pair_files(out: Path) -> dict[str, int]:
    """The pair cache of ``out``: file name -> modification time (ns)."""
    folder = out.with_name(out.name + ".work") / "pairs"
    if not folder.is_dir():
        return {}
    return {p.name: p.stat().st_mtime_ns for p in folder.iterdir() if PAIR_FILE.match(p.name)}


def test_two_local_workers_write_the_serial_bytes(frames, serial, tmp_path):
    from typer.testing import CliRunner

    from nacmosaic.cli import app

    out = tmp_path / "mosaic.tif"
    result = CliRunner().invoke(app, ["build", *_cli_args(frames, out, "--workers", "2")])
    assert result.exit_code == 0, result.output
    _same_build(out, serial)


@pytest.fixture
def cluster():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0") as local, Client(local) as client:
        yield local, client


def _kill_a_busy_worker(client, prefix: str, done: threading.Event, killed: list, deadline_s: float = 60):
    """SIGKILL the process of the first worker seen running a task whose key starts with ``prefix``."""
    pids = client.run(os.getpid)
    stop = time.monotonic() + deadline_s
    while not done.is_set() and time.monotonic() < stop:
        for worker, keys in client.processing().items():
            if any(str(k).startswith(prefix) for k in keys):
                os.kill(pids[worker], signal.SIGKILL)
                killed.append((worker, pids[worker]))
                return
        time.sleep(0.02)


def test_a_killed_worker_loses_no_task(frames, serial, tmp_path, cluster):
    local, client = cluster
    done, killed = threading.Event(), []
    killer = threading.Thread(target=_kill_a_busy_worker, args=(client, "run_pair_task", done, killed))
    killer.start()
    out = tmp_path / "mosaic.tif"
    try:
        build_mosaic(frames, out, _config(scheduler=local.scheduler_address))
    finally:
        done.set()
        killer.join()
    assert killed, "no worker was seen registering a pair"
    # The nanny replaced the killed process; its tasks ran elsewhere and the bytes are the same.
    assert killed[0][1] not in client.run(os.getpid).values()
    _same_build(out, serial)


def test_tasks_come_back_in_order_and_errors_as_raised(cluster):
    local, _ = cluster
    with DaskEngine.connect(local.scheduler_address) as engine:
        assert engine.workers == 2
        # later items finish first; results still come in item order, with a bounded window
        assert list(engine.map(_sleep_then_return, [0.3, 0.2, 0.1, 0.0], "sleeps", bounded=True)) == [
            0.3, 0.2, 0.1, 0.0]
        with pytest.raises(NacMosaicError, match="frame 3: broken"):
            list(engine.map(_fail_on_three, [1, 2, 3, 4], "fails"))
    assert [t.description for t in engine.timings] == ["sleeps"]


def _sleep_then_return(seconds: float) -> float:
    time.sleep(seconds)
    return seconds


def _fail_on_three(k: int) -> int:
    from nacbase.errors import InputError

    if k == 3:
        raise InputError(f"frame {k}: broken")
    return k


def _interrupt_after_first_pair(frames, out: Path, *extra) -> dict[str, int] | None:
    """Run the CLI build in a child process and stop it (SIGINT, as Ctrl-C) once a pair is cached;
    returns the pair cache it left, or None when the build got to its end before the stop took
    effect (a timing matter on a fast or idle machine: the caller tries again)."""
    cmd = [sys.executable, "-m", "nacmosaic.cli", "build", *_cli_args(frames, out, *extra)]
    # Ctrl-C as a terminal delivers it: a harness that runs the suite in the background (a shell
    # without job control) passes SIGINT on ignored, and Python then keeps ignoring it.
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        stop = time.monotonic() + 120
        while not _pair_files(out) and proc.poll() is None and time.monotonic() < stop:
            time.sleep(0.02)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if proc.returncode == 0:
        return None
    assert not out.exists()
    return _pair_files(out)


#: builds started before one is stopped in time (see :func:`_interrupt_after_first_pair`): with
#: workers, the pairs reach the cache in item order, so a slow first pair can let the rest arrive
#: together just before the build ends; about one start in four did so here
STOP_ATTEMPTS = 5


def _stopped_build(frames, out: Path, n_pairs: int, *extra) -> dict[str, int]:
    """The pair cache of a build of ``frames`` stopped with some but not all of its ``n_pairs``
    pairs cached; a build that finished, or cached every pair, first is removed and run again."""
    for _ in range(STOP_ATTEMPTS):
        left = _interrupt_after_first_pair(frames, out, *extra)
        if left is not None and 1 <= len(left) < n_pairs:
            return left
        for path in out.parent.glob(out.stem + ".*"):  # the mosaic, its sidecars and its .work cache
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    pytest.fail(f"no build of {STOP_ATTEMPTS} was stopped with some but not all of its {n_pairs} pairs cached")


@pytest.mark.parametrize("first, then", [(["--workers", "2"], []), ([], ["--workers", "2"])],
                         ids=["stopped-with-workers-resumed-serial", "stopped-serial-resumed-with-workers"])
def test_a_stopped_build_resumes_from_its_pair_cache(frames, serial, tmp_path, first, then):
    out = tmp_path / "mosaic.tif"
    n_pairs = len(_pair_files(serial))
    left = _stopped_build(frames, out, n_pairs, *first)
    workers = int(then[1]) if then else 1
    build_mosaic(frames, out, _config(workers=workers))
    after = _pair_files(out)
    assert len(after) == n_pairs
    assert all(after[name] == mtime for name, mtime in left.items()), "a cached pair was registered again"
    _same_build(out, serial)


def test_a_scheduler_that_is_not_there_fails_in_one_line_within_seconds(frames, tmp_path):
    with socket.socket() as s:  # a loopback port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "nacmosaic.cli", "build",
           *_cli_args(frames, tmp_path / "m.tif", "--scheduler", f"tcp://127.0.0.1:{port}")]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    seconds = time.monotonic() - t0
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"Error: --scheduler tcp://127.0.0.1:{port}: no Dask scheduler answered")
    assert seconds < 15, f"took {seconds:.1f} s"
    assert not (tmp_path / "m.tif").exists()
