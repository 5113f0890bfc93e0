"""The global adjustment's solve (:func:`nacmosaic.adjust.adjust` calls it): every frame's plane
correction ``H_k`` and, for strips, its along-track spline ``D_k(t)`` (:mod:`nacmosaic.alongtrack`),
solved together; with no strips, the plane corrections alone.

Residuals are ``H_i(p_i) + D_i(t_i) - H_j(p_j) - D_j(t_j)`` in grid pixels over each constraint's
correspondences (``t``: each point's frame line; D = 0 for frames without the model), robust
``soft_l1``. Priors: the plane correction's regularisation of :func:`nacmosaic.adjust.adjust`,
the spline's smoothness (second differences of its coefficients) and, outside the lines that
matches hold absolutely (:func:`held_lines`), its tension: D's slope there is pulled to the
drift's, its mean slope over the nearest held lines, so a loose end neither wanders nor carries
the jitter's last slope on (:data:`nacmosaic.alongtrack.DEFAULT_TENSION`). Gauge: a strip's D has
zero mean over its lines (that is H's translation) and, unless the model is ``translation``,
zero linear trend in t (H's linear terms along track); so that H can carry the trend, a strip's
linear terms along its own line direction are not regularised (its long overlaps determine
them), only those across track and the perspective terms.

Parameters: each free frame's normalised plane parameters (as in :mod:`nacmosaic.adjust`), then
each strip's spline in its gauge basis (``m`` columns per axis). The Jacobian is assembled
sparse: analytic for the spline and priors (linear), forward differences for the plane part;
the solve takes direct damped Gauss-Newton steps (:mod:`nacmosaic.robust_lsq`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix

from nacmosaic.adjust import _N_PARAMS, _TRANSLATION_PARAMS, PAIR_WEIGHT_POINTS, _matrix
from nacmosaic.alongtrack import (DEFAULT_TENSION, Displacement, basis, basis_derivative, gauge_basis,
                                  n_coefficients, second_differences)
from nacmosaic.robust_lsq import minimize_soft_l1
from nacmosaic.transforms import apply

#: forward-difference step of the normalised plane parameters (dimensionless; a frame edge moves
#: by this times its half-size, about 1e-3 px on a 5000 px frame)
JACOBIAN_STEP = 1e-7
#: a strip is held from its this-many-th first to its this-many-th last correspondence with a
#: held frame: a stray match or two past the others does not extend it
MIN_HOLD_POINTS = 3
#: spacing (knot spacings) of the lines where the tension prior acts: several per span, so it
#: reaches a loose end shorter than one span
TENSION_EVERY = 0.125
#: held lines (frame lines) whose mean slope a loose end continues: longer than the slowest
#: jitter periods (a few thousand lines), so it is the drift's slope, not the jitter's
TENSION_BASELINE_LINES = 3000.0


@dataclass(frozen=True)
class AlongTrack:
    """A strip's along-track model: ``lines`` frame lines, knot ``spacing`` (lines) and
    ``direction``, the unit vector (grid pixels) a point moves along as its line grows."""

    lines: int
    spacing: float
    direction: tuple[float, float] = (0.0, 1.0)


class _Layout:
    """Where each frame's parameters sit in the solver's vector."""

    def __init__(self, free, strips: Mapping[int, AlongTrack], k: int, model: str):
        self.k, self.free = k, list(free)
        self.plane = {f: n * k for n, f in enumerate(self.free)}
        self.gauge = {f: gauge_basis(s.lines, s.spacing, trend=model != "translation") for f, s in strips.items()}
        pos = len(self.free) * k
        self.spline = {}
        for f in sorted(strips):
            self.spline[f] = pos
            pos += 2 * self.gauge[f].shape[1]
        self.size = pos

    def coefficients(self, theta: np.ndarray, f: int) -> np.ndarray:
        """The spline coefficients (n, 2) of strip f."""
        g = self.gauge[f]
        z = theta[self.spline[f]:self.spline[f] + 2 * g.shape[1]].reshape(2, -1).T
        return g @ z


def plane_prior(model: str, k: int, strip: AlongTrack | None) -> np.ndarray:
    """Rows (r, k) of the regularised combinations of a frame's plane parameters: every
    non-translation parameter, or for a strip those not along its line direction."""
    eye = np.eye(k)
    keep = [q for q in range(k) if q not in _TRANSLATION_PARAMS[model]]
    if strip is None:
        return eye[keep]
    if model in ("translation", "similarity"):  # what similarity has beyond shifts moves along track too
        return np.zeros((0, k))
    ux, uy = strip.direction
    vx, vy = -uy, ux  # across track
    rows = np.zeros((2, k))
    rows[0, 0], rows[0, 1] = vx, vy  # (A - I) v, x component: theta0 vx + theta1 vy
    rows[1, 2], rows[1, 3] = vx, vy
    return np.vstack([rows, eye[6:8]]) if model == "homography" else rows


def solve(constraints, model: str, fixed: Mapping[int, np.ndarray], free: Sequence[int],
          strips: Mapping[int, AlongTrack], norms: Mapping[int, np.ndarray], scales, theta_plane0: np.ndarray,
          regularization: float, smoothness: float, loss_scale_px: float, max_nfev: int):
    """Solve the planes and splines (see module doc). ``theta_plane0``: the free frames' starting
    plane parameters; ``norms``: each frame's normalisation (3x3). Returns (transforms dict,
    displacements dict, per-constraint RMS, solver message)."""
    k = _N_PARAMS[model]
    lay = _Layout(free, strips, k, model)
    weights = [np.sqrt(min(1.0, PAIR_WEIGHT_POINTS / max(len(c.points_i), 1))) for c in constraints]
    spline_at = [(_spline_rows(c.lines_i, c.i, strips, lay), _spline_rows(c.lines_j, c.j, strips, lay))
                 for c in constraints]

    def transforms(theta):
        out = {f: np.asarray(h, float) for f, h in fixed.items()}
        for f in free:
            out[f] = np.linalg.inv(norms[f]) @ _matrix(theta[lay.plane[f]:lay.plane[f] + k], model) @ norms[f]
        return out

    def placed(theta, hs, c, n):
        (ai, aj) = spline_at[n]
        pi = apply(hs[c.i], c.points_i) + (0 if ai is None else ai @ _z(theta, lay, c.i))
        pj = apply(hs[c.j], c.points_j) + (0 if aj is None else aj @ _z(theta, lay, c.j))
        return pi - pj

    held = held_lines(constraints, strips)
    priors = _priors(model, k, lay, strips, scales, regularization, smoothness, held)

    def fun(theta):
        hs = transforms(theta)
        parts = [w * placed(theta, hs, c, n).ravel() for n, (c, w) in enumerate(zip(constraints, weights))]
        parts.append(priors @ theta)
        return np.concatenate(parts)

    def jac(theta):
        return _jacobian(theta, constraints, weights, spline_at, lay, transforms, priors, model, norms)

    theta0 = np.zeros(lay.size)
    theta0[:len(theta_plane0)] = theta_plane0
    if lay.size and constraints:
        sol = minimize_soft_l1(fun, jac, theta0, loss_scale_px, max_nfev)
        theta, message = sol.x, sol.message
    else:
        theta, message = theta0, "nothing to solve"
    hs = transforms(theta)
    disp = {f: Displacement(s.lines, s.spacing, lay.coefficients(theta, f)) for f, s in strips.items()}
    rms = []
    for n, c in enumerate(constraints):
        r = np.linalg.norm(placed(theta, hs, c, n), axis=1)
        rms.append(float(np.sqrt(np.mean(r ** 2))) if len(r) else float("nan"))
    return hs, disp, rms, message


def _z(theta: np.ndarray, lay: _Layout, f: int) -> np.ndarray:
    """Strip f's gauge coordinates (m, 2)."""
    m = lay.gauge[f].shape[1]
    return theta[lay.spline[f]:lay.spline[f] + 2 * m].reshape(2, -1).T


