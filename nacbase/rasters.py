"""Open rasters through rasterio without its ``NotGeoreferencedWarning``.

Frames, PNGs and pixel-frame mosaics without a geotransform are legitimate here: ``open_frames``
reports a frame without georeferencing in its own words, and matching works in pixels. rasterio's
warning would add a two-line library message (with its source line) to every such read or write.
"""

from __future__ import annotations

import os
import warnings

import rasterio
from rasterio.errors import NotGeoreferencedWarning


def open_raster(path: str | os.PathLike, mode: str = "r", **profile):
    """``rasterio.open(path, mode, **profile)`` with the georeferencing warning silenced."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        return rasterio.open(path, mode, **profile)
