"""Atomic output: write to a temporary sibling, then rename over the final path.

An interrupted run therefore never leaves a half-written output under the final name, and an
existing file is only replaced once the new one is complete.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator, Sequence

from nacbase.errors import OutputError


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
    return out


@contextlib.contextmanager
def atomic_output(final_path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path in the same directory as ``final_path``; on success rename it over
    ``final_path`` (``os.replace``, atomic on POSIX), on error delete it.

    ``suffix`` defaults to the final path's suffix so that format drivers chosen by extension
    (GDAL, PIL) still work on the temporary name.
    """
    final = Path(final_path)
    final.parent.mkdir(parents=True, exist_ok=True)
    if suffix is None:
        suffix = "".join(final.suffixes) or ".tmp"
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.stem}.", suffix=suffix, dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        # mkstemp creates 0600 files; give outputs the usual permissions (0666 minus umask).
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
