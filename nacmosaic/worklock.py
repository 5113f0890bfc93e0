"""One build at a time per output: an exclusive lock on ``<out>.work/`` and the run's scratch names.

Two builds writing the same output used to share one scratch file and corrupt each other. A
build now holds an OS lock (``fcntl.flock``) on ``<out>.work/build.lock`` from start to end; a
second build of the same output fails at once with one line naming the output. The kernel drops
the lock when its process ends, however it ends (also SIGKILL), so a killed build never blocks
the next one, and whatever scratch the work folder holds when the lock is taken belongs to no
live run: :meth:`WorkLock.acquire` removes it. Each run's scratch files carry its own random
name (:meth:`WorkLock.scratch`), so nothing of one run is ever opened by another.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import tempfile
from pathlib import Path

from nacbase.atomic import stale_temporaries
from nacbase.errors import OutputError

log = logging.getLogger(__name__)

#: the lock file's name inside the work folder (kept between runs: deleting a lock file another
#: process has open would let two runs lock different files of the same name)
LOCK_NAME = "build.lock"
#: every scratch file of a run starts with this, so a later run can tell them from the pair cache
SCRATCH_PREFIX = "scratch."
#: the one scratch name every run shared before runs had their own (left by older versions)
LEGACY_SCRATCH = ("mosaic.tiles.tif",)
#: attempts at locking when the lock file is replaced under us between open and flock
_LOCK_ATTEMPTS = 5


class WorkLock:
    """The exclusive lock of a build on its work folder ``<out>.work`` (see the module doc).
    Use as a context manager; ``output`` is only named in messages."""

    def __init__(self, workdir: Path, output: Path):
        self.workdir, self.output = Path(workdir), Path(output)
        self.path = self.workdir / LOCK_NAME
        self._fd: int | None = None
        self._created_dir = False

    def __enter__(self) -> "WorkLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def acquire(self) -> None:
        """Take the lock (OutputError when another live process holds it), then remove the
        scratch files that killed runs left behind."""
        self._created_dir = not self.workdir.exists()
        try:
            self.workdir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise OutputError(f"{self.workdir}: cannot create the build's work folder ({err.strerror})") from None
        for _ in range(_LOCK_ATTEMPTS):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            except OSError as err:
                raise OutputError(f"{self.path}: cannot open the build's lock file ({err.strerror})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_pid(fd)
                os.close(fd)
                raise OutputError(f"{self.output}: another build is writing this output (pid {holder}, lock "
                                  f"{self.path}); wait for it to finish or choose another --output") from None
            if _same_file(fd, self.path):
                break
            os.close(fd)  # the file was removed and made again between our open and flock
        else:
            raise OutputError(f"{self.path}: could not lock the work folder (its lock file keeps changing)")
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        remove_stale_scratch(self.workdir)

    def release(self) -> None:
        """Drop the lock; a work folder this run made and left empty (an early failure) is removed."""
        if self._fd is None:
            return
        try:
            if self._created_dir and _only_lock_inside(self.workdir):
                # still locked, so no other run has this lock file open with the lock
                self.path.unlink(missing_ok=True)
                with contextlib.suppress(OSError):
                    self.workdir.rmdir()
        finally:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def scratch(self, stem: str, suffix: str) -> Path:
        """A new, empty scratch file of this run in the work folder (``scratch.STEM.XXXX.SUFFIX``);
        the caller removes it. Requires the lock."""
        if self._fd is None:
            raise RuntimeError("WorkLock.scratch needs the lock held")
        fd, name = tempfile.mkstemp(prefix=f"{SCRATCH_PREFIX}{stem}.", suffix=suffix, dir=self.workdir)
        os.close(fd)
        return Path(name)


def remove_stale_scratch(workdir: Path) -> list[Path]:
    """Remove the scratch files in ``workdir`` (and the atomic-write temporaries of its pair
    cache); call only with the work folder locked. Returns what was removed."""
    stale = [p for p in Path(workdir).glob(f"{SCRATCH_PREFIX}*") if p.is_file()]
    stale += [Path(workdir) / name for name in LEGACY_SCRATCH if (Path(workdir) / name).is_file()]
    # an atomic write into the pair cache is a hidden sibling of its .npz (nacbase.atomic)
    stale += [p for p in (Path(workdir) / "pairs").glob(".*") if p.is_file()]
    for p in stale:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
    if stale:
        log.info("removed %d scratch file(s) a stopped build left in %s", len(stale), workdir)
    return stale


def _read_pid(fd: int) -> str:
    with contextlib.suppress(OSError, ValueError):
        text = os.pread(fd, 32, 0).decode().strip()
        if text:
            return text
    return "unknown"


def _same_file(fd: int, path: Path) -> bool:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    own = os.fstat(fd)
    return (own.st_dev, own.st_ino) == (st.st_dev, st.st_ino)


def _only_lock_inside(workdir: Path) -> bool:
    try:
        return [p.name for p in workdir.iterdir()] == [LOCK_NAME]
    except OSError:
        return False


def remove_stale_temporaries(finals) -> list[Path]:
    """Remove the hidden temporaries that killed runs left beside each of the output paths
    ``finals`` (:func:`nacbase.atomic.stale_temporaries`); call only with the lock held, so no
    live build of the same output is writing them. Returns what was removed."""
    stale = [p for final in finals for p in stale_temporaries(final)]
    for p in stale:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
    if stale:
        log.info("removed %d temporary file(s) a stopped build left: %s", len(stale), ", ".join(p.name for p in stale))
    return stale
