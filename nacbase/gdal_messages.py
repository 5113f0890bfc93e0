"""GDAL's and libtiff's messages on a failed write: kept off the terminal, and not lost.

When a write fails (a full disk), libtiff reports it twice: once through GDAL, which rasterio
turns into the exception our commands word as one line ("no space left on device writing X
(N MB free)"), and once through libtiff's process-wide default handler, which prints
``_tiffWriteProc: No space left on device.`` straight to the C ``stderr`` for every failed
block, whatever Python does with its logs. :func:`quiet_libtiff_terminal` replaces that default
handler, in the libtiff this process has loaded (rasterio's bundled copy or the system's), with
one that records the failure and logs it at debug level; GDAL's own per-file handler is not
touched.

Some failed block writes reach only that default handler: GDAL's COG driver on a full disk
finishes its copy without an error, leaving a file whose blocks end past its end.
:func:`gdal_failures` collects what GDAL signals and what libtiff recorded meanwhile, so that the
caller can refuse such a file instead of renaming it into place.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
from pathlib import Path
from typing import Iterator

log = logging.getLogger(__name__)

#: where Linux lists the files this process has mapped (its loaded shared libraries among them)
_MAPS = Path("/proc/self/maps")
#: the name every libtiff build's shared object starts with (``libtiff.so.6``, ``libtiff-HASH.so.6``)
_LIBTIFF_PREFIX = "libtiff"
#: the logger rasterio reports GDAL's errors through, and the words of its report of a GDAL error
_RASTERIO_ERRORS = "rasterio._err"
_GDAL_ERROR = "GDAL signalled an error"

_quieted = False


def loaded_libtiffs() -> list[str]:
    """Paths of the libtiff shared objects mapped into this process (none off Linux, or before
    rasterio is imported)."""
    try:
        lines = _MAPS.read_text().splitlines()
    except OSError:
        return []
    paths = {line.split(None, 5)[5] for line in lines if len(line.split(None, 5)) == 6}
    return sorted(p for p in paths if Path(p).name.startswith(_LIBTIFF_PREFIX) and ".so" in Path(p).name)


#: libtiff's error handler type: void (*)(const char *module, const char *fmt, va_list ap)
_HANDLER = ctypes.CFUNCTYPE(None, ctypes.c_char_p, ctypes.c_char_p, ctypes.c_void_p)
#: how many errors libtiff has reported since the process started quieting it, and the module
#: (e.g. ``_tiffWriteProc``) of the latest
_recorded = {"count": 0, "last": ""}


def _record(module: bytes | None, fmt: bytes | None, _args) -> None:
    name = (module or b"libtiff").decode("utf-8", "replace")
    _recorded["count"] += 1
    _recorded["last"] = name
    log.debug("libtiff error in %s (%s)", name, (fmt or b"").decode("utf-8", "replace"))


_handler = _HANDLER(_record)  # kept referenced: libtiff holds the pointer for the process's life


def quiet_libtiff_terminal() -> int:
    """Replace libtiff's default error handler (``TIFFSetErrorHandler``) in every libtiff this
    process has loaded with one that records the failing module (for :func:`gdal_failures`) and
    logs it at debug level instead of printing it; imports rasterio first so that its libtiff is
    among them. Idempotent. Returns how many libraries were quieted (0 where none could be found:
    the messages then stay on the terminal)."""
    global _quieted
    import rasterio  # noqa: F401  (loads GDAL and its libtiff)

    if _quieted:
        return 0
    done = 0
    for path in loaded_libtiffs():
        try:
            lib = ctypes.CDLL(path)
            lib.TIFFSetErrorHandler.restype = ctypes.c_void_p
            lib.TIFFSetErrorHandler.argtypes = [_HANDLER]
            lib.TIFFSetErrorHandler(_handler)
            done += 1
        except (OSError, AttributeError) as err:  # not a libtiff we can call: leave it printing
            log.debug("cannot quiet %s: %s", path, err)
    _quieted = True
    return done


class _Collector(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if text.startswith(_GDAL_ERROR):
            self.messages.append(text)


@contextlib.contextmanager
def gdal_failures() -> Iterator[list[str]]:
    """Collect, in the yielded list (complete once the ``with`` block has ended), the errors GDAL
    signals inside the block (as rasterio reports them: "GDAL signalled an error: err_no=1,
    msg='...'") and those libtiff reports only to its process-wide handler ("libtiff error in
    _tiffWriteProc": a block write that failed, which GDAL itself may never hear of); they are
    kept from the log meanwhile, as the caller words them. Quiets libtiff's terminal printer
    (:func:`quiet_libtiff_terminal`) to record its errors."""
    quiet_libtiff_terminal()
    logger = logging.getLogger(_RASTERIO_ERRORS)
    collector = _Collector()
    level, propagate = logger.level, logger.propagate
    logger.addHandler(collector)
    logger.setLevel(logging.DEBUG)
    logger.propagate = False
    start = _recorded["count"]
    try:
        yield collector.messages
    finally:
        logger.removeHandler(collector)
        logger.setLevel(level)
        logger.propagate = propagate
        if _recorded["count"] > start:
            collector.messages.append(f"libtiff error in {_recorded['last']}")
