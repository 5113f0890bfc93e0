"""Where build's independent tasks run: one after another in this process
(:class:`SerialEngine`, the default and ``--workers 1``), or as Dask tasks (:class:`DaskEngine`)
on a local cluster this process starts and stops (``--workers N``) or on an existing
``dask.distributed`` scheduler (``--scheduler ADDRESS``).

Both engines offer one operation, :meth:`map`: ``fn(item, *args)`` for every item, the results
yielded **in the order of the items**. The caller consumes them exactly as its serial loop did,
so nothing downstream (the pair cache, the adjustment, the order tiles are written in) can see
which worker finished first, and a Dask build writes the same bytes as a serial one. ``fn`` must
be a module-level function and items and ``args`` picklable (Dask sends them to other processes).

Tiles come back to the client
    Compositing tasks return their tile (a ``tile x tile`` array of the mosaic dtype, 1 MiB for
    1024 px uint8, 4 MiB as float32) and the client writes it into the working GeoTIFF, which it
    then copies to the COG. Workers could instead write tiles into a temporary tiled file, but one
    GeoTIFF cannot take concurrent writers, so that means one file per tile on a filesystem every
    worker can write and the client can read, and a merge pass that reads every pixel once more.
    A returned tile costs its size on the network, small beside the minutes of warping and
    blending behind it, needs no shared writable storage (workers only read the frames), and
    leaves the file written once, in tile order, by one process. The client's memory stays
    bounded: ``bounded=True`` keeps at most :data:`IN_FLIGHT_PER_THREAD` tasks per worker thread
    submitted but not yet consumed.

Lost workers
    When a worker process dies, the scheduler hands its tasks to the remaining workers (and a
    local cluster's nanny starts a new worker process); :meth:`DaskEngine.map` just waits longer.
    A task whose workers die ``distributed.scheduler.allowed-failures`` times (default 3) is
    given up, and the build stops with a :class:`ClusterError`. Pair results are saved by the
    caller as they arrive, so a stopped build resumes from ``<out>.work/``.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator

from nacbase.errors import NacMosaicError, ParameterError, first_line
from nacbase.progress import track

log = logging.getLogger(__name__)

#: seconds to wait for a scheduler to answer: a live one answers in milliseconds
CONNECT_TIMEOUT_S = 5.0
#: seconds to wait for a scheduler that answers but has no worker yet (workers still starting)
WORKER_WAIT_S = 30.0
#: tasks per worker thread kept submitted ahead of the consumer with ``bounded=True``: one running,
#: one queued so the thread never idles while a result travels back
IN_FLIGHT_PER_THREAD = 2
#: threads of each local worker process: one, so ONNX Runtime and OpenCV inside a task are the
#: only parallelism within a process (their own thread pools), and killing a process kills one task
LOCAL_THREADS_PER_WORKER = 1
#: where a local scheduler serves its HTTP routes (it always serves some: health, metrics): a free
#: loopback port, so builds running side by side never collide on Dask's default 8787
LOCAL_HTTP_ADDRESS = "127.0.0.1:0"


class ClusterError(NacMosaicError, RuntimeError):
    """The Dask cluster could not run a task (its workers kept dying, or cannot import nacmosaic)."""


@dataclass
class StageTiming:
    """Wall time (seconds) of one :meth:`map` call over ``tasks`` items, from the first request
    for a result to the last result."""

    description: str
    tasks: int
    seconds: float


class SerialEngine:
    """Runs every task in this process, in order: today's single-process build."""

    workers = 1

    def __init__(self) -> None:
        self.timings: list[StageTiming] = []

    def map(self, fn: Callable, items: Iterable, description: str, *args, bounded: bool = False,
            threads: int = 1) -> Iterator:
        """``fn(item, *args)`` for each item, results in item order, with a progress bar.
        ``threads``: tasks run at once on threads of this process, at most
        :data:`IN_FLIGHT_PER_THREAD` per thread ahead of the consumer (``bounded`` is accepted for
        the same interface: results are always held that few at a time). It pays only for tasks
        whose work releases the GIL (numpy, OpenCV and GDAL do: compositing tiles)."""
        items = list(items)
        if threads > 1 and len(items) > 1:
            results = _threaded(fn, items, args, threads)
        else:
            results = (fn(item, *args) for item in items)
        return _timed(self, description, len(items), track(results, description, len(items)))

    def close(self) -> None:
        """Nothing to release."""

    def __enter__(self) -> "SerialEngine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class DaskEngine:
    """Runs tasks on a ``dask.distributed`` cluster through ``client``; closes ``cluster`` (a
    local one this engine started) on :meth:`close`. Make one with :meth:`local` or
    :meth:`connect`."""

    def __init__(self, client, cluster=None) -> None:
        self.client, self.cluster = client, cluster
        self.timings: list[StageTiming] = []

    @classmethod
    def local(cls, workers: int) -> "DaskEngine":
        """A local cluster of ``workers`` processes of one thread each, bound to the loopback
        interface only; stopped by :meth:`close`."""
        from distributed import Client, LocalCluster

        cluster = LocalCluster(n_workers=workers, threads_per_worker=LOCAL_THREADS_PER_WORKER, processes=True,
                               host="127.0.0.1", dashboard_address=LOCAL_HTTP_ADDRESS, silence_logs=logging.ERROR)
        try:
            return cls(Client(cluster), cluster)
        except BaseException:
            cluster.close()
            raise

    @classmethod
    def connect(cls, address: str) -> "DaskEngine":
        """The running scheduler at ``address`` (e.g. ``tcp://HOST:8786``). Raises
        :class:`ParameterError` (``scheduler``) when nothing answers within
        :data:`CONNECT_TIMEOUT_S` or no worker joins within :data:`WORKER_WAIT_S`, and
        :class:`ClusterError` when a worker runs another nacmosaic version."""
        from distributed import Client

        try:
            client = Client(address, timeout=CONNECT_TIMEOUT_S)
        except (OSError, ValueError, TypeError) as err:  # refused, timed out, or not an address
            reason = first_line(err, 160)
            raise ParameterError("scheduler", f"{address}: no Dask scheduler answered within "
                                 f"{CONNECT_TIMEOUT_S:g} s ({reason})") from None
        engine = cls(client)
        try:
            engine._check_workers(address)
        except BaseException:
            client.close()
            raise
        return engine

    def _check_workers(self, address: str) -> None:
        """Wait for a worker, then check every worker imports the client's nacmosaic version."""
        import nacmosaic

        try:
            self.client.wait_for_workers(1, timeout=WORKER_WAIT_S)
        except (OSError, TimeoutError):
            raise ParameterError("scheduler", f"{address}: the scheduler has no workers (none joined within "
                                 f"{WORKER_WAIT_S:g} s; start some with `dask worker {address}`)") from None
        versions = self.client.get_versions(packages=["nacmosaic"])
        for worker, info in versions["workers"].items():
            theirs = info.get("packages", {}).get("nacmosaic")
            if theirs != nacmosaic.__version__:
                raise ClusterError(f"{address}: worker {worker} has nacmosaic {theirs}, this client "
                                   f"{nacmosaic.__version__}; install the same version on every worker")

    @property
    def workers(self) -> int:
        """Worker threads the scheduler knows now."""
        return sum(self.client.nthreads().values())

    def map(self, fn: Callable, items: Iterable, description: str, *args, bounded: bool = False,
            threads: int = 1) -> Iterator:
        """``fn(item, *args)`` for each item as Dask tasks, results yielded in item order with a
        progress bar. Without ``bounded`` every task is submitted at once (small results: pairs);
        with it, at most :data:`IN_FLIGHT_PER_THREAD` per worker thread are submitted but not
        yet consumed (large results: tiles). ``threads`` is accepted for the same interface: the
        cluster's workers set their own threads."""
        items = list(items)
        limit = max(IN_FLIGHT_PER_THREAD * max(self.workers, 1), 1) if bounded else max(len(items), 1)
        results = self._ordered(fn, items, args, limit)
        return _timed(self, description, len(items), track(results, description, len(items)))

    def _ordered(self, fn: Callable, items: list, args: tuple, limit: int) -> Iterator:
        pending: deque = deque()
        submitted = 0
        try:
            while submitted < len(items) or pending:
                while submitted < len(items) and len(pending) < limit:
                    # pure=False: a fresh key per task, and no hashing of the arguments
                    pending.append(self.client.submit(fn, items[submitted], *args, pure=False))
                    submitted += 1
                future = pending.popleft()
                yield _result(future, fn)
        finally:
            for future in pending:
                future.cancel()

    def close(self) -> None:
        """Disconnect, and stop the local cluster if this engine started it."""
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def __enter__(self) -> "DaskEngine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _threaded(fn: Callable, items: list, args: tuple, threads: int) -> Iterator:
    """``fn(item, *args)`` on a pool of ``threads`` threads, yielded in item order, with at most
    :data:`IN_FLIGHT_PER_THREAD` per thread submitted but not yet consumed (memory stays bounded
    whatever the consumer's pace). Tasks not yet started when the consumer stops are cancelled."""
    from concurrent.futures import ThreadPoolExecutor

    limit = IN_FLIGHT_PER_THREAD * threads
    pending: deque = deque()
    submitted = 0
    with ThreadPoolExecutor(max_workers=threads) as pool:
        try:
            while submitted < len(items) or pending:
                while submitted < len(items) and len(pending) < limit:
                    pending.append(pool.submit(fn, items[submitted], *args))
                    submitted += 1
                yield pending.popleft().result()
        finally:
            for future in pending:
                future.cancel()


