"""Match pictures: both images side by side, one line per match coloured by confidence.

Colours come from a matplotlib colormap (``jet`` by default, as in the reference figures) when
matplotlib is installed, otherwise from OpenCV's equivalent; the picture is drawn and written with
OpenCV. Points are (x, y) pixels of the full-resolution images, (0, 0) the centre of the top-left
pixel.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from nacbase.atomic import atomic_output
from nacbase.errors import OutputError
from nacmosaic.match.base import Matches, to_uint8

#: height (px) of the colour bar and of the caption line under the pictures
_BAR_HEIGHT, _CAPTION_HEIGHT = 14, 26
#: white margin (px) around the colour bar
_BAR_MARGIN = 4
#: OpenCV font scale of the caption (Hershey simplex: about 12 px capitals, fits the caption line)
_CAPTION_SCALE = 0.55
#: fractional bits of cv2.line's fixed-point coordinates: lines sit to 1/16 px
_LINE_SHIFT = 4

_CV_MAPS = {"jet": cv2.COLORMAP_JET, "turbo": cv2.COLORMAP_TURBO, "viridis": cv2.COLORMAP_VIRIDIS,
            "inferno": cv2.COLORMAP_INFERNO, "plasma": cv2.COLORMAP_PLASMA}


def confidence_colours(confidence: np.ndarray, cmap: str = "jet") -> np.ndarray:
    """uint8 BGR colours (N, 3) for confidences in [0, 1]."""
    c = np.clip(np.asarray(confidence, np.float64).reshape(-1), 0.0, 1.0)
    try:
        from matplotlib import colormaps

        rgba = colormaps[cmap](c)
        return np.round(rgba[:, 2::-1] * 255).astype(np.uint8)
    except (ImportError, KeyError):
        lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], _CV_MAPS.get(cmap, cv2.COLORMAP_JET))
        return lut[np.round(c * 255).astype(int), 0]


def render_matches(image0: np.ndarray, image1: np.ndarray, matches: Matches, max_height: int = 900,
                   min_height: int = 480, max_lines: int = 3000, cmap: str = "jet", gap: int = 10,
                   title: str | None = None, seed: int = 0) -> np.ndarray:
    """BGR uint8 picture: image0 left, image1 right (both scaled to a common height between
    ``min_height`` and ``max_height`` px), match lines coloured by confidence, a colour bar and a
    caption below. With more than ``max_lines`` matches a random subset (fixed ``seed``) is drawn."""
    a, b = to_uint8(image0), to_uint8(image1)
    height = int(np.clip(max(a.shape[0], b.shape[0]), min_height, max_height))
    s0, s1 = height / a.shape[0], height / b.shape[0]
    a, b = _to_height(a, s0, height), _to_height(b, s1, height)
    bar_h, text_h = _BAR_HEIGHT, _CAPTION_HEIGHT
    width = a.shape[1] + gap + b.shape[1]
    canvas = np.full((height + bar_h + text_h + 2 * _BAR_MARGIN, width, 3), 255, np.uint8)
    canvas[:height, : a.shape[1]] = a[..., None]
    canvas[:height, a.shape[1] + gap:] = b[..., None]

    idx = np.arange(len(matches))
    if len(idx) > max_lines:
        idx = np.sort(np.random.default_rng(seed).choice(idx, max_lines, replace=False))
    order = idx[np.argsort(matches.confidence[idx], kind="stable")]  # confident lines drawn last, on top
    colours = confidence_colours(matches.confidence[order], cmap)
    # Pixel centres scale as (x + 0.5) * s - 0.5; cv2 draws at integer pixels with 4 bits of subpixel.
    p0 = (matches.points0[order] + 0.5) * s0 - 0.5
    p1 = (matches.points1[order] + 0.5) * s1 - 0.5
    p1[:, 0] += a.shape[1] + gap
    unit = 1 << _LINE_SHIFT
    for (x0, y0), (x1, y1), colour in zip(p0, p1, colours):
        cv2.line(canvas, (int(round(x0 * unit)), int(round(y0 * unit))),
                 (int(round(x1 * unit)), int(round(y1 * unit))), tuple(int(v) for v in colour), 1, cv2.LINE_AA,
                 _LINE_SHIFT)

    bar = confidence_colours(np.linspace(0.0, 1.0, width), cmap)
    canvas[height + _BAR_MARGIN: height + _BAR_MARGIN + bar_h] = bar[None, :, :]
    caption = title if title is not None else f"{len(matches)} matches (colour = confidence 0 .. 1)"
    cv2.putText(canvas, caption, (_BAR_MARGIN, height + bar_h + text_h), cv2.FONT_HERSHEY_SIMPLEX,
                _CAPTION_SCALE, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def _to_height(image: np.ndarray, scale: float, height: int) -> np.ndarray:
    """``image`` resized by ``scale`` to ``height`` rows (area averaging when shrinking)."""
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    return cv2.resize(image, (max(1, round(image.shape[1] * scale)), height), interpolation=interp)


def write_match_plot(path: str | os.PathLike, image0: np.ndarray, image1: np.ndarray, matches: Matches,
                     **options) -> None:
    """Render :func:`render_matches` and write it (PNG or JPEG by extension) atomically."""
    picture = render_matches(image0, image1, matches, **options)
    suffix = os.path.splitext(str(path))[1].lower() or ".png"
    ok, buf = cv2.imencode(suffix if suffix in (".png", ".jpg", ".jpeg") else ".png", picture)
    if not ok:
        raise OutputError(f"{path}: could not encode the match picture")
    with atomic_output(path) as tmp:
        tmp.write_bytes(buf.tobytes())
