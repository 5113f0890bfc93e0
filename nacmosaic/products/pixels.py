"""How a product's stored values become the frame's pixels: decompanding (EDR), scaling to I/F
(CDR), special values as invalid (PDS and ISIS special pixels) and NAC-R sample mirroring.

:func:`read_pixels` is the one read path for frames (full-resolution or area-averaged windows).
Coordinates: a window is in the frame's pixel grid (x = sample/column, y = line/row, corner
based, as rasterio ``Window``); for a mirrored product the file window is the mirror image of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from rasterio.enums import MaskFlags, Resampling
from rasterio.windows import Window


@dataclass(frozen=True)
class PixelModel:
    """Conversion of stored values to pixel values.

    ``table``: linear value for each stored 8-bit value (decompanding), else None. Then
    ``value = table(stored) * scale + offset``. Stored values outside ``[valid_min, valid_max]``
    are invalid (special values). ``mirror_samples``: every line is stored right-to-left.
    ``units``: what the values are (``DN``, ``I/F``, or the label's unit).
    """

    table: tuple[float, ...] | None = None
    scale: float = 1.0
    offset: float = 0.0
    valid_min: float | None = None
    valid_max: float | None = None
    mirror_samples: bool = False
    units: str = "DN"

    @property
    def identity(self) -> bool:
        return (self.table is None and self.scale == 1.0 and self.offset == 0.0 and self.valid_min is None
                and self.valid_max is None and not self.mirror_samples)

    def convert(self, stored: np.ndarray) -> np.ndarray:
        """Pixel values (float32) of stored values (any shape; averaged values interpolate the table)."""
        out = np.asarray(stored, dtype=np.float64)
        if self.table is not None:
            out = np.interp(out, np.arange(len(self.table)), np.asarray(self.table))
        if self.scale != 1.0 or self.offset != 0.0:
            out = out * self.scale + self.offset
        return out.astype(np.float32)


def read_pixels(ds, model: PixelModel | None, width: int, window: Window,
                out_shape: tuple[int, int] | None = None,
                resampling: Resampling = Resampling.average) -> tuple[np.ndarray, np.ndarray]:
    """Band 1 of the open dataset ``ds`` over ``window`` (frame pixel grid), at full resolution or
    resampled to ``out_shape`` (rows, cols; area average unless ``resampling`` says otherwise).
    Returns ``(values float32, valid bool)``; invalid pixels hold 0.

    With special values, an averaged pixel is valid only when every stored value it covers is
    (:func:`_special_blocks` checks each block at full resolution, strip by strip), so a special
    value never leaks into an average.
    """
    model = model or PixelModel()
    win = window
    if model.mirror_samples:
        win = Window(width - window.col_off - window.width, window.row_off, window.width, window.height)
    kw = dict(window=win)
    if out_shape is not None:
        kw.update(out_shape=out_shape, resampling=resampling)
    stored = ds.read(1, masked=False, **kw)
    # float32 holds every 8- and 16-bit value exactly, so a stored value that needs no conversion
    # skips the float64 copy (a frame window is millions of pixels, read for every tile)
    exact32 = model.identity and stored.dtype.kind in "ui" and stored.dtype.itemsize <= 2
    data = stored.astype(np.float32 if exact32 else np.float64)
    if ds.mask_flag_enums[0] == [MaskFlags.all_valid]:  # no nodata, no mask: nothing to read
        valid = np.ones(data.shape, bool)
    else:
        mkw = dict(kw, resampling=Resampling.nearest) if out_shape is not None else kw
        valid = ds.read_masks(1, **mkw) > 0
    if stored.dtype.kind == "f":
        valid &= np.isfinite(data)
    if model.valid_min is not None or model.valid_max is not None:
        valid &= _in_range(model, data)
        if out_shape is not None and resampling != Resampling.nearest:
            valid &= ~_special_blocks(ds, model, win, out_shape)
    values = data if exact32 else model.convert(data)
    values[~valid] = 0.0
    if model.mirror_samples:
        values, valid = values[:, ::-1].copy(), valid[:, ::-1].copy()
    return values, valid


#: full-resolution pixels read at a time when checking averaged blocks for special values
STRIP_PIXELS = 8_000_000


def _in_range(model: PixelModel, stored: np.ndarray) -> np.ndarray:
    ok = np.ones(stored.shape, bool)
    if model.valid_min is not None:
        ok &= stored >= model.valid_min
    if model.valid_max is not None:
        ok &= stored <= model.valid_max
    return ok


def _special_blocks(ds, model: PixelModel, win: Window, out_shape: tuple[int, int]) -> np.ndarray:
    """True for each output pixel whose source block (every source pixel it touches, rounded
    outwards) holds a special value; reads ``win`` at full resolution in row strips."""
    out_h, out_w = out_shape
    width, height = int(win.width), int(win.height)
    sy, sx = height / out_h, width / out_w
    col_lo = np.floor(np.arange(out_w) * sx).astype(int)
    col_hi = np.minimum(np.ceil((np.arange(out_w) + 1) * sx).astype(int), width)
    bad = np.zeros(out_shape, bool)
    per_strip = max(1, int(STRIP_PIXELS // max(width * sy, 1)))
    for i0 in range(0, out_h, per_strip):
        rows = np.arange(i0, min(out_h, i0 + per_strip))
        lo = np.floor(rows * sy).astype(int)
        hi = np.minimum(np.ceil((rows + 1) * sy).astype(int), height)
        r0, r1 = int(lo[0]), int(hi[-1])
        stored = ds.read(1, masked=False, window=Window(win.col_off, win.row_off + r0, width, r1 - r0))
        special = (~_in_range(model, stored.astype(np.float64))).astype(np.int32)
        cum = np.vstack([np.zeros((1, width), np.int32), np.cumsum(special, axis=0)])
        row_any = (cum[hi - r0] - cum[lo - r0]) > 0
        cum2 = np.hstack([np.zeros((len(rows), 1), np.int32), np.cumsum(row_any, axis=1, dtype=np.int32)])
        bad[rows] = (cum2[:, col_hi] - cum2[:, col_lo]) > 0
    return bad
