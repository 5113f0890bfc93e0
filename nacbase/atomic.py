"""Atomic output: write to a temporary sibling, then rename over the final path.

An interrupted run therefore never leaves a half-written output under the final name, and an
existing file is only replaced once the new one is complete.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Iterator, Sequence

from nacbase.errors import OutputError, first_line

#: free space (bytes) below which a failed write is taken for a full disk: less than one block
#: of the mosaic's working file (1024 x 1024 float32, 4 MiB) with its overviews, rounded up
FULL_DISK_BYTES = 8 * 2**20
#: what tempfile.mkstemp puts between prefix and suffix (8 characters of this alphabet)
_RANDOM_PART = r"[a-z0-9_]{8}"
#: side files a format driver may add to a temporary's name while writing it (GDAL's COG driver
#: builds overviews in ``NAME.ovr.tmp`` and ``NAME.msk.ovr.tmp``; ``.aux.xml`` holds statistics)
_DRIVER_SIDE_FILES = r"(\.msk)?(\.ovr\.tmp|\.ovr|\.aux\.xml)?"


def check_output_path(
    output: str | os.PathLike,
    inputs: Sequence[str | os.PathLike] = (),
    overwrite: bool = False,
) -> Path:
    """Validate an output path before any work starts.

    Raises :class:`OutputError` if ``output`` is one of ``inputs`` (same file after resolving
    links), or exists and ``overwrite`` is false. Returns the output as a :class:`Path`.
    """
    out = Path(output)
    out_resolved = out.resolve()
    for item in inputs:
        p = Path(item)
        if p.resolve() == out_resolved or (p.exists() and out.exists() and os.path.samefile(p, out)):
            raise OutputError(f"{out}: output path is also an input; refusing to overwrite an input")
    if out.exists() and not overwrite:
        raise OutputError(f"{out}: already exists (pass --overwrite to replace it)")
    if out.exists() and out.is_dir():
        raise OutputError(f"{out}: is a directory, expected a file path")
    check_writable(out)
    return out


def check_writable(output: str | os.PathLike) -> Path:
    """Raise :class:`OutputError` unless a file can be created beside ``output``: in its folder,
    or in the nearest existing folder above it when the folder is still to be made. Probes with an
    unnamed temporary file (``O_TMPFILE`` where Linux has it), so it also catches read-only mounts,
    which ``os.access`` misses for root, and leaves nothing behind. Returns that folder."""
    folder = Path(output).absolute().parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as err:
        reason = err.strerror or type(err).__name__
        raise OutputError(f"{output}: cannot write in {folder} ({reason.lower()})") from None
    return folder


@contextlib.contextmanager
def atomic_output(final_path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path in the same directory as ``final_path``; on success rename it over
    ``final_path`` (``os.replace``, atomic on POSIX), on error delete it.

    ``suffix`` defaults to the final path's suffix so that format drivers chosen by extension
    (GDAL, PIL) still work on the temporary name.
    """
    final = Path(final_path)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.stem}.", suffix=_suffix(final, suffix), dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        # mkstemp creates 0600 files; give outputs the usual permissions (0666 minus umask).
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, final)
    except BaseException as err:
        for leftover in [tmp, *_driver_side_files(tmp)]:
            with contextlib.suppress(FileNotFoundError):
                leftover.unlink()
        if isinstance(err, OSError) and not isinstance(err, OutputError) and err.errno == errno.ENOSPC:
            raise write_failure(final, err) from None
        raise


def write_failure(path: str | os.PathLike, err: BaseException, what: str = "write") -> OutputError:
    """The one-line :class:`OutputError` for a failed write of ``path``: "no space left on device
    writing PATH (N MB free)" when the disk is full (``ENOSPC``, or under :data:`FULL_DISK_BYTES`
    free: GDAL reports a full disk only as a failed write), else ``PATH: cannot WHAT (cause)``,
    with the cause GDAL chained rather than its "See previous exception" wrapper."""
    path = Path(path)
    folder = path.parent if path.parent.exists() else Path(".")
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        free = None
    if getattr(err, "errno", None) == errno.ENOSPC or (free is not None and free < FULL_DISK_BYTES):
        return OutputError(f"no space left on device writing {path} ({(free or 0) / 1e6:.1f} MB free)")
    cause = err.__cause__ or err
    return OutputError(f"{path}: cannot {what} ({first_line(cause)})")


def _suffix(final: Path, suffix: str | None) -> str:
    return ("".join(final.suffixes) or ".tmp") if suffix is None else suffix


def _driver_side_files(tmp: Path) -> list[Path]:
    pattern = re.compile(re.escape(tmp.name) + _DRIVER_SIDE_FILES + "$")
    return [p for p in tmp.parent.glob(glob_escape(tmp.name) + ".*") if pattern.match(p.name)]


def glob_escape(name: str) -> str:
    """``name`` with glob's special characters ([, ], *, ?) made literal."""
    return re.sub(r"([\[\]*?])", r"[\1]", name)


def stale_temporaries(final_path: str | os.PathLike, suffix: str | None = None) -> list[Path]:
    """The temporaries :func:`atomic_output` (with the same ``suffix``) made for ``final_path``
    that are still there (a killed run's: hidden ``.STEM.XXXXXXXX.SUFFIX`` siblings and the
    driver side files beside them, e.g. ``.ovr.tmp``). Only remove them while no other process
    can be writing ``final_path``."""
    final = Path(final_path)
    prefix = f".{final.stem}."
    pattern = re.compile(re.escape(prefix) + _RANDOM_PART + re.escape(_suffix(final, suffix)) + _DRIVER_SIDE_FILES + "$")
    return sorted(p for p in final.parent.glob(glob_escape(prefix) + "*") if pattern.match(p.name) and p.is_file())
