"""Cast shadows on a height grid at sub-pixel precision, for a point sun or the solar disk.

Conventions (docs/conventions.md): arrays are ``[row, col]``, image axes x right (col), y down
(row); heights are metres, ``pixel_size`` metres per pixel; a grid value belongs to its pixel
centre. The sun's horizontal direction ``(dx, dy)`` is a unit vector in image axes pointing
towards the sun; elevations are degrees.

Horizon scan on exact sun lines
-------------------------------
The grid is turned by a multiple of 90 deg so the sun lies within 45 deg of +x. Sun lines are
the exact straight lines of slope ``s = dy/dx`` that cross every column ``c`` at row
``L + c s`` (``L`` an integer line index): in each column they lie exactly one pixel apart. A
line's height at column ``c`` is the linear interpolation between the two pixel centres of that
column that bracket it, so a plane is sampled without error. Along each line a reverse
cumulative max of ``g = height - t tan(e)`` (``t`` metres towards the sun) gives the highest
sun-line intercept strictly nearer the sun; a pixel's own horizon is that value interpolated
between the two lines that pass above and below its centre in its column, and its *margin* is
horizon minus its own exact ``g``: positive means the sun direction at elevation ``e`` is
blocked. Every pixel is thus tested on the line through its own centre (to the linear
interpolation across one pixel), at every azimuth. The grid is continued by one pixel by
linear extrapolation (:func:`extend_grid`) so that lines bracket the border pixels too; beyond
that nothing casts a shadow. Border pixels stay approximate where a bracketing line leaves the
grid before their own line does (it then brings no horizon, and they count as lit).

The old scan put every pixel on a *digital* line (row offset rounded), which moved each pixel
up to half a pixel across the sun line by an amount that depends on the column alone (row alone
after the 90 deg turns). On terrain that slopes across the sun direction near grazing, that
error is a height error of up to ``lateral slope x pixel size`` and flipped the test for whole
rows at a time: the rows of 1-px shadow slivers in the NAC samples.

Solar disk
----------
The margin ``M(tan e) = max_j (h_j - h_i - d_ij tan e)`` of a pixel falls with ``tan e`` and is
linear wherever one occluder dominates. It is evaluated at :data:`DISK_SAMPLES` elevations
across the disk; its zero (secant between the samples that bracket it) is the horizon
elevation ``a`` in the sun's azimuth, and the lit share is the area of the uniform disk above a
horizontal line at ``a`` (:func:`disk_fraction_above`). The horizon is taken as level across
the disk's 0.53 deg of azimuth.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

#: Apparent angular radius of the sun seen from the Moon, degrees (0.533 deg disk at 1 AU).
SUN_RADIUS_DEG = 0.2665
#: Elevations sampled across the solar disk (edges included); the horizon between two samples
#: is their secant, exact when one occluder dominates, and an upper bound on the horizon where
#: nearer and farther occluders take turns (5: mean error 0.014 in the lit share on penumbra
#: pixels of the NAC sample DEM at 3 deg, against 0.058 with 3 and 0.003 with 9).
DISK_SAMPLES = 5
# Height tolerance so that exactly flat or exactly grazing terrain is not self-shadowed: this
# fraction of the largest height (float round-off) plus this fraction of the scan's total
# sun-line drop.
_HEIGHT_RTOL = 1e-6
_DROP_RTOL = 1e-9
# Elements per block of sun lines (bounds temporary memory: about a dozen float64 arrays of
# this size are alive at once, ~100 MB).
_BLOCK_ELEMENTS = 1 << 20
# Height of a sun-line sample off the grid: finite (so weights of 0 and 1 mix it exactly) and
# far below any terrain, so it never casts a shadow and a horizon mixed with it is none.
_NO_TERRAIN = -1e30
# Sun-line row offsets within this of an integer are snapped to it (cardinal and diagonal suns
# then read pixel centres exactly instead of a vanishing share of the next row).
_SNAP = 1e-9

Reducer = Callable[[Sequence[np.ndarray]], np.ndarray]


def disk_fraction_above(u) -> np.ndarray:
    """Share of a uniform disk above a horizontal line ``u`` radii above its centre, float64:
    ``(acos u - u sqrt(1 - u^2)) / pi`` for ``u`` clipped to [-1, 1] (1 below the disk, 0 above)."""
    u = np.clip(np.asarray(u, dtype=np.float64), -1.0, 1.0)
    return (np.arccos(u) - u * np.sqrt(1.0 - u * u)) / math.pi


def disk_elevations(elevation_deg: float, radius_deg: float = SUN_RADIUS_DEG,
                    samples: int = DISK_SAMPLES) -> np.ndarray:
    """Elevations (degrees, ascending) at which :func:`sunlit_fraction` tests the horizon: evenly
    from the disk's lower to its upper edge, kept below 90 deg."""
    e = elevation_deg + radius_deg * np.linspace(-1.0, 1.0, samples)
    return np.minimum(e, 89.999)


