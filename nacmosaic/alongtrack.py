"""The along-track displacement of a pushbroom strip: a smooth 2-D shift as a function of the
frame's own line coordinate, added to its plane correction.

A frame's corrected placement is ``p -> H(p) + D(t(p))``: ``p`` a grid pixel (pixel-centre
coordinates, docs/conventions.md) under the frame's input georeferencing, ``H`` its 3x3
correction (:mod:`nacmosaic.adjust`), ``t(p)`` the frame row (line, pixel-centre coordinates)
that the input georeferencing puts at ``p`` (:func:`nacmosaic.grid.grid_to_frame`), and
``D(t) = sum_b c_b B_b(t)`` a uniform cubic B-spline with knots every ``spacing`` lines,
coefficients ``c_b`` = (dx, dy) in grid pixels. A pointing drift moves whole lines, so one
function of t follows it; the spline's bandwidth (periods above about 3-4 knot spacings) bounds
what of the jitter it follows.

The spline spans the rows' pixel edges ``-0.5 .. lines - 0.5`` in ``n_spans`` equal spans; a line
outside takes the displacement of the nearest edge (D is held constant beyond the strip).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.sparse import csr_matrix

from nacbase.errors import ParameterError

#: a frame at least this many times longer (lines) than wide (samples) is a strip: ``auto`` gives
#: it the along-track model (a NAC frame is 5-10x; the 2:1 or square frames of a sample set are not)
ALONG_TRACK_ASPECT = 3.0
#: default knot spacing (frame lines): a cubic spline then follows periods above about 1000 lines,
#: while a strip pair's 48 kept correspondences per 384-line refinement window still put dozens
#: in each span. Against 512 (both benches' matches, bench/README.md): full size 0.47-1.15 px RMS
#: against 0.64-1.08 (6 of 7 strips better), the 4-strip 5064 x 4096 set 0.81-1.22 against 0.97-1.54
DEFAULT_KNOT_SPACING_LINES = 256.0
#: weight of the smoothness prior: a second difference of 1 px between neighbouring coefficients
#: costs like a residual of this many pixels, so spans without matches follow their neighbours
DEFAULT_SMOOTHNESS = 1.0
#: weight of the tension prior (:func:`nacmosaic.adjust_alongtrack.held_lines`): past the lines
#: that matches hold absolutely (a strip reaching beyond its neighbours, held there only by its
#: LE/RE twin, which floats with it), a gap of 1 px per knot spacing between D's slope and the
#: drift's costs like a residual of this many pixels, so the curve continues the drift instead of
#: its last jitter slope (reduced bench: those ends 1.7-1.9 px RMS -> 0.9-1.2 px; 3 brought
#: 0.5-0.9 px there but more elsewhere). Drift that bends within the loose end (much faster than
#: a real strip's) is what this costs: the slow build test 0.25 / 0.62 -> 0.32 / 0.69 px RMS
DEFAULT_TENSION = 1.0
#: the choices of ``--along-track``
ALONG_TRACK_MODES = ("auto", "on", "off")
#: fixed-point iterations inverting p -> H(p) + D(t(p)) when compositing; each shrinks the error
#: by |dD/dt| (under 0.05 px per line even for 1 px jitter at 300 lines), so 4 reach 1e-4 px
INVERSE_ITERATIONS = 4
#: sampled lines per frame in the report's displacement curve
CURVE_SAMPLES = 257
#: the fixed-point inversion stops once an iteration moves the displacement by less (pixels)
INVERSE_TOLERANCE_PX = 1e-4
#: compositing solves the mapping from output to frame pixels (displacement, plane correction,
#: georeferencing) on a lattice at most this many output pixels apart...
LATTICE_MAX_STEP = 16
#: ...and finer where needed to keep its interpolation this close to the solve (pixels)
LATTICE_TOLERANCE_PX = 0.01


def check_mode(mode: str) -> str:
    """Validate an ``along_track`` mode (one of :data:`ALONG_TRACK_MODES`)."""
    if mode not in ALONG_TRACK_MODES:
        raise ParameterError("along_track", f"{mode!r}: choose one of {', '.join(ALONG_TRACK_MODES)}")
    return mode


def check_spacing(spacing: float) -> float:
    """Validate a knot spacing (frame lines, > 1)."""
    if not (isinstance(spacing, (int, float)) and math.isfinite(spacing) and spacing > 1):
        raise ParameterError("knot_spacing", f"{spacing!r}: must be a number of lines > 1")
    return float(spacing)


def is_strip(width: int, height: int, mode: str) -> bool:
    """Whether a ``width`` x ``height`` (samples x lines) frame gets the along-track model."""
    check_mode(mode)
    return mode == "on" or (mode == "auto" and height >= ALONG_TRACK_ASPECT * width)


def n_spans(lines: int, spacing: float) -> int:
    """Spline spans over a frame of ``lines`` lines with knots about ``spacing`` lines apart."""
    return max(1, int(math.ceil(lines / spacing - 1e-9)))


def n_coefficients(lines: int, spacing: float) -> int:
    """Coefficients (per axis) of the spline of a frame of ``lines`` lines."""
    return n_spans(lines, spacing) + 3


def _span_position(t: np.ndarray, lines: int, spans: int) -> tuple[np.ndarray, np.ndarray]:
    """Span index (int) and position within it (0..1) of lines ``t``, clamped to the strip."""
    h = lines / spans
    u = np.clip((np.asarray(t, np.float64) + 0.5) / h, 0.0, float(spans))
    i = np.minimum(np.floor(u).astype(np.int64), spans - 1)
    return i, u - i


def _weights(s: np.ndarray) -> np.ndarray:
    """The four uniform cubic B-spline weights at span positions ``s``, (N, 4)."""
    s2, s3 = s * s, s * s * s
    return np.stack([(1 - s) ** 3, 3 * s3 - 6 * s2 + 4, -3 * s3 + 3 * s2 + 3 * s + 1, s3], axis=1) / 6.0


def basis(t: np.ndarray, lines: int, spacing: float) -> csr_matrix:
    """Sparse (N, n_coefficients) matrix of the basis functions at lines ``t`` (4 per row)."""
    spans = n_spans(lines, spacing)
    i, s = _span_position(np.ravel(t), lines, spans)
    cols = i[:, None] + np.arange(4)[None, :]
    rows = np.repeat(np.arange(len(i)), 4)
    return csr_matrix((_weights(s).ravel(), (rows, cols.ravel())), shape=(len(i), spans + 3))


def gauge_basis(lines: int, spacing: float, trend: bool) -> np.ndarray:
    """(n_coefficients, n_coefficients - g) basis of the coefficients whose displacement has zero
    mean over the frame's lines and, with ``trend``, zero linear trend in t (g = 2; else 1):
    those are the plane correction's translation and linear terms, so D never duplicates them.
    The first (and last) coefficient are eliminated, so the basis is the identity elsewhere and
    keeps the spline's locality."""
    t = np.arange(lines, dtype=np.float64) if lines <= 200_000 else np.linspace(0, lines - 1, 200_000)
    b = basis(t, lines, spacing)
    rows = [np.asarray(b.sum(axis=0)).ravel()]
    if trend:
        rows.append(np.asarray(b.T @ (t - t.mean())).ravel())
    g = np.array(rows) / len(t)
    n = g.shape[1]
    elim = [0, n - 1] if trend else [0]
    rest = [q for q in range(n) if q not in elim]
    out = np.zeros((n, len(rest)))
    out[rest, np.arange(len(rest))] = 1.0
    out[elim] = -np.linalg.solve(g[:, elim], g[:, rest])
    return out


