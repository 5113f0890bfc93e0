"""Reading real DEM formats (GeoTIFF, ISIS3 .cub, PDS3 .IMG/.LBL written in tmp_path) and writing
GeoTIFF DEMs."""

import warnings

import numpy as np
import pyproj
import pytest
import rasterio
import rasterio.errors
from affine import Affine

from nacbase.errors import InputError, OutputError, RasterReadError, UnsupportedFormatError
from synth.dem import Dem, crs_wkt, generate_dem
from synth.dem_io import NODATA, read_dem, write_dem

POLAR = "IAU_2015:30135"


def _same_crs(wkt_a, wkt_b):
    """Two CRSs agree if they map the same lunar point to the same metres (GeoTIFF keys may
    rename the polar stereographic variant)."""
    geo = pyproj.CRS.from_user_input("IAU_2015:30100")
    pa = pyproj.Transformer.from_crs(geo, pyproj.CRS.from_wkt(wkt_a), always_xy=True).transform(30.0, -85.0)
    pb = pyproj.Transformer.from_crs(geo, pyproj.CRS.from_wkt(wkt_b), always_xy=True).transform(30.0, -85.0)
    return np.allclose(pa, pb, atol=1e-3)


def _raw_int16(rows=12, cols=16):
    raw = (np.arange(rows * cols, dtype=np.int16).reshape(rows, cols) * 7 - 300)
    raw[3, 5] = -32768
    raw[3, 6] = -32768
    return raw


def _check_scaled(dem, raw, scale, offset):
    valid = raw != -32768
    assert dem.heights.dtype == np.float32
    np.testing.assert_allclose(dem.heights[valid], raw[valid] * scale + offset, rtol=0, atol=1e-3)
    assert dem.valid is not None and np.array_equal(dem.valid, valid)
    # Nodata holes are filled from the nearest valid pixel (a left or right neighbour here).
    for c in (5, 6):
        neighbours = [raw[3, c - 1] * scale + offset, raw[3, c + 1] * scale + offset,
                      raw[2, c] * scale + offset, raw[4, c] * scale + offset]
        assert min(abs(dem.heights[3, c] - n) for n in neighbours) < 1e-3


def test_geotiff_round_trip_with_nodata(tmp_path):
    dem = generate_dem((64, 48), 5.0, seed=2)
    dem.valid = np.ones(dem.heights.shape, bool)
    dem.valid[10:12, 20:25] = False
    path = tmp_path / "dem.tif"
    write_dem(dem, path)
    with rasterio.open(path) as src:
        assert src.dtypes == ("float32",) and src.nodata == NODATA and src.count == 1
    back = read_dem(path)
    assert back.pixel_size == 5.0 and back.transform == dem.transform
    assert _same_crs(back.crs, dem.crs)
    np.testing.assert_array_equal(back.valid, dem.valid)
    np.testing.assert_array_equal(back.heights[dem.valid], dem.heights[dem.valid])
    assert np.isfinite(back.heights).all() and back.heights.min() > -1e6


def test_geotiff_scale_offset_nodata_and_window(tmp_path):
    raw = _raw_int16()
    path = tmp_path / "lola.tif"
    transform = Affine(20.0, 0, -160.0, 0, -20.0, 120.0)
    with rasterio.open(path, "w", driver="GTiff", width=16, height=12, count=1, dtype="int16",
                       crs=crs_wkt(POLAR), transform=transform, nodata=-32768) as dst:
        dst.scales, dst.offsets = (0.5,), (-1000.0,)
        dst.write(raw, 1)
    dem = read_dem(path)
    assert dem.pixel_size == 20.0 and dem.transform == transform
    _check_scaled(dem, raw, 0.5, -1000.0)
    win = read_dem(path, window=(4, 2, 6, 5))
    assert win.heights.shape == (5, 6)
    np.testing.assert_allclose(win.heights, dem.heights[2:7, 4:10], atol=1e-3)
    assert win.transform == transform @ Affine.translation(4, 2)
    np.testing.assert_array_equal(win.valid, dem.valid[2:7, 4:10])
    full_valid = read_dem(path, window=(0, 6, 16, 6))
    assert full_valid.valid is None
    for bad in [(10, 0, 7, 5), (0, 0, 16, 13), (-1, 0, 4, 4), (0, 0, 0, 4)]:
        with pytest.raises(InputError, match="window"):
            read_dem(path, window=bad)


def test_isis3_cube_with_scale_offset_and_nodata(tmp_path):
    raw = _raw_int16()
    path = tmp_path / "dem.cub"
    transform = Affine(5.0, 0, -40.0, 0, -5.0, 30.0)
    with rasterio.open(path, "w", driver="ISIS3", width=16, height=12, count=1, dtype="int16",
                       crs=crs_wkt(POLAR), transform=transform, nodata=-32768) as dst:
        dst.scales, dst.offsets = (0.25,), (100.0,)
        dst.write(raw, 1)
    dem = read_dem(path)
    assert dem.pixel_size == 5.0 and dem.transform == transform
    assert _same_crs(dem.crs, crs_wkt(POLAR))
    _check_scaled(dem, raw, 0.25, 100.0)
    win = read_dem(path, window=(1, 1, 3, 2))
    np.testing.assert_allclose(win.heights, dem.heights[1:3, 1:4], atol=1e-4)


