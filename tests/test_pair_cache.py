"""The pair cache in ``<out>.work/pairs/`` knows which model made each result (issue 23): a
rebuild after the model file is replaced registers the pairs again; an unchanged rebuild reuses
them (``tests/test_build.py::test_rebuild_reuses_cached_pairs``)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from nacmosaic.cli import app
from nacmosaic.match.manifest import MODELS_DIR, sha256_file
from synth.nac_samples import NacSampleConfig, render_nac_samples

#: six small frames (the renderer's fixed count) 10 deg of sun apart; two are built
SCENE = NacSampleConfig(frame_width=160, frame_height=240, overlap_x=0.5, seed=3,
                        suns=((0.0, 5.0), (10.0, 6.0), (20.0, 5.5), (50.0, 6.0), (40.0, 5.0), (30.0, 4.5)))
runner = CliRunner()


def _varint(n: int) -> bytes:
    out = b""
    while True:
        low, n = n & 0x7F, n >> 7
        if not n:
            return out + bytes([low])
        out += bytes([low | 0x80])


def _upgrade_fine_graph(model: Path) -> None:
    """Make the copied model's fine graph a different file that ONNX Runtime still loads (an
    unknown protobuf field appended: parsers skip it), and record its new sha256 in the
    manifest, as shipping new weights would."""
    graph = model / "loftr.fine.onnx"
    field_1000_bytes = _varint((1000 << 3) | 2)  # field number 1000, length-delimited
    graph.write_bytes(graph.read_bytes() + field_1000_bytes + _varint(2) + b"v2")
    manifest = json.loads((model / "loftr.json").read_text())
    manifest["fine"]["sha256"] = sha256_file(graph)
    (model / "loftr.json").write_text(json.dumps(manifest, indent=2))


def _pair_files(out: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in (out.with_name(out.name + ".work") / "pairs").glob("*.npz")}


def test_replaced_model_file_registers_the_pairs_again(tmp_path):
    if not (MODELS_DIR / "loftr.json").is_file():
        pytest.skip("no bundled learned model installed")
    render_nac_samples(tmp_path / "frames", tmp_path / "truth.json", SCENE)
    frames = [str(tmp_path / "frames" / n) for n in ("nac_A.tif", "nac_B.tif")]
    model = tmp_path / "model"
    model.mkdir()
    for path in MODELS_DIR.glob("loftr.*"):  # the manifest and every graph it names
        shutil.copy(path, model / path.name)
    out = tmp_path / "m.tif"
    args = ["build", *frames, "-o", str(out), "--matcher", f"onnx:{model / 'loftr.json'}", "--overwrite"]

    assert runner.invoke(app, args).exit_code == 0
    first = _pair_files(out)
    assert len(first) == 1
    assert runner.invoke(app, args).exit_code == 0
    assert _pair_files(out) == first  # same model: read back, not registered again

    _upgrade_fine_graph(model)
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    again = _pair_files(out)
    assert len(again) == 2 and set(first) < set(again)  # a new key: registered with the new model
    assert {k: again[k] for k in first} == first


def test_cache_key_follows_the_model_checksum():
    from nacmosaic.frames import open_frames
    from nacmosaic.grid import mosaic_grid
    from nacmosaic.matcher_spec import MatcherSpec
    from nacmosaic.overlap import footprint, overlap_pairs
    from nacmosaic.pair_cache import PairCache
    from nacmosaic.register import RegistrationConfig

    samples = Path(__file__).resolve().parents[1] / "samples" / "frames"
    fa, fb = open_frames([samples / "nac_A.tif", samples / "nac_B.tif"])
    grid = mosaic_grid([fa, fb], margin_m=110)
    (pair,) = overlap_pairs([footprint(fa, grid), footprint(fb, grid)], margin_px=100 / grid.res)

    def key(spec, config=RegistrationConfig()):
        return PairCache.key(fa, fb, pair.window, grid, spec, config)

    old, new = MatcherSpec("loftr", ("a" * 64, "b" * 64)), MatcherSpec("loftr", ("a" * 64, "c" * 64))
    assert key(old) == key(MatcherSpec("loftr", ("a" * 64, "b" * 64)))
    assert key(old) != key(new)
    assert key(old) != key(old, RegistrationConfig(min_inliers=40))
