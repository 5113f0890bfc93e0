"""Rebuilding a torch model from exported ONNX graphs: every weight comes back, folded BatchNorms
are re-split so that eval mode is unchanged and training mode on the calibration images agrees
with it, and ``train-synth --init model.json`` fine-tunes an exported model."""

import copy
import json

import pytest
import torch
from typer.testing import CliRunner

from nacbase.errors import ModelError
from training.export import export_onnx, output_paths
from training.model import build_model
from training.onnx_import import BUNDLED, is_onnx_init, model_from_onnx


def _textured(n, h, w, seed):
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(n, 1, h // 4 + 1, w // 4 + 1, generator=g)
    return torch.nn.functional.interpolate(base, scale_factor=4, mode="bilinear")[..., :h, :w].contiguous()


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A tiny model whose BatchNorms hold non-trivial statistics and affine terms (so folding them
    changes the convolutions), exported to ONNX."""
    torch.manual_seed(3)
    model = build_model("tiny")
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.3, 0.3)
    model.eval()
    out = tmp_path_factory.mktemp("import") / "tiny.onnx"
    export_onnx(model, out, height=64, width=96)
    return model, output_paths(out)["sidecar"]


def _folded_pairs(model):
    """conv -> BatchNorm pairs the exporter folds in the lite backbone (conv, then BN on its output);
    ``smooth2.0`` follows an addition and stays a BatchNorm node."""
    names = [n for n, _ in model.named_modules()]
    pairs = {"backbone.stem.0": "backbone.stem.1", "backbone.smooth4.0": "backbone.smooth4.1"}
    for n in names:
        for k in ("1", "2"):
            if n.endswith(f".bn{k}"):
                pairs[n[:-3] + f"conv{k}"] = n
        if n.endswith("downsample.1"):
            pairs[n[:-1] + "0"] = n
    return pairs


def test_rebuilt_model_reproduces_the_original(exported):
    original, manifest = exported
    rebuilt = model_from_onnx(manifest, _textured(6, 64, 64, seed=1))
    assert rebuilt.config == original.config and not rebuilt.training
    a, b = original.state_dict(), rebuilt.state_dict()
    assert a.keys() == b.keys()
    pairs = _folded_pairs(original)
    assert len(pairs) == 14
    norms = {*pairs.values(), "backbone.smooth2.0"}  # every BatchNorm is re-centred on the calibration
    resplit = {f"{c}.weight" for c in pairs} | {k for k in a if k.rsplit(".", 1)[0] in norms}
    for key in a.keys() - resplit:
        # every weight the graphs hold unchanged comes back bit for bit
        assert torch.equal(a[key], b[key]), key
    for conv, bn in pairs.items():
        # a folded conv holds W gamma / sigma
        scale = a[f"{bn}.weight"] / torch.sqrt(a[f"{bn}.running_var"] + 1e-5)
        assert torch.allclose(b[f"{conv}.weight"], a[f"{conv}.weight"] * scale[:, None, None, None], atol=1e-6)
    im0, im1 = _textured(1, 64, 96, seed=5), _textured(1, 64, 96, seed=6)
    with torch.no_grad():
        for x, y in zip(original.forward_coarse_features(im0, im1), rebuilt.forward_coarse_features(im0, im1)):
            assert torch.allclose(x, y, atol=1e-4, rtol=1e-5)


def test_training_mode_on_the_calibration_images_equals_eval_mode(exported):
    """The re-split BatchNorms carry the calibration images' statistics: normalising that batch with
    its own statistics (training mode) gives the eval-mode network. Plain identity BatchNorms would
    renormalise every layer and start fine-tuning from a different network."""
    _, manifest = exported
    calib = _textured(6, 64, 64, seed=2)
    rebuilt = model_from_onnx(manifest, calib)
    with torch.no_grad():
        eval_out = rebuilt.backbone(calib)
        trainer = copy.deepcopy(rebuilt).train()
        train_out = trainer.backbone(calib)
    for e, t in zip(eval_out, train_out):
        assert torch.allclose(e, t, atol=1e-4, rtol=1e-4)
    bn = rebuilt.backbone.stem[1]
    assert float(bn.running_var.min()) > 0 and not torch.allclose(bn.running_var, torch.ones_like(bn.running_var))


def test_bad_exports_give_model_errors(exported, tmp_path):
    _, manifest = exported
    calib = _textured(2, 64, 64, seed=1)
    data = json.loads(manifest.read_text())
    data["config"]["coarse"]["d_model"] = 48
    data["config"]["lite"]["dims"] = [8, 16, 48]
    for key in ("coarse", "fine"):
        data[key]["file"] = str(manifest.parent / data[key]["file"])
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps(data))
    with pytest.raises(ModelError, match="does not fit"):
        model_from_onnx(wrong, calib)
    with pytest.raises(ModelError, match="not found"):
        model_from_onnx(tmp_path / "missing.json", calib)


def test_init_values_that_name_exports():
    assert is_onnx_init(BUNDLED) and is_onnx_init("model.json") and is_onnx_init("m.coarse.onnx")
    assert not is_onnx_init("runs/x/last.pt") and not is_onnx_init(None)


def test_train_synth_fine_tunes_an_exported_model(exported, tmp_path):
    from nacmosaic.cli import app
    from training.checkpoint import load_checkpoint

    _, manifest = exported
    out = tmp_path / "ft"
    args = ["train-synth", "--out", str(out), "--config", "tiny", "--init", str(manifest), "--steps", "2",
            "--batch", "2", "--crop", "64", "--dem-size", "160", "--train-seeds", "1", "--val-seed", "2",
            "--val-pairs", "1", "--val-crop", "64", "--val-every", "2", "--threads", "1"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    model, ck = load_checkpoint(out / "last.pt")
    assert ck["step"] == 2 and model.config_name == "tiny"
    lite = CliRunner().invoke(app, [*args[:2], str(tmp_path / "ft2"), "--config", "lite", *args[5:]])
    assert lite.exit_code == 1 and "does not match" in lite.output
