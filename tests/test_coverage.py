"""Compositing only the tiles a frame's data reaches (issue 23, defect 9): the cells that may hold
data, and a mosaic that is the same pixel for pixel whether the empty tiles are skipped or not."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio
from affine import Affine
from rasterio.windows import Window
from scipy.ndimage import gaussian_filter

from nacmosaic.compose import ComposeConfig, Placement, compose, corrected_bbox
from nacmosaic.coverage import cells_in_grid, data_cells, tiles_reached
from nacmosaic.frames import open_frame
from nacmosaic.grid import mosaic_grid
from nacmosaic.transforms import shift_matrix

#: a frame far larger than its data: 800 x 640 px, data in a 300 x 200 px block near one corner
SIZE = (640, 800)
DATA = Window(40, 30, 300, 200)


def _sparse_frame(path, nodata=0, data_window=DATA):
    """A tiled uint8 GeoTIFF of SIZE with texture only in ``data_window``; the rest is never written
    (sparse, read as ``nodata``)."""
    rng = np.random.default_rng(1)
    tex = gaussian_filter(rng.normal(size=(data_window.height, data_window.width)), 2.0)
    tex = (40 + 180 * (tex - tex.min()) / np.ptp(tex)).astype(np.uint8)
    profile = dict(driver="GTiff", width=SIZE[1], height=SIZE[0], count=1, dtype="uint8", nodata=nodata,
                   crs="EPSG:32631", transform=Affine(2.0, 0, 500000, 0, -2.0, 4000000), tiled=True,
                   blockxsize=256, blockysize=256, SPARSE_OK=True)
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(tex, 1, window=data_window)
    return open_frame(path)


def test_data_cells_are_the_cells_holding_valid_pixels(tmp_path):
    frame = _sparse_frame(tmp_path / "f.tif")
    cells = data_cells(frame, cell=100)
    # the data spans columns 40-339 and rows 30-229: cells 0-3 across, 0-2 down
    assert sorted(map(tuple, cells[:, :2].astype(int))) == [(x, y) for x in (0, 100, 200, 300) for y in (0, 100, 200)]
    assert cells[:, 2].max() == 400 and cells[:, 3].max() == 300


def test_a_frame_without_a_mask_covers_every_cell_unread(tmp_path):
    frame = _sparse_frame(tmp_path / "f.tif", nodata=None)  # sparse blocks read as valid zeros
    cells = data_cells(frame, cell=256)
    assert len(cells) == 3 * 4 and cells[:, 2].max() == SIZE[1] and cells[:, 3].max() == SIZE[0]


def test_tiles_reached_counts_the_halo_and_touching_edges():
    reach = tiles_reached(np.array([[140.0, 10.0, 150.0, 20.0]]), width=400, height=300, tile=100, halo=30)
    assert reach.tolist() == [[False, True, False, False], [False, False, False, False],
                              [False, False, False, False]]
    # a box ending exactly where a tile's halo starts still touches it, as compose's bbox test has it
    assert tiles_reached(np.array([[10.0, 10.0, 70.0, 20.0]]), 400, 300, 100, 30)[0].tolist() == \
        [True, True, False, False]
    assert not tiles_reached(np.array([[-500.0, -500.0, -100.0, -100.0]]), 400, 300, 100, 30).any()


def _compose(frame, grid, correction, tmp_path, name, use_cells):
    bbox = corrected_bbox(frame, grid, correction)
    cells = cells_in_grid(frame, grid, correction, data_cells(frame, cell=64), bbox, (0, 0)) if use_cells else None
    pl = Placement(frame, np.linalg.inv(correction), 1.0, 10.0, bbox, cells)
    dst = tmp_path / f"{name}.tif"
    counts = compose([pl], grid, dst, "uint8", 0, ComposeConfig(tile=128))
    with rasterio.open(dst) as ds:
        return ds.read(1), counts


@pytest.mark.parametrize("turn_deg", [0.0, 30.0])
def test_skipping_tiles_without_data_changes_no_pixel(turn_deg, tmp_path):
    frame = _sparse_frame(tmp_path / "f.tif")
    grid = mosaic_grid([frame])
    c, s = np.cos(np.radians(turn_deg)), np.sin(np.radians(turn_deg))
    centre = (DATA.col_off + DATA.width / 2, DATA.row_off + DATA.height / 2)  # turned about the data's centre
    correction = shift_matrix(*centre) @ np.array([[c, -s, 7.3], [s, c, -4.1], [0, 0, 1]]) @ \
        shift_matrix(-centre[0], -centre[1])
    every, counts_every = _compose(frame, grid, correction, tmp_path, "every", use_cells=False)
    some, counts_some = _compose(frame, grid, correction, tmp_path, "some", use_cells=True)
    assert (every > 0).sum() > 40000  # the data block is in the mosaic...
    assert np.array_equal(some, every)  # ...and identical, pixel for pixel
    assert counts_some["tiles_with_data"] == counts_every["tiles_with_data"]
    # 800 x 640 px: 7 x 5 tiles, of which the data (with the blend's context, about 200 px) reaches
    # 5 x 4 unturned; turned, the whole frame's box reaches them all, the data fewer
    assert counts_every["tiles_composed"] == 35
    assert counts_some["tiles_composed"] <= 20 if turn_deg == 0 else counts_some["tiles_composed"] < 35
