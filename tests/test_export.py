"""ONNX export of the tiny config: ONNX Runtime matches torch for the coarse and fine graphs, at
the traced size and another size, and the sidecar records checksums and the conventions."""

import json

import numpy as np
import onnxruntime as ort
import pytest
import torch

from nacbase.errors import OutputError
from nacmosaic.match.dual_softmax import CoarseFeatures, coarse_confidence_rows
from nacmosaic.match.manifest import read_model_manifest, sha256_file
from training.checkpoint import load_checkpoint, save_checkpoint
from training.export import export_onnx, output_paths
from training.model import build_model, coarse_matches


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """One export through the CLI (each export traces two graphs, the slow part of this module)."""
    from typer.testing import CliRunner

    from nacmosaic.cli import app

    torch.manual_seed(0)
    tmp = tmp_path_factory.mktemp("onnx")
    save_checkpoint(tmp / "tiny.pt", build_model("tiny"), step=7)
    out = tmp / "tiny.onnx"
    result = CliRunner().invoke(app, ["export", str(tmp / "tiny.pt"), "-o", str(out), "--height", "64",
                                      "--width", "96"])
    assert result.exit_code == 0, result.output
    model, _ = load_checkpoint(tmp / "tiny.pt")
    paths = output_paths(out)
    info = {"coarse": str(paths["coarse"]), "fine": str(paths["fine"])}
    return model, info, out


def _textured(h, w, seed):
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(1, 1, h // 4 + 2, w // 4 + 2, generator=g)
    big = torch.nn.functional.interpolate(base, scale_factor=4, mode="bilinear", align_corners=False)
    return big[..., :h, :w].contiguous(), big[..., 4:h + 4, 3:w + 3].contiguous()


@pytest.mark.parametrize("size", [(64, 96), (80, 120)])
def test_onnx_matches_torch(exported, size):
    model, info, out = exported
    h, w = size
    im0, im1 = _textured(h, w, seed=h)
    with torch.no_grad():
        conf, _, _ = model.forward_coarse(im0, im1)
        c0, c1, f0, f1 = model.forward_coarse_features(im0, im1)
        b, i, j, _ = coarse_matches(conf, h // 8, w // 8, 0.0, 0)
        expec = model.forward_fine(f0, f1, b, i, j)
    coarse = ort.InferenceSession(info["coarse"], providers=["CPUExecutionProvider"])
    fine = ort.InferenceSession(info["fine"], providers=["CPUExecutionProvider"])
    o_c0, o_c1, o_f0, o_f1 = coarse.run(None, {"image0": im0.numpy(), "image1": im1.numpy()})
    cells, ch = (h // 8) * (w // 8), model.config["coarse"]["d_model"]
    assert o_c0.shape == o_c1.shape == (1, cells, ch)
    np.testing.assert_allclose(o_c0, c0.numpy(), atol=1e-5)
    np.testing.assert_allclose(o_c1, c1.numpy(), atol=1e-5)
    # the app's numpy dual softmax on the ONNX features is the model's confidence matrix
    side = json.loads(output_paths(out)["sidecar"].read_text())
    o_conf = coarse_confidence_rows(CoarseFeatures(o_c0[0], o_c1[0], side["coarse_temperature"]), chunk=7)
    np.testing.assert_allclose(o_conf, conf[0].numpy(), atol=1e-5)
    np.testing.assert_allclose(o_f0, f0.numpy(), atol=1e-4)
    assert b.numel() >= 2
    (o_exp,) = fine.run(None, {"feat_f0": o_f0, "feat_f1": o_f1, "b_ids": b.numpy(), "i_ids": i.numpy(),
                               "j_ids": j.numpy()})
    np.testing.assert_allclose(o_exp, expec.numpy(), atol=1e-4)


def test_sidecar_records_checksums_and_conventions(exported, tmp_path):
    model, info, out = exported
    paths = output_paths(out)
    side = json.loads(paths["sidecar"].read_text())
    assert side["coarse"]["sha256"] == sha256_file(paths["coarse"])
    assert side["fine"]["sha256"] == sha256_file(paths["fine"])
    assert (side["coarse_stride"], side["fine_stride"], side["fine_window"]) == (8, 2, 5)
    assert side["version"] == 2 and side["coarse_output"] == "features"
    assert side["coarse"]["outputs"] == ["feat_c0", "feat_c1", "feat_f0", "feat_f1"]
    assert side["coarse_temperature"] == pytest.approx(model.config["match"]["temperature"])
    assert side["config"] == model.config and side["config_name"] == "tiny"
    assert max(side["parity_max_abs_diff"].values()) < 1e-4
    manifest = read_model_manifest(paths["sidecar"])     # the app's reader understands it
    manifest.verify()
    assert manifest.threshold == pytest.approx(model.config["match"]["thr"])
    with pytest.raises(OutputError):
        export_onnx(model, out, height=64, width=96)      # refuses before any tracing


def test_cli_export_errors(exported, tmp_path):
    from typer.testing import CliRunner

    from nacmosaic.cli import app

    _, _, out = exported
    side = json.loads(output_paths(out)["sidecar"].read_text())
    assert side["source"] == {"checkpoint": "tiny.pt", "step": 7}
    (tmp_path / "bad.pt").write_bytes(b"\x00" * 10)
    bad = CliRunner().invoke(app, ["export", str(tmp_path / "bad.pt"), "-o", str(tmp_path / "bad.onnx")])
    assert bad.exit_code == 1 and "bad.pt" in bad.output and "Traceback" not in bad.output
    odd = CliRunner().invoke(app, ["export", str(tmp_path / "bad.pt"), "-o", str(tmp_path / "x"), "--height", "60"])
    assert odd.exit_code == 1 and "--height" in odd.output


@pytest.mark.parametrize("d_model,fix", [(256, False), (128, True)])
def test_position_encoding_equals_kornia(d_model, fix):
    from kornia.feature.loftr.utils.position_encoding import PositionEncodingSine

    from training.transformer import SinePositionEncoding

    x = torch.randn(1, d_model, 7, 11)
    assert torch.equal(SinePositionEncoding(d_model, fix)(x), PositionEncodingSine(d_model, temp_bug_fix=fix)(x))


def test_graphs_hold_only_the_weights(exported):
    model, info, _ = exported
    weight_bytes = 4 * sum(p.numel() for p in model.parameters())
    from pathlib import Path

    total = Path(info["coarse"]).stat().st_size + Path(info["fine"]).stat().st_size
    assert total < 2 * weight_bytes + 200_000
