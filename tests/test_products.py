"""Product readers on real LROC/ISIS files (tests/fixtures/real-lroc, see its README) and on
CDR-layout products written here in the real keyword layout: kind from the label, shape, units,
nodata / special values, product id, geometry kind, EDR decompanding and NAC-R mirroring."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from rasterio.windows import Window

from nacbase.rasters import open_raster

from nacmosaic.frames import frame_stats, open_frame, open_frames, read_window
from nacmosaic.products.compand import CompandingError, compand, decompand_table
from nacmosaic.products.pds3 import LabelError, parse_label, read_label
from nacmosaic.products.pixels import read_pixels

REAL = Path(__file__).parent / "fixtures" / "real-lroc"
EDR_TERMS = dict(xterm=(0, 32, 136, 543, 2207), mterm=(0.5, 0.25, 0.125, 0.0625, 0.03125), bterm=(0, 8, 25, 59, 128))
#: the CDR scaling factor ISIS lronac2pds writes (I/F per stored count)
CDR_SCALE = 3.0518509475997199e-05


def _grid(f):
    y, x = np.mgrid[0:f.height, 0:f.width].astype(np.float64)
    return x, y


def _raw(path):
    with open_raster(path) as ds:
        return ds.read(1)


# ---------------------------------------------------------------------------------------------
# EDR


def test_real_edr_reads_as_decompanded_dn():
    f = open_frame(REAL / "nacl.img")
    p = f.product
    assert (p.kind, p.product_id, p.instrument, p.units) == ("EDR", "M114145549LE", "NAC-L", "DN")
    assert (p.summing, p.frame_id, p.version, p.start_time) == (1, "LEFT", "v1.2", "2009-11-29T14:51:21.968000")
    assert (f.height, f.width, f.georeferenced, p.map_projected) == (10, 5064, False, False)
    assert not p.pixels.mirror_samples  # NAC-L is never mirrored
    assert any("truncated product" in w for w in p.warnings)  # the label's FILE_RECORDS: 52224 lines
    raw = _raw(REAL / "nacl.img")
    values, valid = read_window(f, *_grid(f))
    # hand-worked from the label's terms: stored 43 lies in segment 3 (43 - 25) / 0.125 = 144, its
    # bin is 144..151 (stored 44 starts at 152), so it decompands to 147.5
    assert (raw == 43).any()
    assert np.all(values[(raw == 43) & valid] == 147.5)
    # stored 10: segment 1, 10 / 0.5 = 20, bin 20..21 -> 20.5
    assert decompand_table(**EDR_TERMS)[10] == 20.5
    assert np.all(values[valid] == decompand_table(**EDR_TERMS)[raw[valid]])


def test_decompanding_is_the_middle_of_each_companding_bin():
    table = decompand_table(**EDR_TERMS)
    dn = np.arange(4096)
    stored = compand(dn, **EDR_TERMS)
    for c in np.unique(stored):
        assert table[c] == (dn[stored == c].min() + dn[stored == c].max()) / 2
    assert table[255] == 4079.5  # the top bin 4064..4095


def test_identity_companding_of_a_real_level1_archive_group():
    # M1333276014R's Archive group: XTerms (511, 0, 0, 0, 0): every stored value is below the
    # first break, so it is stored linearly
    table = decompand_table((511, 0, 0, 0, 0), EDR_TERMS["mterm"], (0, 0, 0, 0, 0))
    assert np.array_equal(table, np.arange(256))


def _patched_copy(src: Path, dst: Path, old: bytes, new: bytes) -> Path:
    data = src.read_bytes()
    assert data.count(old) == 1 and len(old) == len(new)  # same length: the label offsets hold
    dst.write_bytes(data.replace(old, new))
    return dst


def test_nac_right_before_version_1_30_is_mirrored(tmp_path):
    current = open_frame(REAL / "nacr.img")
    assert current.product.version == "v1.3" and not current.product.pixels.mirror_samples
    old = _patched_copy(REAL / "nacr.img", tmp_path / "old_nacr.img", b"PRODUCT_VERSION_ID                 = v1.3",
                        b"PRODUCT_VERSION_ID                 = v1.2")
    f = open_frame(old)
    assert f.product.instrument == "NAC-R" and f.product.pixels.mirror_samples
    a, _ = read_window(current, *_grid(current))
    b, _ = read_window(f, *_grid(f))
    np.testing.assert_array_equal(b, a[:, ::-1])
    # a window near the left edge reads the mirrored file's right edge
    x, y = np.meshgrid(np.arange(5, 25, dtype=float), np.arange(2, 6, dtype=float))
    w, _ = read_window(f, x, y)
    np.testing.assert_array_equal(w, a[2:6, ::-1][:, 5:25])


def test_edr_with_unknown_companding_is_refused(tmp_path):
    bad = _patched_copy(REAL / "nacl.img", tmp_path / "bad.img", b"(0.5, 0.25, 0.125", b"(0.5, 0.00, 0.125")
    with pytest.raises(CompandingError, match=r"bad.img: .*slope.*cannot decompand"):
        open_frame(bad)


def test_truncated_label_is_named(tmp_path):
    cut = tmp_path / "cut.img"
    cut.write_bytes((REAL / "nacl.img").read_bytes()[:1500])
    with pytest.raises(LabelError, match=r"cut.img: truncated PDS3 label"):
        open_frame(cut)


def test_label_parser_values_blocks_and_errors():
    label = read_label(REAL / "nacl.img")
    assert label.get("lro:xterm") == [0, 32, 136, 543, 2207]
    assert label.get("LINE_EXPOSURE_DURATION") == pytest.approx(0.3376) and label.units["LINE_EXPOSURE_DURATION"] == "ms"
    assert label.child("IMAGE").get("LINE_SAMPLES") == 5064
    assert label.get("DATA_QUALITY_DESC").startswith("The DATA_QUALITY_ID is set")
    nested = parse_label('A = 1 /* note */\nOBJECT = T\n  B = {"x", "y"}\nEND_OBJECT = T\n')
    assert nested.child("T").get("B") == ["x", "y"]
    with pytest.raises(LabelError, match="never closed"):
        parse_label("OBJECT = T\n  B = 2\n")


# ---------------------------------------------------------------------------------------------
# CDR (written here in the real keyword layout: ISIS lronac2pds's IMAGE object)


def write_cdr(path: Path, stored: np.ndarray, product_id: str = "M102128467LC", frame_id: str = "LEFT") -> Path:
    """A CDR-layout PDS3 product: attached label, 16-bit LSB integers scaled to I/F by
    SCALING_FACTOR, special values below VALID_MINIMUM."""
    h, w = stored.shape
    rec = 2 * w
    body = f"""DATA_SET_ID = "LRO-L-LROC-3-CDR-V1.0"
