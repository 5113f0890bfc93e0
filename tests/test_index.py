"""The LROC cumulative index: layout from the real label, the real rows parsed at the label's byte
positions, streaming lookups by product id, sun geometry (and its grid convergence), precedence
CSV > index > label, and bad index input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from affine import Affine

from nacbase.errors import InputError, ParameterError
from nacbase.rasters import open_raster
from nacmosaic.frames import open_frames
from nacmosaic.index_sun import sun_from_row, with_index_sun
from nacmosaic.products import cumindex
from nacmosaic.products.cumindex import find_rows, index_product_id, label_beside, read_layout
from nacmosaic.products.pds3 import LabelError

FIX = Path(__file__).parent / "fixtures" / "lroc-index"
LABEL = FIX / "CUMINDEX_0066C.LBL"
TABLE = FIX / "CUMINDEX_head200.TAB"
ROW = 903


def _rows() -> list[bytes]:
    data = TABLE.read_bytes()
    return [data[k:k + ROW] for k in range(0, len(data), ROW)]


def test_layout_from_the_real_label():
    layout = read_layout(LABEL)
    assert layout.row_bytes == ROW and len(layout.columns) == 83
    pid = layout.columns["PRODUCT_ID"]
    assert (pid.start, pid.size, pid.data_type) == (122, 13, "CHARACTER")  # START_BYTE 123 is 1-based
    inc = layout.columns["INCIDENCE_ANGLE"]
    assert (inc.start, inc.size, inc.data_type, inc.not_applicable) == (732, 6, "ASCII_REAL", 999.99)


def test_every_real_row_has_its_columns_at_the_labels_byte_positions():
    layout = read_layout(LABEL)
    rows = _rows()
    assert len(rows) == 200 and all(r.endswith(b"\r\n") for r in rows)
    for row in rows:
        for c in layout.columns.values():
            before, after = row[c.start - 1:c.start], row[c.start + c.size:c.start + c.size + 1]
            if c.data_type == "CHARACTER":  # quoted: "value",
                assert before == b'"' and after == b'"', (c.name, row[c.start - 2:c.start + c.size + 2])
            else:  # numbers sit between commas (the first column starts the row)
                assert before in (b",", b"") and after in (b",", b"\r"), (c.name, row[c.start - 2:c.start + c.size + 2])


def test_real_rows_spot_checked_against_the_text():
    layout = read_layout(LABEL)
    rows = find_rows(TABLE, layout, ["M101013931LE", "M101014224RE", "M101013765CE"])
    left = rows["M101013931LE"]
    assert (left["NAC_FRAME_ID"], left["IMAGE_LINES"], left["LINE_SAMPLES"]) == ("LEFT", 52224, 2532)
    assert (left["ORBIT_NUMBER"], left["SLEW_ANGLE"], left["RESOLUTION"]) == (72, -0.019, 0.991)
    assert (left["INCIDENCE_ANGLE"], left["NORTH_AZIMUTH"], left["SUB_SOLAR_AZIMUTH"]) == (90.01, 354.26, 181.14)
    assert (left["CENTER_LATITUDE"], left["CENTER_LONGITUDE"]) == (-89.34, 55.26)
    assert (left["UPPER_LEFT_LATITUDE"], left["UPPER_LEFT_LONGITUDE"]) == (-89.10, 130.66)
    assert (left["LOWER_RIGHT_LATITUDE"], left["LOWER_RIGHT_LONGITUDE"]) == (-88.60, 16.79)
    assert (left["ORBIT_NODE"], left["LRO_FLIGHT_DIRECTION"]) == ("A", "-X")
    assert left["START_TIME"] == "2009-06-30 15:11:03.744"
    assert left["WAC_EXPOSURE_DURATION"] is None  # 9.99999 is the label's NOT_APPLICABLE_CONSTANT
    right = rows["M101014224RE"]
    assert (right["IMAGE_LINES"], right["LINE_SAMPLES"], right["EMISSION_ANGLE"]) == (5120, 5064, 1.13)
    assert rows["M101013765CE"]["NAC_FRAME_ID"] is None  # a WAC row: N/A


def test_real_rows_beyond_the_first_twelve_spot_checked_against_the_text():
    layout = read_layout(LABEL)
    rows = _rows()
    assert len(rows) == 200 and len({layout.parse_row(r)["PRODUCT_ID"] for r in rows}) == 200
    row100 = layout.parse_row(rows[99])  # the 100th row, read off the text
    assert (row100["PRODUCT_ID"], row100["NAC_FRAME_ID"], row100["ORBIT_NUMBER"]) == ("M101018066RE", "RIGHT", 73)
    assert (row100["CENTER_LATITUDE"], row100["CENTER_LONGITUDE"], row100["INCIDENCE_ANGLE"]) == (64.65, 174.68, 90.43)
    assert row100["START_TIME"] == "2009-06-30 16:19:59.697"
    found = find_rows(TABLE, layout, ["M101022926RE", "M101020920ME"])
    last = found["M101022926RE"]  # the 200th row: a 104448-line product near the equator, orbit 74
    assert (last["IMAGE_LINES"], last["LINE_SAMPLES"], last["ORBIT_NUMBER"]) == (104448, 2532, 74)
    assert (last["CENTER_LATITUDE"], last["CENTER_LONGITUDE"], last["RESOLUTION"]) == (10.44, 352.36, 2.519)
    wac = found["M101020920ME"]  # a WAC monochrome row (row 155): no NAC frame
    assert wac["NAC_FRAME_ID"] is None and wac["CENTER_LATITUDE"] == -84.99


def _synthetic_table(tmp_path: Path, n: int) -> tuple[Path, list[str]]:
    """``n`` rows in the real layout: the real rows repeated with PRODUCT_ID rewritten to unique
    (synthetic) ids, to exercise streaming over many chunks."""
    rows, ids, out = _rows(), [], bytearray()
    for k in range(n):
        pid = f"M9{k:09d}LE"
        row = bytearray(rows[k % len(rows)])
        row[122:135] = f"{pid:>13}".encode()
        out += row
        ids.append(pid)
    path = tmp_path / "CUMINDEX.TAB"
    path.write_bytes(bytes(out))
    (tmp_path / "CUMINDEX.LBL").write_bytes(LABEL.read_bytes())
    return path, ids


def test_streaming_lookup_across_chunks(tmp_path, monkeypatch):
    monkeypatch.setattr(cumindex, "CHUNK_ROWS", 7)  # many chunk boundaries in a small table
    path, ids = _synthetic_table(tmp_path, 250)
    layout = read_layout(label_beside(path))  # CUMINDEX.LBL beside it
    wanted = [ids[0], ids[6], ids[7], ids[249], "M1234567890LE"]
    found = find_rows(path, layout, wanted)
    assert sorted(found) == sorted(wanted[:4])
    assert all(found[i]["PRODUCT_ID"] == i for i in wanted[:4])
    # a CDR id (LC) and lower case find the EDR row
    assert index_product_id("m9000000006lc") == ids[6]
    assert set(find_rows(path, layout, ["m9000000006lc"])) == {"m9000000006lc"}


def test_sun_from_a_real_row_off_the_central_meridian():
    row = find_rows(TABLE, read_layout(LABEL), ["M101013931LE"])["M101013931LE"]
    true_north = sun_from_row(row)
    assert true_north.reference == "north" and true_north.source == "index"
    assert true_north.azimuth_deg == pytest.approx((181.14 - 354.26) % 360)  # 186.88
    assert true_north.elevation_deg == pytest.approx(90 - 90.01)
    # at longitude 55.26 in the south polar stereographic grid (central meridian 0), true north
    # points 55.26 deg clockwise of grid up: the grid azimuth turns by that much
    grid = sun_from_row(row, _lunar())
    assert grid.reference == "grid"
    assert grid.azimuth_deg == pytest.approx((186.88 + 55.26) % 360, abs=1e-6)


def _lunar():
    import pyproj
    from rasterio.crs import CRS

    return CRS.from_wkt(pyproj.CRS("IAU_2015:30135").to_wkt())


def _geotiff(path: Path, sun_tags: dict | None = None) -> Path:
    profile = dict(driver="GTiff", width=32, height=24, count=1, dtype="uint8", crs=_lunar(),
                   transform=Affine(1.0, 0, 5000.0, 0, -1.0, 2000.0))
    with open_raster(path, "w", **profile) as ds:
        ds.write(np.arange(32 * 24, dtype=np.uint8).reshape(1, 24, 32))
        if sun_tags:
            ds.update_tags(**sun_tags)
    return path


def test_sun_precedence_csv_then_index_then_label(tmp_path, caplog):
    tags = dict(INCIDENCE_ANGLE="85", SUB_SOLAR_AZIMUTH="0")  # label: grid azimuth 90, elevation 5
    a = _geotiff(tmp_path / "M101013931LE.tif", tags)  # in the index
    b = _geotiff(tmp_path / "M101014224RE.tif", tags)  # in the index, and in the CSV
    c = _geotiff(tmp_path / "M777LE.tif", tags)  # not in the index
    csv = tmp_path / "sun.csv"
    csv.write_text("file,azimuth_deg,elevation_deg\nM101014224RE.tif,12,3\n")
    frames = with_index_sun(open_frames([a, b, c], csv), TABLE, LABEL, _lunar())
    suns = {f.path.name: f.sun for f in frames}
    assert suns[a.name].source == "index" and suns[a.name].elevation_deg == pytest.approx(-0.01)
    assert (suns[b.name].source, suns[b.name].azimuth_deg) == ("sidecar", 12.0)
    assert (suns[c.name].source, suns[c.name].azimuth_deg) == ("label", 90.0)
    assert "M777LE is not in the index" in caplog.text


def test_bad_index_input(tmp_path):
    short = tmp_path / "CUMINDEX.TAB"
    short.write_bytes(TABLE.read_bytes()[:-10])
    with pytest.raises(InputError, match=r"CUMINDEX.TAB: .*not a whole number of 903-byte rows"):
        find_rows(short, read_layout(LABEL), ["M101013931LE"])
    lonely = tmp_path / "other" / "rows.tab"
    lonely.parent.mkdir()
    lonely.write_bytes(TABLE.read_bytes())
    with pytest.raises(ParameterError, match=r"rows.tab: no label beside it"):
        label_beside(lonely)
    cut = tmp_path / "cut.LBL"
    cut.write_bytes(LABEL.read_bytes()[:5000])
    with pytest.raises(LabelError, match=r"cut.LBL: truncated PDS3 label"):
        read_layout(cut)
    not_index = tmp_path / "edr.LBL"
    not_index.write_bytes((Path(__file__).parent / "fixtures" / "real-lroc" / "nacl.img").read_bytes()[:3650])
    with pytest.raises(LabelError, match=r"edr.LBL: no INDEX_TABLE"):
        read_layout(not_index)


def test_build_with_a_missing_index_is_one_line_and_writes_nothing(tmp_path):
    from typer.testing import CliRunner

    from nacmosaic.cli import app

    a = _geotiff(tmp_path / "a.tif")
    out = tmp_path / "m.tif"
    result = CliRunner().invoke(app, ["build", str(a), str(a), "-o", str(out), "--index", str(tmp_path / "no.TAB")])
    assert result.exit_code == 1
    assert result.output.strip().splitlines()[-1] == f"Error: --index {tmp_path / 'no.TAB'}: no such file"
    assert not out.exists() and not list(tmp_path.glob("m.*"))