def _tolerance(h: np.ndarray, ps: float, tan_max: float) -> float:
    """Margin (metres) below which a pixel counts as lit, see ``_HEIGHT_RTOL``."""
    cols = max(h.shape)
    return _HEIGHT_RTOL * (1.0 + float(np.max(np.abs(h)))) + _DROP_RTOL * ps * cols * max(tan_max, 0.0)


def shadow_scan(h: np.ndarray, ps: float, direction: tuple[float, float], tans: Sequence[float],
                reduce: Reducer, dtype) -> np.ndarray:
    """Margins of every pixel at each sun slope in ``tans`` (tan of elevations), combined per
    pixel by ``reduce(margins) -> values``; returns those values as ``dtype`` (H, W).

    ``h`` float32 (H, W) metres, ``ps`` metres per pixel, ``direction`` the unit (dx, dy) towards
    the sun in image axes. The terrain is the grid continued by one pixel (:func:`extend_grid`);
    beyond that nothing casts a shadow.
    """
    d = np.asarray(direction, dtype=np.float64)
    # np.rot90(a, 1) maps pixel (x, y) to (y, W-1-x), so a direction (dx, dy) becomes (dy, -dx).
    dirs = [d]
    for _ in range(3):
        px, py = dirs[-1]
        dirs.append(np.array([py, -px]))
    k = int(np.argmax([q[0] for q in dirs]))
    ux, uy = dirs[k]
    hr = np.ascontiguousarray(np.rot90(extend_grid(h), k))
    out = _scan_east(hr, ps, float(ux), float(uy), [float(t) for t in tans], reduce, dtype)
    return np.ascontiguousarray(np.rot90(out, -k)[1:-1, 1:-1])


def extend_grid(h: np.ndarray) -> np.ndarray:
    """``h`` continued by one pixel on every side by linear extrapolation (``2 h_edge - h_next``),
    float32 (H + 2, W + 2): the sun lines that bracket border pixels then run over terrain too,
    and a plane stays a plane."""
    return np.pad(h, 1, mode="reflect", reflect_type="odd")


def _shear(cols: int, slope: float) -> tuple[np.ndarray, np.ndarray]:
    """Per column: integer row offset ``k`` and fraction ``f`` (0 <= f < 1) of the sun lines,
    ``c * slope = k + f``."""
    off = np.arange(cols) * slope
    near = np.rint(off)
    off = np.where(np.abs(off - near) < _SNAP, near, off)
    k = np.floor(off)
    return k.astype(np.int64), off - k


def _line_heights(flat: np.ndarray, rows: int, cols: int, lines: np.ndarray, k: np.ndarray,
                  f: np.ndarray) -> np.ndarray:
    """Heights (float64 (len(lines), cols), :data:`_NO_TERRAIN` off the grid) of sun lines
    ``lines`` at every column: linear between the pixel centres at rows ``L + k`` and ``L + k + 1``."""
    y0 = lines[:, None] + k[None, :]
    exact = (f == 0.0)[None, :]
    inside = (y0 >= 0) & ((y0 + 1 < rows) | (exact & (y0 < rows)))
    col = np.arange(cols)[None, :]
    i0 = np.where(inside, y0 * cols + col, 0)
    i1 = np.where(inside & ~exact, i0 + cols, i0)
    a = flat[i0].astype(np.float64)
    a += (flat[i1] - a) * f[None, :]
    a[~inside] = _NO_TERRAIN
    return a


def _upstream_max(g: np.ndarray) -> np.ndarray:
    """Max of ``g`` over the columns strictly to the right (nearer the sun); :data:`_NO_TERRAIN`
    at the last column."""
    up = np.empty_like(g)
    up[:, -1] = _NO_TERRAIN
    np.maximum.accumulate(g[:, :0:-1], axis=1, out=up[:, -2::-1])
    return up