def _spline_rows(lines, f: int, strips, lay: _Layout):
    """Sparse (N, m) matrix from strip f's gauge coordinates to its displacement at the points'
    lines (a few non-zeros per row: the gauge basis is the identity away from the strip's ends);
    None when f has no spline."""
    if f not in strips:
        return None
    if lines is None:
        raise ValueError(f"frame {f} has the along-track model but a constraint gives no lines for its points")
    s = strips[f]
    return (basis(lines, s.lines, s.spacing) @ csr_matrix(lay.gauge[f])).tocoo()


def held_lines(constraints, strips: Mapping[int, AlongTrack]) -> dict[int, tuple[float, float]]:
    """Per strip, the frame lines (lo, hi) between which matches hold it absolutely: the extent
    of its correspondences with a frame that is itself held there (a frame without a spline is
    held everywhere: fixed, or rigid under its plane correction; a strip within its own held
    lines), followed through the pairs until nothing changes. A strip's ends that reach past its
    neighbours, where only its LE/RE twin (which floats with it) overlaps it, fall outside;
    (inf, -inf) when nothing holds it."""
    held = {f: (math.inf, -math.inf) for f in strips}
    for _ in range(len(strips) + 1):
        new = dict(held)
        for c in constraints:
            for f, lines, g, other in ((c.i, c.lines_i, c.j, c.lines_j), (c.j, c.lines_j, c.i, c.lines_i)):
                if f not in strips or not len(lines):
                    continue
                ok = np.ones(len(lines), bool) if g not in strips else (other >= held[g][0]) & (other <= held[g][1])
                if ok.sum() >= MIN_HOLD_POINTS:
                    t = np.sort(lines[ok])
                    lo, hi = t[MIN_HOLD_POINTS - 1], t[-MIN_HOLD_POINTS]
                    new[f] = (min(new[f][0], lo), max(new[f][1], hi))
        if new == held:
            break
        held = new
    return held


