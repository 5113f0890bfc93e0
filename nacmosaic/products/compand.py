"""LROC NAC EDR decompanding: 8-bit companded DN back to linear 12-bit DN.

The camera compands 12-bit DN ``x`` to 8 bits piecewise linearly: in segment ``k``
(``XTERM[k] <= x < XTERM[k+1]``) the stored value is ``floor(BTERM[k] + MTERM[k] * x)``; values
below ``XTERM[0]`` are stored as they are. The label gives the terms (``LRO:XTERM``, ``LRO:MTERM``,
``LRO:BTERM``; the same in an ISIS cube's Archive group as XTerms, MTerms, BTerms).

Inversion follows the ISIS ``lronac2isis`` importer (its ``Import`` routine, which cites Appendix B,
"NAC and WAC Companding Schemes", of the LROC SOC specification): a stored value ``c`` stands for
the bin of linear DN that compand to it, and decompands to the middle of that bin, clipped to the
segment's range and to the 12-bit maximum. A table that does not describe a monotonic, in-range
mapping cannot be inverted and is refused with the reason.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from nacbase.errors import InputError

#: the largest linear DN (12-bit ADC)
MAX_LINEAR_DN = 4095
#: companded values are 8-bit
COMPANDED_LEVELS = 256


class CompandingError(InputError):
    """A product's companding terms cannot be inverted (the message says why)."""


def decompand_table(xterm: Sequence[float], mterm: Sequence[float], bterm: Sequence[float],
                    source: str = "label") -> np.ndarray:
    """Linear DN (float64, length 256) for every companded value 0-255.

    Raises :class:`CompandingError` (naming ``source``) when the terms are missing, of unequal
    length, have a non-positive slope or non-increasing breaks in a segment that stored values
    reach, or give a non-monotonic or out-of-range table.
    """
    x, m, b = (np.asarray(t, dtype=np.float64).ravel() for t in (xterm, mterm, bterm))
    if x.size == 0 or not x.size == m.size == b.size:
        raise CompandingError(f"{source}: companding terms XTERM/MTERM/BTERM missing or of unequal length "
                              f"({x.size}, {m.size}, {b.size}); cannot decompand")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(m)) and np.all(np.isfinite(b))):
        raise CompandingError(f"{source}: companding terms are not all numbers; cannot decompand")
    table = np.array([_decompand_one(c, x, m, b, source) for c in range(COMPANDED_LEVELS)])
    if np.any(np.diff(table) < 0) or table.min() < 0 or table.max() > MAX_LINEAR_DN:
        raise CompandingError(f"{source}: companding terms XTERM={list(x)} MTERM={list(m)} BTERM={list(b)} "
                              "do not give a monotonic 0-4095 table; cannot decompand")
    return table


def _decompand_one(c: int, x: np.ndarray, m: np.ndarray, b: np.ndarray, source: str) -> float:
    """Linear DN for one stored value ``c`` (the middle of its bin)."""
    if c < x[0]:
        return float(c)  # below the first break: stored linearly
    seg = 1  # 1-based segment, as the breaks are x[seg - 1] <= DN < x[seg]
    while seg < x.size and (c - b[seg - 1]) / _slope(m, seg - 1, source, x) >= x[seg]:
        seg += 1
    k = seg - 1
    slope = _slope(m, k, source, x)
    lower = (c - b[k]) / slope
    upper = (c + 1 - b[k]) / slope - 1
    if upper > MAX_LINEAR_DN:
        upper = MAX_LINEAR_DN
    elif seg < x.size and upper >= x[seg] and int(b[seg] + m[seg] * upper) != c:
        upper = x[seg] - 1  # the bin's top lies in the next segment, which stores another value
    lower = max(lower, x[k])
    return (upper + lower) / 2.0


def _slope(m: np.ndarray, k: int, source: str, x: np.ndarray) -> float:
    if not m[k] > 0:
        raise CompandingError(f"{source}: companding segment {k + 1} has slope MTERM={m[k]:g} (must be > 0; "
                              f"XTERM={list(x)}); cannot decompand")
    if k + 1 < x.size and not x[k + 1] > x[k]:
        raise CompandingError(f"{source}: companding breaks XTERM={list(x)} do not increase; cannot decompand")
    return float(m[k])


def compand(linear_dn: np.ndarray, xterm: Sequence[float], mterm: Sequence[float],
            bterm: Sequence[float]) -> np.ndarray:
    """The camera's forward companding of linear DN (0-4095) to 8-bit values; used to check
    and to build test products."""
    x, m, b = (np.asarray(t, dtype=np.float64) for t in (xterm, mterm, bterm))
    dn = np.asarray(linear_dn, dtype=np.float64)
    out = dn.copy()
    for k in range(x.size):
        top = x[k + 1] if k + 1 < x.size else np.inf
        sel = (dn >= x[k]) & (dn < top)
        out[sel] = np.floor(b[k] + m[k] * dn[sel])
    return np.clip(out, 0, COMPANDED_LEVELS - 1).astype(np.uint8)