def _scan_east(h: np.ndarray, ps: float, ux: float, uy: float, tans: list[float], reduce: Reducer,
               dtype) -> np.ndarray:
    """:func:`shadow_scan` for a sun direction (ux, uy) with ux > 0 and |uy| <= ux.

    Pixel (r, c) sits at line coordinate ``r - c s = (r - k - 1) + (1 - f)``: between the lines
    ``r - k - 1`` (weight ``f``) and ``r - k`` (weight ``1 - f``). Blocks of lines overlap by
    one so both lines of each pixel are in the block that holds the lower one. A weighted line
    without terrain upstream (:data:`_NO_TERRAIN`) leaves the pixel without a horizon: only
    pixels of the rim that :func:`extend_grid` adds, and drops again, have one, and the other
    line alone would put them up to a pixel off their own line.
    """
    rows, cols = h.shape
    k, f = _shear(cols, uy / ux)
    w_lo, w_hi = f[None, :], 1.0 - f[None, :]
    flat = h.reshape(-1)
    out = np.zeros(rows * cols, dtype)
    col = np.arange(cols)
    col_t = col * ux * ps  # metres towards the sun of each column at row 0
    line_lo, line_hi = -int(k.max()) - 1, rows - 1 - int(k.min())
    block = max(1, _BLOCK_ELEMENTS // cols)
    for start in range(line_lo, line_hi, block):
        stop = min(start + block, line_hi)  # pixels' lower lines: start .. stop - 1
        lines = np.arange(start, stop + 1)
        heights = _line_heights(flat, rows, cols, lines, k, f)
        line_t = col_t[None, :] + (lines[:, None] + k[None, :] + f[None, :]) * (uy * ps)
        r = lines[:-1, None] + k[None, :] + 1
        inside = (r >= 0) & (r < rows)
        idx = np.where(inside, r * cols + col[None, :], 0)
        own_h = flat[idx].astype(np.float64)
        own_t = col_t[None, :] + r * (uy * ps)
        margins = []
        for tan_e in tans:
            up = _upstream_max(heights - line_t * tan_e)
            margin = up[:-1] * w_lo
            margin += up[1:] * w_hi
            margin -= own_h
            margin += own_t * tan_e
            margins.append(margin)
        out[idx[inside]] = reduce(margins)[inside]
    return out.reshape(rows, cols)


def point_shadow(h: np.ndarray, ps: float, direction: tuple[float, float], elevation_deg: float) -> np.ndarray:
    """Cast-shadow mask of a point sun, bool (H, W): True where terrain nearer the sun rises
    above the sun line through the pixel centre (see the module docstring)."""
    tan_e = math.tan(math.radians(elevation_deg))
    eps = _tolerance(h, ps, tan_e)
    return shadow_scan(h, ps, direction, [tan_e], lambda m: m[0] > eps, bool)


def sunlit_fraction(h: np.ndarray, ps: float, direction: tuple[float, float], elevation_deg: float,
                    radius_deg: float = SUN_RADIUS_DEG, samples: int = DISK_SAMPLES) -> np.ndarray:
    """Share of the solar disk (radius ``radius_deg``) above each pixel's cast-shadow horizon,
    float32 (H, W) in [0, 1]: 1 fully lit, 0 in umbra, between in the penumbra."""
    elev = disk_elevations(elevation_deg, radius_deg, samples)
    tans = np.tan(np.radians(elev))
    eps = _tolerance(h, ps, float(tans[-1]))

    def reduce(margins: Sequence[np.ndarray]) -> np.ndarray:
        return _fraction_from_margins(margins, tans, elevation_deg, radius_deg, eps)

    return shadow_scan(h, ps, direction, list(tans), reduce, np.float32)


def _fraction_from_margins(margins: Sequence[np.ndarray], tans: np.ndarray, elevation_deg: float,
                           radius_deg: float, eps: float) -> np.ndarray:
    """Visible disk share from margins at ascending sun slopes ``tans`` (see module docstring):
    1 where the lowest sample is clear, 0 where the highest is blocked, else the disk above the
    horizon found between the two samples that bracket the margin's zero."""
    out = (margins[0] <= eps).astype(np.float64)
    part = ~(out > 0) & (margins[-1] <= eps)
    if not part.any():
        return out
    m = [x[part] - eps for x in margins]
    # Margins fall with the slope: m[0] > 0 >= m[-1], and one interval brackets the zero.
    tan_root = np.full(m[0].shape, tans[-1])  # float round-off may leave no bracket
    for j in range(len(m) - 1):
        hit = (m[j] > 0) & (m[j + 1] <= 0)
        x = m[j][hit] / (m[j][hit] - m[j + 1][hit])
        tan_root[hit] = tans[j] + x * (tans[j + 1] - tans[j])
    u = (np.degrees(np.arctan(tan_root)) - elevation_deg) / radius_deg
    out[part] = disk_fraction_above(u)
    return out