def _result(future, fn: Callable):
    """The result of ``future``; the cluster's own failures become one-line :class:`ClusterError`s
    (a task's :class:`NacMosaicError` passes through as it was raised on the worker)."""
    from distributed import KilledWorker

    try:
        return future.result()
    except KilledWorker as err:
        raise ClusterError(f"a {fn.__name__} task lost its worker process too often ({err}); the workers may be "
                           "running out of memory") from None
    except ModuleNotFoundError as err:
        raise ClusterError(f"a worker cannot import {err.name!r}: install nacmosaic (the same version) on "
                           "every worker") from None


def _timed(engine, description: str, tasks: int, results: Iterator) -> Iterator:
    """Pass ``results`` through, appending a :class:`StageTiming` to ``engine.timings`` when the
    last one arrives (a consumer that zips the results with its own list never asks for more)."""
    t0 = time.perf_counter()
    if tasks == 0:
        engine.timings.append(StageTiming(description, 0, 0.0))
    for k, result in enumerate(results, 1):
        if k == tasks:
            engine.timings.append(StageTiming(description, tasks, time.perf_counter() - t0))
        yield result


def open_engine(workers: int = 1, scheduler: str | None = None):
    """The engine for ``--workers`` / ``--scheduler``: the scheduler at ``scheduler`` when given,
    else a local cluster of ``workers`` processes when more than one, else :class:`SerialEngine`.
    Use it as a context manager (a local cluster stops at its end)."""
    if scheduler:
        return DaskEngine.connect(scheduler)
    if workers > 1:
        return DaskEngine.local(workers)
    return SerialEngine()


def check_engine_options(workers, scheduler: str | None) -> None:
    """Raise :class:`ParameterError` for a worker count under 1, or a count above 1 together
    with a scheduler (whose own workers run the tasks)."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ParameterError("workers", f"{workers}: must be a whole number of at least 1 (1 = this process only)")
    if scheduler is not None and not str(scheduler).strip():
        raise ParameterError("scheduler", "is empty: give an address such as tcp://HOST:8786")
    if scheduler is not None and workers != 1:
        raise ParameterError("workers", f"{workers}: cannot be combined with a scheduler, whose own workers run "
                             "the tasks")
