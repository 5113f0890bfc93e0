"""``nacmosaic inspect``: one line (or JSON record) per file on the real fixtures and written
products, with the index, the sun CSV, refusals and mixed summing modes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from nacmosaic.cli import app
from nacmosaic.inspection import REFUSE, USE, WARN, inspect_files
from test_products import write_cdr

FIX = Path(__file__).parent / "fixtures"
REAL = FIX / "real-lroc"
LABEL = FIX / "lroc-index" / "CUMINDEX_0066C.LBL"
TABLE = FIX / "lroc-index" / "CUMINDEX_head200.TAB"


def _index_with(tmp_path: Path, product_id: str) -> Path:
    """The real rows plus one synthetic row for ``product_id``: a copy of the real row of
    M101013931LE (52224 x 2532 lines x samples, south pole) with only PRODUCT_ID rewritten."""
    data = TABLE.read_bytes()
    row = bytearray(data[903:2 * 903])
    assert row[122:135] == b" M101013931LE"
    row[122:135] = f"{product_id:>13}".encode()
    path = tmp_path / "CUMINDEX.TAB"
    path.write_bytes(data + bytes(row))
    (tmp_path / "CUMINDEX.LBL").write_bytes(LABEL.read_bytes())
    return path


def test_inspect_real_products_with_an_index(tmp_path):
    index = _index_with(tmp_path, "M114145549LE")
    edr, cube, wac = REAL / "nacl.img", REAL / "M143947267L.cal.echo.crop.cub", \
        REAL / "WAC_GLD100_V1.0_GLOBAL_with_LOLA_30M_POLE.10km_cropped.cub"
    by_name = {Path(r.file).name: r for r in inspect_files([edr, cube, wac], index=index)}
    e = by_name["nacl.img"]
    assert (e.product_id, e.kind, e.units, e.lines, e.samples, e.summing) == ("M114145549LE", "EDR", "DN", 10, 5064, 1)
    # the fixture is cut to 10 lines: the row's corners do not describe it, so build refuses it
    assert (e.in_index, e.placement, e.sun_source, e.action) == (True, "none", "index", REFUSE)
    # the row's SUB_SOLAR_AZIMUTH 181.14 - NORTH_AZIMUTH 354.26, turned into the WAC cube's grid
    # (the first CRS of the inputs: equirectangular, where true north is grid up)
    assert e.sun_azimuth_deg == 186.88 and e.sun_elevation_deg == -0.01
    assert "index row M114145549LE says 52224 x 2532 (lines x samples) but the file holds 10 x 5064" in e.notes[0]
    c = by_name[cube.name]
    assert (c.kind, c.units, c.placement, c.in_index, c.sun_azimuth_deg) == ("ISIS level 1", "I/F", "none", False, None)
    assert c.action == REFUSE and "not in the index: build --index leaves it out" in c.notes[0]
    w = by_name[wac.name]
    assert (w.kind, w.placement, w.action) == ("ISIS level 2", "CRS", WARN)
    assert any("not an LROC NAC product" in n for n in w.notes)


def test_inspect_refuses_bad_files_one_line_each(tmp_path):
    cut = tmp_path / "cut.img"
    cut.write_bytes((REAL / "nacl.img").read_bytes()[:1200])
    text = tmp_path / "notes.tif"
    text.write_text("not a raster")
    result = CliRunner().invoke(app, ["inspect", str(cut), str(text), str(REAL / "nacr.img")])
    assert result.exit_code == 0, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 3
    assert lines[0].startswith("cut.img: refuse: ") and "truncated PDS3 label" in lines[0]
    assert lines[1].startswith("notes.tif: refuse: ") and "not a raster" in lines[1]
    assert lines[2].startswith("nacr.img: M114145549RE | EDR | 10 x 5064 | DN | placement none | sun unknown")
    assert not [p for p in tmp_path.iterdir() if p not in (cut, text)]  # nothing written


def test_inspect_json_sun_csv_and_mixed_summing(tmp_path):
    stored = (np.arange(24 * 32).reshape(24, 32) % 500 + 100).astype(np.int16)
    a = write_cdr(tmp_path / "M102128467LC.IMG", stored)
    b = write_cdr(tmp_path / "M102128468LC.IMG", stored)
    b.write_bytes(b.read_bytes().replace(b"CROSSTRACK_SUMMING = 1", b"CROSSTRACK_SUMMING = 2"))
    csv = tmp_path / "sun.csv"
    csv.write_text(f"file,azimuth_deg,elevation_deg\n{a.name},33,4\n")
    result = CliRunner().invoke(app, ["inspect", str(a), str(b), "--sun", str(csv), "--json"])
    assert result.exit_code == 0, result.output
    records = json.loads(result.output)
    assert [r["kind"] for r in records] == ["CDR", "CDR"] and records[0]["units"] == "I/F"
    assert (records[0]["sun_azimuth_deg"], records[0]["sun_source"]) == (33.0, "sidecar")
    assert [r["summing"] for r in records] == [1, 2]
    assert all(r["action"] == WARN and any("mixed summing modes" in n for n in r["notes"]) for r in records)


def test_inspect_plain_georeferenced_frame_is_used(tmp_path):
    from test_index import _geotiff

    tif = _geotiff(tmp_path / "f.tif", dict(INCIDENCE_ANGLE="85", SUB_SOLAR_AZIMUTH="270"))
    (rec,) = inspect_files([tif])
    assert (rec.kind, rec.placement, rec.sun_azimuth_deg, rec.sun_source, rec.action) == ("GeoTIFF", "CRS", 0.0, "label", USE)
    assert REFUSE != rec.action


def test_inspect_bad_index_is_one_line_error(tmp_path):
    result = CliRunner().invoke(app, ["inspect", str(REAL / "nacl.img"), "--index", str(tmp_path / "none.TAB")])
    assert result.exit_code == 1
    assert result.output.strip().splitlines()[-1].startswith("Error: --index ")
