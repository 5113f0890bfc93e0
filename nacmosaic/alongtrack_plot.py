"""Small pictures of each strip's estimated along-track displacement, beside the preview:
``<out>.alongtrack/<frame>.png`` (dx and dy in grid pixels against the frame line), drawn with
OpenCV so a build needs no plotting library.

The folder is an output of the build like the others: an existing one is replaced only with
``--overwrite`` (:func:`check_plots_dir`), and replaced whole, so it never mixes pictures of two
builds: the new pictures are written into a hidden sibling folder, which then takes the old
one's place by two renames (POSIX has no atomic exchange of a non-empty folder).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from nacbase.atomic import glob_escape
from nacbase.errors import OutputError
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


def check_plots_dir(output: Path, overwrite: bool) -> Path:
    """Before any work: raise :class:`OutputError` when the plot folder of ``output`` exists and
    ``overwrite`` is false, or exists and is not a folder. Returns the folder's path."""
    folder = plots_dir(Path(output))
    if folder.exists() or folder.is_symlink():
        if not folder.is_dir() or folder.is_symlink():
            raise OutputError(f"{folder}: exists and is not a folder (the along-track plots go there)")
        if not overwrite:
            raise OutputError(f"{folder}: already exists (pass --overwrite to replace it)")
    return folder


def write_displacement_plots(record: "BuildRecord", output: Path) -> list[Path]:
    """One picture per frame of the build with a displacement, in a fresh plot folder that
    replaces any earlier one whole (one left by an earlier build is removed when this build has
    no strips: its pictures are not of this mosaic). Call it with the build's work folder locked
    (:class:`nacmosaic.worklock.WorkLock`): it also removes what a killed run left. Returns the
    pictures' paths."""
    folder = plots_dir(output)
    for stale in _temporaries(folder):
        shutil.rmtree(stale, ignore_errors=True)
    disps = record.solution.displacements if record.solution is not None else []
    todo = [(k, d) for k, d in enumerate(disps) if d is not None and k < len(record.inputs)]
    if not todo:
        if folder.is_dir():
            shutil.rmtree(folder)
        return []
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    try:
        names = []
        for k, d in todo:
            name = f"{record.frames[k].path.stem}.png"
            ok, data = cv2.imencode(".png", render_displacement(d, record.frames[k].name))
            (tmp / name).write_bytes(data.tobytes())
            names.append(name)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it 0700; outputs get the usual permissions
        _replace_folder(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return [folder / name for name in names]


def _replace_folder(new: Path, folder: Path) -> None:
    """Put the folder ``new`` in ``folder``'s place: the old one is renamed aside (into a hidden
    sibling), ``new`` renamed in, and only then the old one deleted."""
    if not folder.exists():
        os.rename(new, folder)
        return
    aside = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    os.rename(folder, aside / folder.name)
    try:
        os.rename(new, folder)
    except BaseException:
        with contextlib.suppress(OSError):
            os.rename(aside / folder.name, folder)  # put the old pictures back
            aside.rmdir()
        raise
    shutil.rmtree(aside, ignore_errors=True)


def _temporaries(folder: Path) -> list[Path]:
    """Hidden sibling folders that :func:`write_displacement_plots` makes (``.NAME.XXXXXXXX``,
    the random part as :func:`tempfile.mkdtemp` draws it), left behind by a killed run."""
    if not folder.parent.is_dir():
        return []
    pattern = re.compile(re.escape(f".{folder.name}.") + r"[a-z0-9_]{8}$")
    return [p for p in folder.parent.glob(glob_escape(f".{folder.name}.") + "*") if pattern.match(p.name) and p.is_dir()]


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