def basis_derivative(t: np.ndarray, lines: int, spacing: float) -> csr_matrix:
    """Sparse (N, n_coefficients) matrix of the basis functions' derivatives (per line) at lines
    ``t`` inside the strip (beyond it D is constant: zero there)."""
    spans = n_spans(lines, spacing)
    t = np.ravel(np.asarray(t, np.float64))
    i, s = _span_position(t, lines, spans)
    w = np.stack([-(1 - s) ** 2, 3 * s * s - 4 * s, -3 * s * s + 2 * s + 1, s * s], axis=1) / 2.0
    w *= spans / lines * ((t >= -0.5) & (t <= lines - 0.5))[:, None]
    cols = i[:, None] + np.arange(4)[None, :]
    rows = np.repeat(np.arange(len(i)), 4)
    return csr_matrix((w.ravel(), (rows, cols.ravel())), shape=(len(i), spans + 3))


def second_differences(n: int) -> np.ndarray:
    """(n - 2, n) second-difference operator of a coefficient sequence (empty for n < 3)."""
    d = np.zeros((max(n - 2, 0), n))
    for r in range(n - 2):
        d[r, r:r + 3] = (1.0, -2.0, 1.0)
    return d


@dataclass(frozen=True)
class Displacement:
    """A frame's along-track displacement: ``coefficients`` (n_coefficients, 2) in grid pixels
    (dx, dy) of the spline over ``lines`` frame lines with knots ``spacing`` lines apart."""

    lines: int
    spacing: float
    coefficients: np.ndarray

    def at(self, t: np.ndarray) -> np.ndarray:
        """Displacement (N, 2) grid pixels at frame lines ``t`` (any shape, flattened)."""
        return basis(t, self.lines, self.spacing) @ self.coefficients

    @cached_property
    def _per_line(self) -> np.ndarray:
        return self.at(np.arange(self.lines, dtype=np.float64))

    def at_fast(self, t: np.ndarray) -> np.ndarray:
        """:meth:`at` by linear interpolation between whole lines, for whole images: off by at
        most an eighth of the spline's second derivative (about 1e-6 px at the default knots)."""
        t = np.ravel(t)
        lines = np.arange(self.lines, dtype=np.float64)
        table = self._per_line
        return np.stack([np.interp(t, lines, table[:, 0]), np.interp(t, lines, table[:, 1])], axis=1)

    def max_second_difference(self) -> float:
        """Largest second difference of D between whole lines (pixels per line squared, either
        axis); 0 for a frame of under 3 lines."""
        d = self._per_line
        return float(np.abs(d[2:] - 2 * d[1:-1] + d[:-2]).max()) if len(d) >= 3 else 0.0

    def knot_lines(self) -> np.ndarray:
        """Frame lines (pixel-centre coordinates) of the knots, both ends included."""
        spans = n_spans(self.lines, self.spacing)
        return np.arange(spans + 1) * (self.lines / spans) - 0.5

    def curve(self, samples: int = CURVE_SAMPLES) -> dict:
        """The displacement sampled along the frame: lines, dx and dy (grid pixels), the knots,
        its largest and RMS magnitude (over every line, pixels), and the spline's coefficients
        (n, 2 grid pixels: ``Displacement(lines, spacing, coefficients)`` gives it back)."""
        every = self._per_line
        mag = np.hypot(every[:, 0], every[:, 1])
        lines = np.linspace(0.0, self.lines - 1.0, min(samples, self.lines))
        d = self.at(lines)
        return dict(knot_spacing_lines=self.spacing, knot_lines=self.knot_lines(), lines=lines,
                    dx_px=d[:, 0], dy_px=d[:, 1], max_px=float(mag.max()), rms_px=float(np.sqrt(np.mean(mag ** 2))),
                    frame_lines=self.lines, coefficients_px=self.coefficients)


