"""Parity of the ONNX LoFTR matcher with the torch model it was exported from: the exported tiny
model through ONNX Runtime and the numpy glue gives the torch model's own selection, confidences,
points and two-way refinement on a sample pair (random weights: a test of the glue, not of
learning)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest

from nacmosaic.match.coarse_selection import select_coarse_matches
from nacmosaic.match.loftr_onnx import LoftrOnnxMatcher
from nacmosaic.match.loftr_prepare import PreparedPair, prepare_pair
from nacmosaic.match.options import LoftrOptions
from test_match import shifted_pair

torch = pytest.importorskip("torch")


@dataclass
class TinyParity:
    """The tiny torch model, its ONNX export and a prepared sample pair."""

    model: object
    sidecar: object
    im0: np.ndarray
    im1: np.ndarray
    pair: PreparedPair
    t0: object
    t1: object
    onnx_matcher: LoftrOnnxMatcher
    border: int


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> TinyParity:
    from training.export import export_onnx
    from training.model import build_model

    tmp_path = tmp_path_factory.mktemp("tiny")
    torch.manual_seed(0)
    model = build_model("tiny").eval()
    info = export_onnx(model, tmp_path / "tiny.onnx", height=96, width=128)
    im0, im1 = shifted_pair(96, 128)
    pair = prepare_pair(im0, im1)
    t0, t1 = torch.from_numpy(pair.tensor0), torch.from_numpy(pair.tensor1)
    # one-way fine refinement (the default), as the model's forward(); two-way is checked at the end
    onnx_matcher = LoftrOnnxMatcher(info["sidecar"], LoftrOptions(threshold=0.0, two_way_fine=False))
    border = model.config["match"]["border_rm"]

    return TinyParity(model, info["sidecar"], im0, im1, pair, t0, t1, onnx_matcher, border)


def test_numpy_selection_is_the_models_selection(tiny):
    """The numpy coarse selection picks the torch model's matches on the same confidence matrix."""
    from training.model import coarse_matches

    model, t0, t1, border = tiny.model, tiny.t0, tiny.t1, tiny.border
    with torch.no_grad():
        conf, _, _ = model.forward_coarse(t0, t1)
    _, i_ref, j_ref, c_ref = coarse_matches(conf, 12, 16, 0.0, border)
    i, j, c = select_coarse_matches(conf[0].numpy(), (12, 16), (12, 16), 0.0, border)
    assert len(i) > 5 and i.tolist() == i_ref.tolist() and j.tolist() == j_ref.tolist()
    assert np.array_equal(c, c_ref.numpy())


def test_onnx_runtime_computes_the_models_confidences(tiny):
    model, pair, t0, t1, onnx_matcher = tiny.model, tiny.pair, tiny.t0, tiny.t1, tiny.onnx_matcher
    with torch.no_grad():
        conf, _, _ = model.forward_coarse(t0, t1)
    onnx_conf = onnx_matcher.coarse_confidence(pair)
    assert np.abs(onnx_conf - conf[0].numpy()).max() < 1e-5
    assert np.abs(onnx_matcher.coarse_confidence(pair, 37) - conf[0, 37].numpy()).max() < 1e-5



def test_end_to_end_points_equal_the_models_forward(tiny, tmp_path):
    """The same points as torch forward(), up to near-ties of random weights; the torch matcher
    (``ckpt:PATH`` in eval) shares the glue and agrees too."""
    from training.checkpoint import save_checkpoint
    from training.evaluation.torch_matcher import TorchLoftrMatcher

    model, im0, im1, t0, t1 = tiny.model, tiny.im0, tiny.im1, tiny.t0, tiny.t1
    onnx_matcher = tiny.onnx_matcher
    got = onnx_matcher.match(im0, im1)
    with torch.no_grad():
        ref = model(t0, t1, threshold=0.0)
    ref0, ref1 = ref["points0"].numpy(), ref["points1"].numpy()
    key = {tuple(p): k for k, p in enumerate(ref0)}
    common = [(k, key[tuple(p)]) for k, p in enumerate(got.points0) if tuple(p) in key]
    assert len(common) >= max(len(got), len(ref0)) - 2 and len(common) > 5
    a, b = np.array(common).T
    assert np.allclose(got.points1[a], ref1[b], atol=1e-3)
    assert np.allclose(got.confidence[a], ref["confidence"].numpy()[b], atol=1e-5)
    # the torch matcher (ckpt:PATH in eval) shares the glue and agrees too
    save_checkpoint(tmp_path / "tiny.pt", model)
    torch_matcher = TorchLoftrMatcher.from_checkpoint(tmp_path / "tiny.pt", LoftrOptions(threshold=0.0))
    again = torch_matcher.match(im0, im1)
    assert abs(len(again) - len(got)) <= 2



