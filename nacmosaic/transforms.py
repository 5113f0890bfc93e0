"""Plane transforms in pixel coordinates: fitting, robust estimation (OpenCV MAGSAC++), applying,
residuals, and the small matrices the pipeline composes.

Points are (x, y) pixel-centre coordinates (docs/conventions.md), shape (N, 2). A transform is a
3x3 float64 matrix acting on homogeneous (x, y, 1).
"""

from __future__ import annotations

import cv2
import numpy as np

from nacbase.errors import ParameterError

MODELS = ("translation", "similarity", "affine", "homography")

#: fewest correspondences that determine each model
MIN_POINTS = {"translation": 1, "similarity": 2, "affine": 3, "homography": 4}
#: a robust fit needs this many points beyond the minimum, so a consensus can outvote one outlier
ROBUST_EXTRA_POINTS = 2
#: and never fewer than this many in all (MAGSAC++ samples minimal sets from them)
ROBUST_MIN_POINTS = 5
#: MAGSAC++ iteration cap and confidence: a consensus missed by chance would reject a good pair
MAGSAC_MAX_ITERS = 5000
MAGSAC_CONFIDENCE = 0.9999
#: least-squares refits on the inliers after MAGSAC++, each re-selecting the inliers
REFIT_ROUNDS = 3
#: guards the similarity fit's division when all points coincide (squared pixels)
_DEGENERATE_NORM = 1e-12


def check_model(model: str) -> str:
    """Validate a transform model name (one of :data:`MODELS`)."""
    if model not in MODELS:
        raise ParameterError("model", f"{model!r}: choose one of {', '.join(MODELS)}")
    return model


def apply(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 3x3 transform to (N, 2) points."""
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    hom = pts @ h[:, :2].T + h[:, 2]
    return hom[:, :2] / hom[:, 2:3]


def residuals(h: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Euclidean distances |h(p0) - p1| in pixels, (N,)."""
    return np.linalg.norm(apply(h, p0) - np.asarray(p1, np.float64).reshape(-1, 2), axis=1)


def rms(h: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> float:
    """Root mean square of :func:`residuals` in pixels; NaN for no points."""
    res = residuals(h, p0, p1)
    return float(np.sqrt(np.mean(res ** 2))) if len(res) else float("nan")


def shift_matrix(dx: float, dy: float) -> np.ndarray:
    """The translation by (``dx``, ``dy``) pixels."""
    return np.array([[1.0, 0, dx], [0, 1.0, dy], [0, 0, 1.0]])


def fit(p0: np.ndarray, p1: np.ndarray, model: str) -> np.ndarray:
    """Least-squares transform of ``model`` type taking p0 to p1 (no outlier handling)."""
    p0 = np.asarray(p0, np.float64).reshape(-1, 2)
    p1 = np.asarray(p1, np.float64).reshape(-1, 2)
    h = np.eye(3)
    if model == "translation":
        h[:2, 2] = (p1 - p0).mean(axis=0)
    elif model == "similarity":
        c0, c1 = p0.mean(0), p1.mean(0)
        a, b = p0 - c0, p1 - c1
        # Complex-number least squares: b ~ s e^{i theta} a.
        za, zb = a[:, 0] + 1j * a[:, 1], b[:, 0] + 1j * b[:, 1]
        k = (np.vdot(za, zb) / max(np.vdot(za, za).real, _DEGENERATE_NORM))
        r = np.array([[k.real, -k.imag], [k.imag, k.real]])
        h[:2, :2] = r
        h[:2, 2] = c1 - r @ c0
    elif model == "affine":
        a = np.hstack([p0, np.ones((len(p0), 1))])
        sol, *_ = np.linalg.lstsq(a, p1, rcond=None)
        h[:2, :] = sol.T
    elif model == "homography":
        hh, _ = cv2.findHomography(p0, p1, 0)
        if hh is None:
            raise ValueError("degenerate point set for a homography")
        h = hh / hh[2, 2]
    else:
        check_model(model)
    return h


def estimate(p0: np.ndarray, p1: np.ndarray, model: str, threshold: float = 1.0,
             seed: int = 0) -> tuple[np.ndarray | None, np.ndarray]:
    """Robust transform of ``model`` type taking p0 to p1 with OpenCV's MAGSAC++, then a
    least-squares refit on the inliers. ``threshold``: inlier distance in pixels.

    Returns ``(h, inliers)``; ``h`` is None when too few points or no consensus.
    """
    check_model(model)
    p0 = np.asarray(p0, np.float64).reshape(-1, 2)
    p1 = np.asarray(p1, np.float64).reshape(-1, 2)
    none = np.zeros(len(p0), bool)
    if len(p0) < max(MIN_POINTS[model] + ROBUST_EXTRA_POINTS, ROBUST_MIN_POINTS):
        return None, none
    h, inl = _consensus(p0, p1, model, threshold, seed)
    if h is None:
        return None, none
    # Refit on the inliers of the requested model, re-selecting them each round.
    for _ in range(REFIT_ROUNDS):
        if inl.sum() < MIN_POINTS[model] + 1:
            return None, none
        try:
            h = fit(p0[inl], p1[inl], model)
        except ValueError:
            return None, none
        inl = residuals(h, p0, p1) < threshold
    if inl.sum() < MIN_POINTS[model] + 1:
        return None, none
    return h, inl


def _consensus(p0: np.ndarray, p1: np.ndarray, model: str, threshold: float,
               seed: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """MAGSAC++'s transform and inlier mask (None, None without a consensus)."""
    cv2.setRNGSeed(seed)
    if model == "homography":
        h, mask = cv2.findHomography(p0, p1, cv2.USAC_MAGSAC, threshold, maxIters=MAGSAC_MAX_ITERS,
                                     confidence=MAGSAC_CONFIDENCE)
        if h is not None:
            h = h / h[2, 2]
    else:
        # MAGSAC++ on a full affine gives the consensus set; narrower models are fitted to it.
        a, mask = cv2.estimateAffine2D(p0, p1, method=cv2.USAC_MAGSAC, ransacReprojThreshold=threshold,
                                       maxIters=MAGSAC_MAX_ITERS, confidence=MAGSAC_CONFIDENCE)
        h = None if a is None else np.vstack([a, [0, 0, 1]])
    if h is None or mask is None:
        return None, None
    return h, mask.ravel().astype(bool)


def spread_points(points: np.ndarray, n: int) -> np.ndarray:
    """Indices of up to ``n`` points spread over their extent (greedy farthest-point sampling,
    starting from the point nearest their mean)."""
    pts = np.asarray(points, np.float64)
    if len(pts) <= n:
        return np.arange(len(pts))
    first = int(np.argmin(np.linalg.norm(pts - pts.mean(0), axis=1)))
    # Squared distances on separate x and y arrays, updated in place: the same choices as with
    # distances (same order), without an (N, 2) temporary and a square root per point and pick,
    # which made a long strip pair's 100,000 inliers thinned to its budget take about a minute.
    x, y = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])
    dist = (x - x[first]) ** 2 + (y - y[first]) ** 2
    dx, dy = np.empty_like(x), np.empty_like(y)
    chosen = [first]
    for _ in range(n - 1):
        k = int(np.argmax(dist))
        chosen.append(k)
        np.subtract(x, x[k], out=dx)
        np.multiply(dx, dx, out=dx)
        np.subtract(y, y[k], out=dy)
        np.multiply(dy, dy, out=dy)
        np.add(dx, dy, out=dx)
        np.minimum(dist, dx, out=dist)
    return np.array(sorted(chosen))