@dataclass(frozen=True)
class DisplacedPull:
    """What compositing samples a frame through when it has a displacement: ``matrix`` (3x3)
    maps an output grid pixel q to the frame's input placement under the plane correction alone
    (H^-1 in output-grid pixels); the displaced pull solves ``H(p) + D(t(p)) = q`` for p."""

    matrix: np.ndarray
    displacement: Displacement

    def source(self, frame, grid, gx: np.ndarray, gy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frame pixel-centre coordinates (sx, sy) sampled for output grid pixels (gx, gy) of
        ``grid``: p = H^-1(q - d(q)), with the displacement d(q) = D(t(p)) solved by fixed-point
        steps (:meth:`displacement_at`), then the frame's georeferencing.

        On a 2-D window (a regular grid of pixels, as :func:`nacmosaic.warp.warp_to_grid` makes) the whole
        mapping is solved exactly on a lattice of every :meth:`lattice_step`-th pixel and
        interpolated (bilinear) between, as GDAL's approximate transformer does along rows: d is
        smooth, H and the georeferencing are smoother still. The interpolation is checked against
        the exact mapping at the centre of every lattice cell, where its error peaks; where it
        strays more than :data:`LATTICE_TOLERANCE_PX` there (at a strip's first and last lines,
        where D stops bending, 0.013-0.026 px at a 16 px step) or the mapping is undefined at a
        node, the lattice step halves, down to solving every pixel."""
        gx, gy = np.asarray(gx, np.float64), np.asarray(gy, np.float64)
        step = self.lattice_step
        while gx.ndim == 2 and step > 1 and min(gx.shape) > 2 * step:
            interpolated = self._on_lattice(frame, grid, gx, gy, step)
            if interpolated is not None:
                return interpolated
            step //= 2
        return self._exact(frame, grid, gx, gy)

    def _exact(self, frame, grid, gx: np.ndarray, gy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`source` solved at every given point."""
        from nacmosaic.grid import grid_to_frame

        d = self.displacement_at(frame, grid, gx, gy)
        px, py = _project(self.matrix, gx - d[..., 0], gy - d[..., 1])
        return grid_to_frame(frame, grid, px, py)

    def _on_lattice(self, frame, grid, gx: np.ndarray, gy: np.ndarray, step: int):
        """:meth:`source` interpolated from a lattice of every ``step``-th pixel of the 2-D
        window (gx, gy), or None when the check at the lattice cells' centres fails."""
        rows, cols = _lattice_nodes(gx.shape[0], step), _lattice_nodes(gx.shape[1], step)
        nodes = np.ix_(rows, cols)
        sx, sy = self._exact(frame, grid, gx[nodes], gy[nodes])
        if not (np.isfinite(sx).all() and np.isfinite(sy).all()):
            return None
        # the cells' centres, where a bilinear interpolant strays most from a smooth mapping: there
        # it is the mean of the cell's four corners (and so are a regular grid's coordinates)
        ex, ey = self._exact(frame, grid, _cell_means(gx[nodes]), _cell_means(gy[nodes]))
        if not np.hypot(_cell_means(sx) - ex, _cell_means(sy) - ey).max() <= LATTICE_TOLERANCE_PX:
            return None
        along_rows, along_cols = _hat_weights(gx.shape[0], rows), _hat_weights(gx.shape[1], cols)
        return along_rows @ (sx @ along_cols.T), along_rows @ (sy @ along_cols.T)

    def displacement_at(self, frame, grid, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        """d(q) (shape of ``gx`` + (2,), grid pixels) at output grid pixels q = (gx, gy): fixed-point
        steps d = D(t(H^-1(q - d))), at most :data:`INVERSE_ITERATIONS`, until d changes by under
        :data:`INVERSE_TOLERANCE_PX`."""
        from nacmosaic.grid import grid_to_frame

        px, py = _project(self.matrix, gx, gy)
        _, sy = grid_to_frame(frame, grid, px, py)
        last = np.zeros(np.shape(gx) + (2,))
        d = last
        for _ in range(INVERSE_ITERATIONS):
            d = self.displacement.at_fast(sy).reshape(*np.shape(gx), 2)
            if np.abs(d - last).max(initial=0.0) < INVERSE_TOLERANCE_PX:
                break
            px, py = _project(self.matrix, gx - d[..., 0], gy - d[..., 1])
            _, sy = grid_to_frame(frame, grid, px, py)
            last = d
        return d

    @cached_property
    def lattice_step(self) -> int:
        """First lattice spacing (output pixels) :meth:`source` tries: the largest power of two
        up to :data:`LATTICE_MAX_STEP` whose bilinear error bound for D, step^2 / 8 times its
        largest second difference between whole lines, stays under :data:`LATTICE_TOLERANCE_PX`
        (output and frame pixels are taken as alike in size: mosaics keep the finest input's)."""
        if self.displacement.lines < 3:
            return 1
        curvature = self.displacement.max_second_difference()
        step = LATTICE_MAX_STEP
        while step > 1 and step * step / 8.0 * curvature > LATTICE_TOLERANCE_PX:
            step //= 2
        return step


def _lattice_nodes(n: int, step: int) -> np.ndarray:
    """Lattice indices along an axis of ``n`` pixels: every ``step``-th and the last."""
    nodes = np.arange(0, n, step)
    return nodes if nodes[-1] == n - 1 else np.append(nodes, n - 1)


def _hat_weights(n: int, nodes: np.ndarray) -> np.ndarray:
    """(n, len(nodes)) linear-interpolation weights of every pixel of an axis from the lattice
    ``nodes`` on it (two nonzero weights a row, summing to 1)."""
    i = np.arange(n)
    seg = np.minimum(np.searchsorted(nodes, i, side="right") - 1, len(nodes) - 2)
    t = (i - nodes[seg]) / (nodes[seg + 1] - nodes[seg])
    w = np.zeros((n, len(nodes)))
    w[i, seg] = 1.0 - t
    w[i, seg + 1] += t
    return w


def _cell_means(a: np.ndarray) -> np.ndarray:
    """The mean of each lattice cell's four corner values of ``a`` (rows, cols): (rows-1, cols-1)."""
    return (a[:-1, :-1] + a[1:, :-1] + a[:-1, 1:] + a[1:, 1:]) / 4.0


def _project(p: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply the 3x3 ``p`` to coordinate arrays of any one shape."""
    w = p[2, 0] * gx + p[2, 1] * gy + p[2, 2]
    return (p[0, 0] * gx + p[0, 1] * gy + p[0, 2]) / w, (p[1, 0] * gx + p[1, 1] * gy + p[1, 2]) / w


def displaced_bbox(corrected_edges: np.ndarray, displacement: Displacement) -> tuple[float, float, float, float]:
    """Bounds (grid pixel-edge coordinates) of a frame whose edge points, corrected by its plane
    correction, are ``corrected_edges`` (N, 2 pixel centres), grown by the extremes of its
    displacement on each side (the displacement at a point lies between them)."""
    d = displacement.at(np.arange(displacement.lines, dtype=np.float64))
    lo, hi = d.min(axis=0), d.max(axis=0)
    p = corrected_edges
    return (float(p[:, 0].min() + lo[0] + 0.5), float(p[:, 1].min() + lo[1] + 0.5),
            float(p[:, 0].max() + hi[0] + 0.5), float(p[:, 1].max() + hi[1] + 0.5))