def _write_pds3(tmp_path, raw, scale, offset):
    rows, cols = raw.shape
    raw.astype("<i2").tofile(tmp_path / "LDEM.IMG")
    label = f"""PDS_VERSION_ID = PDS3
RECORD_TYPE = FIXED_LENGTH
RECORD_BYTES = {cols * 2}
FILE_RECORDS = {rows}
^IMAGE = "LDEM.IMG"
OBJECT = IMAGE
  LINES = {rows}
  LINE_SAMPLES = {cols}
  SAMPLE_TYPE = LSB_INTEGER
  SAMPLE_BITS = 16
  UNIT = METER
  SCALING_FACTOR = {scale}
  OFFSET = {offset}
  MISSING_CONSTANT = -32768
END_OBJECT = IMAGE
OBJECT = IMAGE_MAP_PROJECTION
  MAP_PROJECTION_TYPE = "POLAR STEREOGRAPHIC"
  A_AXIS_RADIUS = 1737.4 <KM>
  B_AXIS_RADIUS = 1737.4 <KM>
  C_AXIS_RADIUS = 1737.4 <KM>
  COORDINATE_SYSTEM_NAME = PLANETOCENTRIC
  POSITIVE_LONGITUDE_DIRECTION = EAST
  CENTER_LATITUDE = -90.0 <DEG>
  CENTER_LONGITUDE = 0.0 <DEG>
  MAP_SCALE = 20.0 <METERS/PIXEL>
  LINE_PROJECTION_OFFSET = 5.5 <PIXEL>
  SAMPLE_PROJECTION_OFFSET = 7.5 <PIXEL>
  LINE_FIRST_PIXEL = 1
  LINE_LAST_PIXEL = {rows}
  SAMPLE_FIRST_PIXEL = 1
  SAMPLE_LAST_PIXEL = {cols}
END_OBJECT = IMAGE_MAP_PROJECTION
END
"""
    (tmp_path / "LDEM.LBL").write_text(label)
    return tmp_path / "LDEM.LBL"


def test_pds3_detached_label_heights(tmp_path):
    raw = _raw_int16()
    dem = read_dem(_write_pds3(tmp_path, raw, 0.5, 10.0))
    assert dem.pixel_size == 20.0
    # The projection origin (the pole) lies at the map centre: 16 x 12 pixels of 20 m.
    assert dem.transform.c == pytest.approx(-160.0) and dem.transform.f == pytest.approx(120.0)
    assert _same_crs(dem.crs, crs_wkt(POLAR))
    _check_scaled(dem, raw, 0.5, 10.0)
    win = read_dem(tmp_path / "LDEM.LBL", window=(8, 6, 8, 6))
    np.testing.assert_allclose(win.heights, dem.heights[6:, 8:], atol=1e-4)


def test_pds3_radius_product_becomes_heights(tmp_path):
    # LOLA LDEM style: radius = DN * 0.5 + 1737400 m; heights come back above the 1737.4 km sphere.
    raw = _raw_int16()
    dem = read_dem(_write_pds3(tmp_path, raw, 0.5, 1737400))
    _check_scaled(dem, raw, 0.5, 0.0)


def test_unknown_and_unusable_files(tmp_path):
    junk = tmp_path / "notes.xyz"
    junk.write_bytes(b"this is not a raster\x00\x01\x02" * 10)
    with pytest.raises(UnsupportedFormatError, match="notes.xyz"):
        read_dem(junk)
    with pytest.raises(RasterReadError, match="missing.tif"):
        read_dem(tmp_path / "missing.tif")
    data = np.zeros((8, 8), np.float32)
    for name, transform, message in [("rect.tif", Affine(2.0, 0, 0, 0, -3.0, 0), "square"),
                                     ("rot.tif", Affine(2.0, 0.5, 0, 0.5, -2.0, 0), "rotated"),
                                     ("south_up.tif", Affine(2.0, 0, 0, 0, 2.0, 0), "north-up")]:
        with rasterio.open(tmp_path / name, "w", driver="GTiff", width=8, height=8, count=1,
                           dtype="float32", crs=crs_wkt(POLAR), transform=transform) as dst:
            dst.write(data, 1)
        with pytest.raises(RasterReadError, match=message):
            read_dem(tmp_path / name)
    with rasterio.open(tmp_path / "geo.tif", "w", driver="GTiff", width=8, height=8, count=1,
                       dtype="float32", crs=crs_wkt("IAU_2015:30100"),
                       transform=Affine(0.01, 0, 0, 0, -0.01, -80)) as dst:
        dst.write(data, 1)
    with pytest.raises(RasterReadError, match="geographic"):
        read_dem(tmp_path / "geo.tif")


def test_ungeoreferenced_needs_pixel_size(tmp_path):
    path = tmp_path / "plain.tif"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
        dst = rasterio.open(path, "w", driver="GTiff", width=8, height=4, count=1, dtype="float32")
    with dst:
        dst.write(np.full((4, 8), 3.0, np.float32), 1)
    with pytest.raises(RasterReadError, match="no geotransform, so its metres per pixel are unknown"):
        read_dem(path)
    dem = read_dem(path, pixel_size=1.5)
    assert dem.pixel_size == 1.5 and dem.transform is None and dem.crs is None
    assert np.all(dem.heights == 3.0)


def test_write_dem_checks_output(tmp_path):
    dem = Dem(heights=np.zeros((4, 4), np.float32), pixel_size=2.0)
    with pytest.raises(OutputError, match="GeoTIFF"):
        write_dem(dem, tmp_path / "dem.png")
    path = tmp_path / "dem.tif"
    write_dem(dem, path)
    with pytest.raises(OutputError, match="exists"):
        write_dem(dem, path, overwrite=False)
    back = read_dem(path)
    assert back.pixel_size == 2.0 and back.crs is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dem.tif"]  # no temporary left behind
