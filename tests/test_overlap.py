"""Mosaic grid, footprints and the overlap graph."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyproj
import pytest
from affine import Affine
from rasterio.crs import CRS

from nacbase.errors import InputError
from nacmosaic.frames import Frame
from nacmosaic.grid import mosaic_grid
from nacmosaic.overlap import connected_groups, footprint, isolated_frames, overlap_pairs

LUNAR = CRS.from_wkt(pyproj.CRS("IAU_2015:30135").to_wkt())


def _frame(name, x0, y0, w=100, h=200, res=1.5, crs=LUNAR):
    return Frame(path=Path(name), crs=crs, transform=Affine(res, 0, x0, 0, -res, y0),
                 width=w, height=h, dtype="uint8", nodata=None, sun=None, georeferenced=True)


def test_grid_covers_frames_on_first_frames_lattice():
    a = _frame("a", 0.0, 0.0)
    b = _frame("b", 100.25, -30.0, res=3.0)  # coarser, off-lattice
    g = mosaic_grid([a, b])
    assert g.res == 1.5  # the finest input
    assert (g.transform.c / 1.5) == pytest.approx(round(g.transform.c / 1.5))
    fa, fb = footprint(a, g), footprint(b, g)
    assert (fa.x0, fa.y0, fa.x1, fa.y1) == pytest.approx((0, 0, 100, 200))
    assert fb.x1 <= g.width and fb.y1 <= g.height
    assert fb.x1 - fb.x0 == pytest.approx(200)  # 100 px of 3 m = 200 grid px of 1.5 m
    g2 = mosaic_grid([a, b], res=3.0, margin_m=30.0)
    assert g2.res == 3.0 and footprint(a, g2).x0 == pytest.approx(10)
    with pytest.raises(InputError, match="^res "):
        mosaic_grid([a], res=-1.0)


def test_footprints_in_another_crs_are_reprojected():
    geo_b = _frame("b", 0.0, 0.0)
    # The same frame expressed in a CRS with the origin moved 1 km east.
    shifted = CRS.from_wkt(pyproj.CRS.from_proj4(
        "+proj=stere +lat_0=-90 +lon_0=0 +k=1 +x_0=1000 +y_0=0 +R=1737400 +units=m +no_defs").to_wkt())
    c = _frame("c", 1000.0, 0.0, crs=shifted)
    g = mosaic_grid([geo_b, c])
    fb, fc = footprint(geo_b, g), footprint(c, g)
    assert (fc.x0, fc.y0, fc.x1, fc.y1) == pytest.approx((fb.x0, fb.y0, fb.x1, fb.y1), abs=1e-3)


def test_pairs_need_overlap_within_the_margin():
    a = _frame("a", 0.0, 0.0)
    b = _frame("b", 100.0, 0.0)    # overlaps a by 50 m (33 px)
    c = _frame("c", 190.0, 0.0)    # 40 m gap from a: the margins (45 m each) bridge it
    far = _frame("far", 5000.0, 0.0)
    g = mosaic_grid([a, b, c, far])
    fps = [footprint(f, g) for f in (a, b, c, far)]
    pairs = overlap_pairs(fps, margin_px=0.0)
    assert [(p.i, p.j) for p in pairs] == [(0, 1), (1, 2)]
    pairs = overlap_pairs(fps, margin_px=30.0)  # 45 m
    assert [(p.i, p.j) for p in pairs] == [(0, 1), (0, 2), (1, 2)]
    w = pairs[0].window  # a and b grown by 30 px
    assert w.x0 == pytest.approx(fps[1].x0 - 30) and w.x1 == pytest.approx(fps[0].x1 + 30)
    assert isolated_frames(4, pairs) == [3]


def test_connected_groups():
    groups = connected_groups(6, [(0, 1), (1, 2), (4, 5)])
    assert groups == [[0, 1, 2], [4, 5], [3]]
    assert connected_groups(2, []) == [[0], [1]]


def test_frame_to_grid_and_back_follow_the_pixel_centre_convention():
    from nacmosaic.grid import frame_to_grid, grid_to_frame

    a = _frame("a", 0.0, 0.0)
    b = _frame("b", 30.0, -15.0)  # 20 px right, 10 px down of a at 1.5 m/px
    g = mosaic_grid([a, b])
    pts = np.array([[0.0, 0.0], [10.25, 3.5], [-0.5, -0.5]])
    np.testing.assert_allclose(frame_to_grid(b, g, pts) - frame_to_grid(a, g, pts), [[20, 10]] * 3, atol=1e-9)
    gx, gy = grid_to_frame(b, g, *frame_to_grid(b, g, pts).T)
    np.testing.assert_allclose(np.stack([gx, gy], 1), pts, atol=1e-9)
