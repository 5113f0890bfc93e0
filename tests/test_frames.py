"""Frames: opening rasters, sun geometry from labels and sidecars, and windowed resampled reads."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import rasterio
from affine import Affine

from nacbase.errors import InputError, RasterReadError, UnsupportedFormatError
from nacmosaic.frames import frame_stats, open_frame, open_frames, read_window, source_coords
from nacmosaic.sun import FrameSun, read_sun_csv, sun_from_tags



def _lunar():
    import pyproj

    return rasterio.crs.CRS.from_wkt(pyproj.CRS("IAU_2015:30135").to_wkt())


def _write(path, data, transform=Affine(1.5, 0, 1000.0, 0, -1.5, -2000.0), crs="lunar", nodata=None, tags=None):
    profile = dict(driver="GTiff", width=data.shape[1], height=data.shape[0], count=1, dtype=data.dtype.name,
                   transform=transform, nodata=nodata)
    if crs is not None:
        profile["crs"] = _lunar() if crs == "lunar" else crs
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(data, 1)
        if tags:
            ds.update_tags(**tags)
    return path


def _ramp(h=40, w=60, dtype=np.float32):
    y, x = np.mgrid[0:h, 0:w]
    return (3.0 * x + 0.5 * y + 10).astype(dtype)


def test_open_geotiff_reads_header_and_sun_tags(tmp_path):
    # SUB_SOLAR_AZIMUTH is clockwise from the image's right edge (PDS): -30 is 60 from grid north
    p = _write(tmp_path / "a.tif", _ramp(dtype=np.uint16), tags=dict(INCIDENCE_ANGLE="87.5", SUB_SOLAR_AZIMUTH="-30"))
    f = open_frame(p)
    assert (f.width, f.height, f.dtype) == (60, 40, "uint16")
    assert f.georeferenced and f.pixel_size == pytest.approx(1.5)
    assert f.sun == FrameSun(60.0, 2.5, "label")


def test_sun_from_nested_isis_style_label():
    label = {"IsisCube": {"Core": {}, "Mapping": {"ProjectionName": "PolarStereographic"}},
             "Instrument": {"IncidenceAngle": {"value": 84.0, "unit": "DEGREE"},
                            "SubSolarAzimuth": {"value": 190.0, "unit": "DEGREE"}}}
    assert sun_from_tags(label) == FrameSun(280.0, 6.0, "label")  # right-edge referenced: +90 on a map
    assert sun_from_tags({"INCIDENCE_ANGLE": "86.0 <DEG>", "SUB_SOLAR_AZIMUTH": "12.5 <DEG>"}) == FrameSun(102.5, 4.0, "label")
    assert sun_from_tags({"INCIDENCE_ANGLE": "86"}) is None  # azimuth missing: unknown


def test_sun_sidecar_csv(tmp_path):
    p = _write(tmp_path / "b.tif", _ramp())
    csv = tmp_path / "sun.csv"
    csv.write_text("file,azimuth_deg,elevation_deg\nb.tif,45,3.5\n")
    f = open_frames([p], csv)[0]
    assert f.sun == FrameSun(45.0, 3.5, "sidecar")
    bad = tmp_path / "bad.csv"
    bad.write_text("file,azimuth_deg,elevation_deg\nb.tif,45,95\n")
    with pytest.raises(InputError, match="bad.csv"):
        read_sun_csv(bad)
    worse = tmp_path / "worse.csv"
    worse.write_text("name,az\nb.tif,45\n")
    with pytest.raises(InputError, match="worse.csv: header name,az lacks file,azimuth_deg,elevation_deg"):
        read_sun_csv(worse)


def test_non_raster_and_missing_files(tmp_path):
    txt = tmp_path / "x.tif"
    txt.write_text("hello")
    with pytest.raises(UnsupportedFormatError, match="x.tif"):
        open_frame(txt)
    with pytest.raises(RasterReadError, match="nope.tif"):
        open_frame(tmp_path / "nope.tif")
    with pytest.raises(InputError):
        open_frames([])


def test_ungeoreferenced_frame_gets_first_frames_pixel_frame(tmp_path, caplog):
    a = _write(tmp_path / "a.tif", _ramp())
    b = _write(tmp_path / "b.tif", _ramp(), transform=Affine.identity(), crs=None)
    with caplog.at_level(logging.WARNING):
        fa, fb = open_frames([a, b])
    assert not fb.georeferenced and fb.transform == fa.transform and fb.crs == fa.crs
    assert any("no georeferencing" in r.getMessage() for r in caplog.records)


def test_read_window_identity_and_subpixel_shift(tmp_path):
    data = _ramp()
    f = open_frame(_write(tmp_path / "r.tif", data))
    ys, xs = np.mgrid[5:15, 10:30].astype(np.float64)
    v, ok = read_window(f, xs, ys)
    assert ok.all() and np.allclose(v, data[5:15, 10:30])
    # A linear ramp interpolates exactly: value(x, y) = 3x + 0.5y + 10 at pixel centres.
    v, ok = read_window(f, xs + 0.25, ys - 0.5)
    assert ok.all() and np.allclose(v, 3 * (xs + 0.25) + 0.5 * (ys - 0.5) + 10, atol=1e-3)
    # Outside the frame: invalid, zero.
    v, ok = read_window(f, xs + 100, ys)
    assert not ok.any() and not v.any()


def test_read_window_decimates_and_respects_nodata(tmp_path):
    data = _ramp(64, 64)
    data[:, 32:] = -9999.0
    f = open_frame(_write(tmp_path / "n.tif", data, nodata=-9999.0))
    assert f.nodata == -9999.0
    ys, xs = np.mgrid[0:16, 0:16].astype(np.float64) * 4 + 1.5  # every 4th pixel, block centres
    v, ok = read_window(f, xs, ys)
    assert ok[:, :7].all() and not ok[:, 8:].any()
    # Averaging 4x4 blocks of a linear ramp gives the ramp at the block centre.
    assert np.allclose(v[:, :7], 3 * xs[:, :7] + 0.5 * ys[:, :7] + 10, atol=0.6)


def test_float_nan_pixels_are_invalid(tmp_path):
    data = _ramp()
    data[10:20, 10:20] = np.nan
    f = open_frame(_write(tmp_path / "f.tif", data))
    ys, xs = np.mgrid[0:40, 0:60].astype(np.float64)
    v, ok = read_window(f, xs, ys)
    assert not ok[10:20, 10:20].any() and ok[30:, 30:].all()
    assert np.isfinite(v).all()


def test_source_coords_follow_pixel_centre_convention(tmp_path):
    f = open_frame(_write(tmp_path / "c.tif", _ramp()))
    # The centre of pixel (col 2, row 3) is at transform * (2.5, 3.5).
    mx, my = f.transform @ (2.5, 3.5)
    sx, sy = source_coords(f, np.array([mx]), np.array([my]), f.crs)
    assert sx[0] == pytest.approx(2.0) and sy[0] == pytest.approx(3.0)


def test_frame_stats_sees_shadow(tmp_path):
    data = np.zeros((50, 50), np.uint8)
    data[:, 25:] = 200
    f = open_frame(_write(tmp_path / "s.tif", data))
    st = frame_stats(f)
    assert st.p1 == 0 and st.p99 == 200 and 0 < st.shadow_level < 20
    assert st.valid_fraction == 1.0