def test_two_way_refinement_and_the_fine_std_limit(tiny):
    """Two-way: the offset is the inverse-variance mean of e01 and -e10 (e10: the torch fine stage
    with the images' roles exchanged), and image1's point sits 4 px * offset from its cell;
    ``max_fine_std`` drops exactly the matches whose larger std of the two ways exceeds it."""
    model, im0, im1, pair, t0, t1 = tiny.model, tiny.im0, tiny.im1, tiny.pair, tiny.t0, tiny.t1
    info_sidecar = tiny.sidecar
    # 4. two-way refinement (two_way_fine): the offset is the inverse-variance mean of e01 and
    # -e10, e10 the torch fine stage with the images' roles exchanged, and image1's point sits
    # 4 px * offset from its cell
    both = LoftrOnnxMatcher(info_sidecar, LoftrOptions(threshold=0.0, two_way_fine=True))
    coarse, state = both._run_coarse(pair.tensor0, pair.tensor1)
    ii, jj, _ = both.coarse_matches(pair, coarse)
    offsets, std = both.fine_refine(state, ii, jj)
    with torch.no_grad():
        _, _, f0, f1 = model.forward_coarse_features(t0, t1)
        zeros = torch.zeros(len(ii), dtype=torch.int64)
        r01 = model.forward_fine(f0, f1, zeros, torch.from_numpy(ii), torch.from_numpy(jj)).numpy()
        r10 = model.forward_fine(f1, f0, zeros, torch.from_numpy(jj), torch.from_numpy(ii)).numpy()
    e01, e10 = r01[:, :2], r10[:, :2]
    w01, w10 = 1 / r01[:, 2:] ** 2, 1 / r10[:, 2:] ** 2
    assert len(ii) > 5 and np.abs(e10).max() > 0.05 and np.abs(w01 - w10).max() > 0.01
    assert np.allclose(offsets, (w01 * e01 - w10 * e10) / (w01 + w10), atol=1e-4)
    assert not np.allclose(offsets, (e01 - e10) / 2, atol=1e-4)
    two_way = both.match(im0, im1)
    expected = {(8 * (i % 16), 8 * (i // 16)): (8 * (j % 16), 8 * (j // 16)) + 4.0 * o
                for i, j, o in zip(ii, jj, offsets)}
    assert len(two_way) >= len(ii) - 2
    assert all(np.allclose(q, expected[tuple(p)], atol=1e-3) for p, q in zip(two_way.points0, two_way.points1))

    # 5. max_fine_std drops exactly the matches whose larger std of the two ways exceeds it
    assert np.allclose(std, np.maximum(r01[:, 2], r10[:, 2]), atol=1e-4)
    limit = float(np.median(std))
    sharp = both.with_options(replace(both.options, max_fine_std=limit)).match(im0, im1)
    kept = {tuple(p) for p in sharp.points0}
    std_at = {(8 * (i % 16), 8 * (i // 16)): v for i, v in zip(ii, std)}
    wanted = {tuple(p) for p in two_way.points0 if std_at[tuple(p)] <= limit}
    assert kept == wanted and 0 < len(kept) < len(two_way)
    assert sharp.info["fine_std_dropped"] == len(two_way) - len(sharp)