PRODUCT_ID = {product_id}
PRODUCT_TYPE = CDR
PRODUCT_VERSION_ID = "N/A"
INSTRUMENT_ID = LROC
FRAME_ID = {frame_id}
CROSSTRACK_SUMMING = 1
START_TIME = 2009-07-09T01:23:45.678
OBJECT = IMAGE
  LINES = {h}
  LINE_SAMPLES = {w}
  SAMPLE_BITS = 16
  SAMPLE_TYPE = LSB_INTEGER
  SCALING_FACTOR = {CDR_SCALE!r}
  VALID_MINIMUM = -32752
  NULL = -32768
  LOW_REPR_SATURATION = -32767
  LOW_INSTR_SATURATION = -32766
  HIGH_INSTR_SATURATION = -32765
  HIGH_REPR_SATURATION = -32764
  UNIT = "Scaled I/F"
END_OBJECT = IMAGE
END
"""
    n = (len(body) + 200) // rec + 1
    head = (f"PDS_VERSION_ID = PDS3\nRECORD_TYPE = FIXED_LENGTH\nRECORD_BYTES = {rec}\nFILE_RECORDS = {n + h}\n"
            f"LABEL_RECORDS = {n}\n^IMAGE = {n + 1}\n" + body).encode()
    path.write_bytes(head.ljust(n * rec, b" ") + stored.astype("<i2").tobytes())
    return path


def test_cdr_reads_as_iof_with_special_values_invalid(tmp_path):
    stored = (np.arange(40 * 64).reshape(40, 64) % 3000 + 100).astype(np.int16)
    stored[0, :5] = [-32768, -32767, -32765, -32764, -32752]  # four specials, then the valid minimum
    f = open_frame(write_cdr(tmp_path / "M102128467LC.IMG", stored))
    p = f.product
    assert (p.kind, p.product_id, p.units, p.instrument, f.georeferenced) == ("CDR", "M102128467LC", "I/F", "NAC-L", False)
    values, valid = read_window(f, *_grid(f))
    assert valid[0, :5].tolist() == [False, False, False, False, True]
    np.testing.assert_allclose(values[valid], stored[valid] * CDR_SCALE, rtol=1e-6)
    assert 0 < frame_stats(f).p50 < 0.1  # I/F, not counts


def test_averaged_reads_never_mix_in_special_values(tmp_path):
    stored = np.full((32, 32), 2000, np.int16)
    stored[0, 0] = -32767  # one low-saturation pixel in the top-left 4 x 4 block
    f = open_frame(write_cdr(tmp_path / "M1LC.IMG", stored))
    with open_raster(f.path) as ds:
        values, valid = read_pixels(ds, f.product.pixels, f.width, Window(0, 0, 32, 32), (8, 8))
    assert not valid[0, 0] and valid.sum() == 63
    np.testing.assert_allclose(values[valid], 2000 * CDR_SCALE, rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# ISIS cubes, other products


#: ISIS float32 special pixels (SpecialPixel.h): Null, Lrs, Lis, His, Hrs
ISIS_SPECIALS4 = {"Null": 0xFF7FFFFB, "Lrs": 0xFF7FFFFC, "Lis": 0xFF7FFFFD, "His": 0xFF7FFFFE, "Hrs": 0xFF7FFFFF}
#: the real cube's data: attached label of 65536 bytes, one 400 x 400 tile of LSB float32
CUBE_DATA_OFFSET, CUBE_SIDE = 65536, 400


def test_real_level1_cube_is_iof_with_special_pixels_invalid(tmp_path):
    src = REAL / "M143947267L.cal.echo.crop.cub"
    f = open_frame(src)
    p = f.product
    assert (p.kind, p.product_id, p.instrument, p.units) == ("ISIS level 1", "M143947267LE", "NAC-L", "I/F")
    assert (p.start_time, p.summing, f.georeferenced) == ("2010-11-09T13:06:40.356", 1, False)
    assert (f.height, f.width, f.dtype) == (400, 400, "float32")
    values, valid = read_window(f, *_grid(f))
    assert valid.all() and 0.0 < np.median(values) < 0.5  # calibrated I/F, no special pixels in the crop
    # the same cube with each special pixel kind written into line 3: GDAL declares only Null as
    # nodata, the reader drops all five
    data = bytearray(src.read_bytes())
    for k, bits in enumerate(ISIS_SPECIALS4.values()):
        at = CUBE_DATA_OFFSET + 4 * (3 * CUBE_SIDE + 10 + k)
        data[at:at + 4] = np.array([bits], "<u4").tobytes()
    poked = tmp_path / "poked.cub"
    poked.write_bytes(bytes(data))
    g = open_frame(poked)
    values, valid = read_window(g, *_grid(g))
    assert valid[3, 10:15].tolist() == [False] * 5 and valid.sum() == 400 * 400 - 5
    assert np.all(np.abs(values[valid]) < 10)


def test_real_map_projected_non_nac_cube_reads_generic_with_a_warning(caplog):
    f = open_frame(REAL / "WAC_GLD100_V1.0_GLOBAL_with_LOLA_30M_POLE.16bit.reduced.cub")
    p = f.product
    assert (p.kind, p.map_projected, f.georeferenced) == ("ISIS level 2", True, True)
    assert "Equirectangular" in f.crs.to_wkt() and f.transform.a == 12800.0
    assert any("not an LROC NAC product" in w for w in p.warnings)
    assert "not an LROC NAC product" in caplog.text
    values, valid = read_window(f, *_grid(f))
    # SignedWord with Base 1737400 and Multiplier 0.5: lunar radii in metres
    assert 1.72e6 < np.median(values[valid]) < 1.75e6


def test_real_level1_cubes_open_without_placement(tmp_path, caplog):
    frames = open_frames([REAL / "M143947267L.cal.echo.crop.cub", REAL / "M1333276014R.default.crop.cub"])
    assert [f.product.product_id for f in frames] == ["M143947267LE", "M1333276014RE"]
    assert all(f.crs is None for f in frames) and "no georeferencing" in caplog.text


def test_kind_comes_from_the_label_not_the_extension(tmp_path):
    disguised = shutil.copy(REAL / "M1333276014R.default.crop.cub", tmp_path / "frame.tif")
    assert open_frame(disguised).product.kind == "ISIS level 1"
    edr = shutil.copy(REAL / "nacl.img", tmp_path / "M114145549LE.cub")
    assert open_frame(edr).product.kind == "EDR"
