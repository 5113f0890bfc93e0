"""Where a frame holds data, in cells: compositing warps a frame only into the tiles its data
can reach, not every tile of its bounding box.

A frame's bounding box in the mosaic grid can be far larger than its data: a header claiming
100,000 x 100,000 px with data in one corner, or a long strip crossing the grid diagonally. Each
frame is cut into square cells of :data:`CELL_PX` frame pixels; a cell counts as holding data
when any of its pixels is valid by GDAL's mask (nodata, mask band or alpha; a frame whose mask
says every pixel is valid is not read at all). The test is conservative: a cell may hold only
pixels the warp later finds invalid (special values, NaN without a NaN nodata), never the other
way round, so skipping the cells without data leaves every composited pixel as it was.

Coordinates: cells are boxes of frame pixel edges (x0, y0, x1, y1; (0, 0) = the top-left corner
of the top-left pixel, x = column) and become boxes of mosaic-grid pixel edges; tiles are
(col, row, width, height) windows of whole output pixels.
"""

from __future__ import annotations

import math

import numpy as np
from rasterio.enums import MaskFlags
from rasterio.errors import RasterioError
from rasterio.windows import Window

from nacbase.errors import RasterReadError, first_line
from nacbase.rasters import open_raster
from nacmosaic.frames import Frame
from nacmosaic.grid import MosaicGrid, frame_edge_points, frame_to_grid
from nacmosaic.transforms import apply

#: cell side (frame pixels): a NAC frame (5064 x 52224 px) has 20 x 204 cells; a 100,000 px
#: header 391 x 391, whose corner boxes stay cheap to map and to test against the tiles
CELL_PX = 256
#: largest piece (pixels) of the frame's mask read at once while scanning (16 MiB of uint8)
SCAN_CHUNK_PX = 2**24
#: output pixels added around every cell box: the warp's bilinear and decimated reads reach a
#: pixel past a valid source pixel, and a cell's edges bend slightly under reprojection
CELL_PAD_PX = 2.0


def data_cells(frame: Frame, cell: int = CELL_PX) -> np.ndarray:
    """Boxes (N, 4) of frame pixel edges (x0, y0, x1, y1), ``cell`` px a side (clipped to the
    frame), that may hold valid pixels; every cell when GDAL's mask says all pixels are valid."""
    try:
        with open_raster(frame.path) as ds:
            if ds.mask_flag_enums[0] == [MaskFlags.all_valid]:
                has = np.ones((math.ceil(frame.height / cell), math.ceil(frame.width / cell)), bool)
            else:
                has = _scan(ds, frame.width, frame.height, cell)
    except RasterioError as err:
        raise RasterReadError(f"{frame.path}: read failed ({first_line(err)})") from None
    rows, cols = np.nonzero(has)
    x0, y0 = cols * cell, rows * cell
    boxes = np.stack([x0, y0, np.minimum(x0 + cell, frame.width), np.minimum(y0 + cell, frame.height)], 1)
    pixels = frame.product.pixels if frame.product is not None else None
    if pixels is not None and pixels.mirror_samples:  # the file's columns run right to left in the frame
        boxes = np.stack([frame.width - boxes[:, 2], boxes[:, 1], frame.width - boxes[:, 0], boxes[:, 3]], 1)
    return boxes.astype(np.float64)


def _scan(ds, width: int, height: int, cell: int) -> np.ndarray:
    """(cell rows, cell columns): whether any pixel of band 1 is valid in each cell (file pixels)."""
    n_rows, n_cols = math.ceil(height / cell), math.ceil(width / cell)
    has = np.zeros((n_rows, n_cols), bool)
    chunk_cols = max(1, SCAN_CHUNK_PX // (cell * cell)) * cell  # columns read at once, whole cells
    for r in range(n_rows):
        y0, h = r * cell, min(cell, height - r * cell)
        for x0 in range(0, width, chunk_cols):
            w = min(chunk_cols, width - x0)
            mask = ds.read_masks(1, window=Window(x0, y0, w, h))
            k = math.ceil(w / cell)
            padded = np.zeros((h, k * cell), np.uint8)
            padded[:, :w] = mask
            has[r, x0 // cell:x0 // cell + k] = padded.reshape(h, k, cell).max(axis=(0, 2)) > 0
    return has


def cells_in_grid(frame: Frame, grid: MosaicGrid, correction: np.ndarray, cells: np.ndarray,
                  bbox: tuple[float, float, float, float], offset: tuple[int, int]) -> np.ndarray:
    """The ``cells`` (frame pixel edges) as boxes of output-grid pixel edges (N, 4): mapped
    through the frame's georeferencing and ``correction`` (working-grid pixels), less ``offset``
    (the output grid's (col, row) in the working grid), grown by :data:`CELL_PAD_PX` and by
    however much ``bbox`` (the frame's box in working-grid pixel edges, which an along-track
    displacement widens) exceeds the box of the corrected frame itself."""
    if len(cells) == 0:
        return np.zeros((0, 4))
    corners = np.concatenate([cells[:, [0, 1]], cells[:, [2, 1]], cells[:, [0, 3]], cells[:, [2, 3]]])
    p = apply(correction, frame_to_grid(frame, grid, corners - 0.5)) + 0.5  # edges -> centres -> edges
    n = len(cells)
    xs, ys = p[:, 0].reshape(4, n), p[:, 1].reshape(4, n)
    boxes = np.stack([xs.min(0), ys.min(0), xs.max(0), ys.max(0)], 1)
    edges = apply(correction, frame_to_grid(frame, grid, frame_edge_points(frame))) + 0.5
    x0, y0 = edges.min(axis=0)
    x1, y1 = edges.max(axis=0)
    grow = max(0.0, x0 - bbox[0], y0 - bbox[1], bbox[2] - x1, bbox[3] - y1)
    pad = CELL_PAD_PX + grow
    return boxes + np.array([-pad - offset[0], -pad - offset[1], pad - offset[0], pad - offset[1]])


def tiles_reached(boxes: np.ndarray, width: int, height: int, tile: int, halo: int) -> np.ndarray:
    """(tile rows, tile columns) of a ``width`` x ``height`` px grid cut into ``tile`` px tiles:
    whether a box (output pixel edges) touches the tile grown by ``halo`` px each side (the
    context a tile is blended with, as :func:`nacmosaic.compose.compose` reads it)."""
    n_rows, n_cols = math.ceil(height / tile), math.ceil(width / tile)
    reach = np.zeros((n_rows, n_cols), bool)
    if len(boxes) == 0:
        return reach
    # tile k spans [k*tile - halo, k*tile + tile + halo]; a box touches it when it overlaps that span
    # (touching counts, as in compose's bounding-box test): k from ceil((x0 - halo) / tile - 1) to
    # floor((x1 + halo) / tile)
    c0 = np.clip(np.ceil((boxes[:, 0] - halo) / tile - 1).astype(int), 0, n_cols - 1)
    c1 = np.clip(np.floor((boxes[:, 2] + halo) / tile).astype(int), 0, n_cols - 1)
    r0 = np.clip(np.ceil((boxes[:, 1] - halo) / tile - 1).astype(int), 0, n_rows - 1)
    r1 = np.clip(np.floor((boxes[:, 3] + halo) / tile).astype(int), 0, n_rows - 1)
    inside = (boxes[:, 2] >= -halo) & (boxes[:, 3] >= -halo) & (boxes[:, 0] <= width + halo) & \
             (boxes[:, 1] <= height + halo)
    for a, b, c, d in zip(r0[inside], r1[inside], c0[inside], c1[inside]):
        reach[a:b + 1, c:d + 1] = True
    return reach

