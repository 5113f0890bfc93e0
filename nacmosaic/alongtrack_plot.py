"""Small pictures of each strip's estimated along-track displacement, beside the preview:
``<out>.alongtrack/<frame>.png`` (dx and dy in grid pixels against the frame line), drawn with
OpenCV so a build needs no plotting library.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from nacbase.atomic import atomic_output
from nacmosaic.alongtrack import Displacement

if TYPE_CHECKING:
    from nacmosaic.report import BuildRecord

log = logging.getLogger(__name__)

#: picture size (pixels) and the plot's margins (left, right, top, bottom)
PLOT_SIZE = (640, 260)
MARGINS = (56, 12, 28, 30)
#: curve colours (BGR): dx red, dy blue, as in most plotting defaults' first two lines
DX_COLOUR, DY_COLOUR = (40, 40, 220), (200, 90, 20)
#: OpenCV font scale of the labels (Hershey simplex, about 9 px capitals)
FONT_SCALE = 0.4
#: the vertical axis spans at least this many pixels of displacement, so a flat curve looks flat
MIN_SPAN_PX = 1.0


def plots_dir(output: Path) -> Path:
    """``mosaic.tif`` -> ``mosaic.alongtrack/`` (beside ``mosaic.preview.png``)."""
    return output.with_name(output.stem + ".alongtrack")


def write_displacement_plots(record: "BuildRecord", output: Path) -> list[Path]:
    """One picture per frame of the build with a displacement; returns their paths."""
    disps = record.solution.displacements if record.solution is not None else []
    todo = [(k, d) for k, d in enumerate(disps) if d is not None and k < len(record.inputs)]
    if not todo:
        return []
    folder = plots_dir(output)
    folder.mkdir(exist_ok=True)
    paths = []
    for k, d in todo:
        path = folder / f"{record.frames[k].path.stem}.png"
        picture = render_displacement(d, record.frames[k].name)
        with atomic_output(path) as tmp:
            ok, data = cv2.imencode(".png", picture)
            tmp.write_bytes(data.tobytes())
        paths.append(path)
    return paths


def render_displacement(d: Displacement, title: str) -> np.ndarray:
    """BGR uint8 picture of ``d``: dx and dy (grid pixels) against the frame line, zero line,
    knots as ticks on the line axis, and the largest and RMS magnitude in the caption."""
    w, h = PLOT_SIZE
    left, right, top, bottom = MARGINS
    img = np.full((h, w, 3), 255, np.uint8)
    c = d.curve()
    lines, dx, dy = np.asarray(c["lines"]), np.asarray(c["dx_px"]), np.asarray(c["dy_px"])
    lo, hi = float(min(dx.min(), dy.min(), 0.0)), float(max(dx.max(), dy.max(), 0.0))
    if hi - lo < MIN_SPAN_PX:
        mid = (hi + lo) / 2
        lo, hi = mid - MIN_SPAN_PX / 2, mid + MIN_SPAN_PX / 2
    x0, x1, y0, y1 = left, w - right, top, h - bottom
    to_x = lambda t: x0 + (np.asarray(t) / max(d.lines - 1, 1)) * (x1 - x0)  # noqa: E731
    to_y = lambda v: y1 - (np.asarray(v) - lo) / (hi - lo) * (y1 - y0)  # noqa: E731
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    zero = int(round(float(to_y(0.0))))
    cv2.line(img, (x0, zero), (x1, zero), (170, 170, 170), 1)
    for t in c["knot_lines"]:
        x = int(round(float(to_x(min(max(t, 0), d.lines - 1)))))
        cv2.line(img, (x, y1), (x, y1 - 4), (0, 0, 0), 1)
    for values, colour in ((dx, DX_COLOUR), (dy, DY_COLOUR)):
        pts = np.stack([to_x(lines), to_y(values)], axis=1).round().astype(np.int32)
        cv2.polylines(img, [pts], False, colour, 1, cv2.LINE_AA)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for v in (lo, hi):
        cv2.putText(img, f"{v:+.1f}", (4, int(round(float(to_y(v)))) + 4), font, FONT_SCALE, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{title}: dx (red), dy (blue), grid px; max {c['max_px']:.2f}, RMS {c['rms_px']:.2f}",
                (x0, 18), font, FONT_SCALE, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"line 0 .. {d.lines - 1} (ticks: knots every {d.spacing:g} lines)", (x0, h - 10), font,
                FONT_SCALE, (0, 0, 0), 1, cv2.LINE_AA)
    return img
