"""The execution engines (nacmosaic.engine) and build's --workers / --scheduler options.

Quick tests only: the serial engine, option checks and a matcher spec. Builds on a Dask
cluster (2 local worker processes) are in test_build_dask.py, marked slow.
"""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from nacbase.errors import ModelError, ParameterError
from nacmosaic.cli import app
from nacmosaic.engine import SerialEngine, check_engine_options, open_engine
from nacmosaic.match.base import get_matcher
from nacmosaic.matcher_spec import MatcherSpec

runner = CliRunner()


def _square_plus(x, offset):
    return x * x + offset


def test_serial_engine_maps_in_order_and_times_the_stage():
    with SerialEngine() as engine:
        out = list(engine.map(_square_plus, [3, 1, 2], "squares", 10))
    assert out == [19, 11, 14]
    assert [(t.description, t.tasks) for t in engine.timings] == [("squares", 3)]
    assert engine.timings[0].seconds >= 0


def test_serial_engine_threads_keep_the_order_and_run_at_most_two_ahead_per_thread():
    import threading
    import time

    started, lock = [], threading.Lock()

    def slow_square(x, offset):
        with lock:
            started.append(x)
        time.sleep(0.02 * (x % 3))  # later items often finish first
        return x * x + offset

    with SerialEngine() as engine:
        results = engine.map(slow_square, list(range(12)), "squares", 1, threads=3)
        first = next(results)
        time.sleep(0.2)
        ahead = len(started)
        rest = list(results)
    assert [first] + rest == [x * x + 1 for x in range(12)]
    assert sorted(started) == list(range(12))
    # one consumed, six (2 per thread) submitted beyond it at most
    assert ahead <= 1 + 2 * 3, ahead
    assert [(t.description, t.tasks) for t in engine.timings] == [("squares", 12)]


def test_one_worker_and_no_scheduler_is_the_serial_engine():
    with open_engine(1, None) as engine:
        assert isinstance(engine, SerialEngine)


@pytest.mark.parametrize("workers", [0, -3, 1.5, True])
def test_a_worker_count_under_one_or_not_whole_is_refused(workers):
    with pytest.raises(ParameterError) as err:
        check_engine_options(workers, None)
    assert err.value.parameter == "workers"


def test_workers_with_a_scheduler_or_an_empty_scheduler_is_refused():
    with pytest.raises(ParameterError) as err:
        check_engine_options(2, "tcp://127.0.0.1:8786")
    assert err.value.parameter == "workers"
    with pytest.raises(ParameterError) as err:
        check_engine_options(1, "  ")
    assert err.value.parameter == "scheduler"


@pytest.mark.parametrize("workers", ["0", "-2"])
def test_cli_names_the_workers_flag(tmp_path, workers):
    frame = tmp_path / "missing.tif"  # options are checked before any frame is read
    result = runner.invoke(app, ["build", str(frame), "-o", str(tmp_path / "m.tif"), "--workers", workers])
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"Error: --workers {workers}: must be"), result.output


def test_matcher_spec_reuses_this_process_matcher_and_rebuilds_elsewhere():
    sift = get_matcher("sift")
    spec = MatcherSpec.of("sift", sift)
    assert spec.matcher() is sift
    assert spec.model_sha256 is None
    # A process that never saw this matcher builds its own from the name (what a worker does).
    other = MatcherSpec("sift", None)
    assert other.matcher() is other.matcher()


def test_matcher_spec_refuses_a_model_other_than_the_clients():
    pytest.importorskip("onnxruntime")
    from nacmosaic.match.manifest import bundled_manifest_path

    if bundled_manifest_path() is None:
        pytest.skip("no bundled model installed")
    spec = MatcherSpec("loftr", ("0" * 64, "0" * 64))  # as if the client had loaded other graphs
    with pytest.raises(ModelError, match="differ from the client's"):
        spec.matcher()
