"""Memory sanity checks: refuse work whose arrays cannot fit before allocating them.

A size typed by mistake (``--size 200000``) would otherwise ask numpy for hundreds of GiB and die
with a ``MemoryError`` traceback, or push the machine into swap, minutes into the run.
"""

from __future__ import annotations

import os

from nacbase.errors import ParameterError

#: the share of the memory available now that one step may plan to use (the rest is for the
#: operating system, other processes and this one's own overheads)
USABLE_SHARE = 0.9


def available_bytes() -> int | None:
    """Memory available to a new allocation now (bytes): Linux's ``MemAvailable`` (free memory
    plus reclaimable caches), else free physical pages; None where neither can be read."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024  # the kernel reports kB
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(parameter: str, need_bytes: float, what: str) -> None:
    """Raise ``ParameterError(parameter, ...)`` when ``need_bytes`` exceeds the usable share of
    the memory available now; the message gives both sizes in GiB. ``what`` is the value asked
    for (e.g. "200000x200000"). Does nothing where available memory is unknown."""
    free = available_bytes()
    if free is None or need_bytes <= USABLE_SHARE * free:
        return
    raise ParameterError(parameter, f"{what}: needs about {_gib(need_bytes)} of memory "
                                    f"({int(need_bytes):,} bytes); {_gib(free)} is available")


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB"