def _tension_rows(s: AlongTrack, held: tuple[float, float]) -> np.ndarray:
    """(r, n_coefficients) rows of the tension prior at lines every :data:`TENSION_EVERY` knot
    spacings outside the strip's ``held`` lines (lo, hi): ``spacing`` times the gap between
    dD/dt there and D's mean slope over the nearest :data:`TENSION_BASELINE_LINES` held lines
    (the drift's slope, which jitter averages out of), scaled so that a knot spacing's worth of
    rows weighs like one first difference of the coefficients."""
    t = np.arange(0.0, s.lines - 1.0 + 1e-9, s.spacing * TENSION_EVERY)
    lo, hi = held
    scale = s.spacing * np.sqrt(TENSION_EVERY)
    if lo > hi:  # nothing holds it: level off everywhere
        return scale * basis_derivative(t, s.lines, s.spacing).toarray()
    out = []
    for ends, sel in (((lo, min(lo + TENSION_BASELINE_LINES, hi)), t < lo),
                      ((max(hi - TENSION_BASELINE_LINES, lo), hi), t > hi)):
        if not sel.any():
            continue
        rows = basis_derivative(t[sel], s.lines, s.spacing).toarray()
        if ends[1] - ends[0] >= s.spacing:  # else: level off
            b = basis(np.array(ends), s.lines, s.spacing).toarray()
            rows -= (b[1] - b[0]) / (ends[1] - ends[0])
        out.append(rows)
    return scale * (np.vstack(out) if out else np.zeros((0, n_coefficients(s.lines, s.spacing))))


def _priors(model, k, lay: _Layout, strips, scales, regularization, smoothness, held) -> np.ndarray:
    """The prior rows as one dense (r, size) matrix acting on the whole parameter vector; the
    tension rows only outside each strip's ``held`` lines (:func:`held_lines`)."""
    blocks = []
    for f in lay.free:
        rows = plane_prior(model, k, strips.get(f))
        b = np.zeros((len(rows), lay.size))
        b[:, lay.plane[f]:lay.plane[f] + k] = regularization * float(scales[f]) * rows
        blocks.append(b)
    for f in sorted(strips):
        g = lay.gauge[f]
        m = g.shape[1]
        n = g.shape[0]
        d = np.vstack([smoothness * second_differences(n), DEFAULT_TENSION * _tension_rows(strips[f], held[f])]) @ g
        for axis in range(2):
            b = np.zeros((len(d), lay.size))
            b[:, lay.spline[f] + axis * m:lay.spline[f] + (axis + 1) * m] = d
            blocks.append(b)
    return np.vstack(blocks) if blocks else np.zeros((0, lay.size))


def _jacobian(theta, constraints, weights, spline_at, lay: _Layout, transforms, priors, model, norms):
    """Sparse Jacobian of the residuals (constraint rows, then the prior rows)."""
    hs = transforms(theta)
    rows, cols, vals = [], [], []
    r0 = 0
    for n, (c, w) in enumerate(zip(constraints, weights)):
        npts = len(c.points_i)
        for f, pts, sign, a in ((c.i, c.points_i, 1.0, spline_at[n][0]), (c.j, c.points_j, -1.0, spline_at[n][1])):
            base = apply(hs[f], pts)
            if f in lay.plane:
                p0 = lay.plane[f]
                for q in range(lay.k):
                    t = theta[p0:p0 + lay.k].copy()
                    t[q] += JACOBIAN_STEP
                    h = np.linalg.inv(norms[f]) @ _matrix(t, model) @ norms[f]
                    d = sign * w * ((apply(h, pts) - base) / JACOBIAN_STEP).ravel()
                    rows.append(r0 + np.arange(2 * npts))
                    cols.append(np.full(2 * npts, p0 + q))
                    vals.append(d)
            if a is not None:
                m = a.shape[1]
                for axis in range(2):
                    rows.append(r0 + 2 * a.row + axis)
                    cols.append(lay.spline[f] + axis * m + a.col)
                    vals.append(sign * w * a.data)
        r0 += 2 * npts
    pr, pc = np.nonzero(priors)
    rows.append(r0 + pr)
    cols.append(pc)
    vals.append(priors[pr, pc])
    shape = (r0 + len(priors), lay.size)
    return coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=shape).tocsr()
