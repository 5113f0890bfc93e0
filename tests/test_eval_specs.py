"""``nacmosaic eval`` matcher specs: the ``+2way``, ``+sharp``, ``+dense`` and ``+coherent`` suffixes
build the matcher they name and key their own results."""

from __future__ import annotations


import numpy as np
import pytest

pytest.importorskip("torch")

from nacbase.errors import InputError  # noqa: E402
from training.evaluation.config import EvalConfig  # noqa: E402
from training.evaluation.run import evaluate  # noqa: E402
from training.evaluation.specs import make_matcher  # noqa: E402


def test_two_way_spec_refines_the_same_coarse_matches_both_ways(tiny_dataset, tmp_path):
    from dataclasses import replace

    import torch

    from training.checkpoint import save_checkpoint
    from training.model import build_model

    torch.manual_seed(0)
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, build_model("tiny").eval())
    cfg = EvalConfig(sweep=())
    one, _ = make_matcher(f"ckpt:{ckpt}", cfg)
    two, note = make_matcher(f"ckpt:{ckpt}+2way", cfg)
    assert not one.options.two_way_fine and two.options.two_way_fine and "two-way" in note
    report = evaluate([tiny_dataset], [f"ckpt:{ckpt}", f"ckpt:{ckpt}+2way"], tmp_path / "r", cfg)
    assert {p.matcher for p in report["pairs"]} == {"ckpt:tiny", "ckpt:tiny+2way"}
    from synth.dataset import load_dataset

    sample = load_dataset(tiny_dataset)[0]
    # random weights: keep every mutual nearest neighbour
    one, two = (m.with_options(replace(m.options, threshold=0.0)) for m in (one, two))
    a, b = one.match(sample.image0, sample.image1), two.match(sample.image0, sample.image1)
    # same coarse matches (image0 points), different image1 points
    assert len(a) > 3 and np.array_equal(a.points0, b.points0) and not np.allclose(a.points1, b.points1)
    with pytest.raises(InputError, match="applies to LoFTR"):
        make_matcher("sift+2way", cfg)


def test_sharp_spec_drops_the_matches_with_a_flat_fine_heat_map(tiny_dataset, tmp_path):
    from dataclasses import replace

    import torch

    from nacmosaic.match.loftr_prepare import prepare_pair
    from nacmosaic.match.options import DEFAULT_MAX_FINE_STD
    from training.checkpoint import save_checkpoint
    from training.evaluation.specs import matcher_fingerprint
    from training.model import build_model
    from synth.dataset import load_dataset

    torch.manual_seed(0)
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, build_model("tiny").eval())
    plain, _ = make_matcher(f"ckpt:{ckpt}+2way")
    sharp, note = make_matcher(f"ckpt:{ckpt}+sharp+2way")
    assert plain.options.max_fine_std is None and sharp.options.max_fine_std == DEFAULT_MAX_FINE_STD
    assert sharp.options.two_way_fine
    assert f"fine std <= {DEFAULT_MAX_FINE_STD}" in note
    sample = load_dataset(tiny_dataset)[0]
    plain, sharp = (m.with_options(replace(m.options, threshold=0.0)) for m in (plain, sharp))
    # a limit at the median std of the coarse matches keeps about half of them
    a = plain.match(sample.image0, sample.image1)
    pair = prepare_pair(sample.image0, sample.image1)
    coarse, state = plain._run_coarse(pair.tensor0, pair.tensor1)
    _, std = plain.fine_refine(state, *plain.coarse_matches(pair, coarse)[:2])
    sharp = sharp.with_options(replace(sharp.options, max_fine_std=float(np.median(std))))
    b = sharp.match(sample.image0, sample.image1)
    assert 0 < len(b) < len(a) and b.info["fine_std_dropped"] == len(a) - len(b)
    assert {tuple(p) for p in b.points0} <= {tuple(p) for p in a.points0}
    # the results journal keys each suffix's settings
    prints = {matcher_fingerprint(f"ckpt:{ckpt}{s}") for s in ("", "+2way", "+sharp", "+2way+sharp")}
    assert len(prints) == 4
    with pytest.raises(InputError, match=r"\+sharp applies to LoFTR"):
        make_matcher("sift+sharp+coherent")


def test_coherent_suffix_wraps_any_matcher_and_keys_its_own_results():
    from nacmosaic.match.coherence import CoherentMatcher
    from training.evaluation.specs import matcher_fingerprint, matcher_label, split_spec

    both = frozenset({"+2way", "+coherent"})
    assert split_spec("loftr+coherent+2way") == ("loftr", both) == split_spec("loftr+2way+coherent")
    assert matcher_label("onnx:models/v7.json+coherent+2way") == "onnx:v7+2way+coherent"
    assert matcher_label("loftr+coherent+sharp+2way") == "loftr+2way+sharp+coherent"
    matcher, note = make_matcher("sift+coherent")
    assert isinstance(matcher, CoherentMatcher) and note.endswith("motion-coherence filter")
    assert matcher_fingerprint("sift+coherent") != matcher_fingerprint("sift")
    with pytest.raises(InputError, match="applies to LoFTR"):
        make_matcher("sift+2way+coherent")


def test_dense_spec_shifts_the_grid_and_scales_the_coherence_filter(tiny_dataset, tmp_path):
    from dataclasses import replace

    import torch

    from nacmosaic.match.coherence import CoherenceConfig
    from nacmosaic.match.options import DEFAULT_MAX_FINE_STD, DENSE_GRID_SHIFTS, DENSE_MAX_FINE_STD
    from training.checkpoint import save_checkpoint
    from synth.dataset import load_dataset
    from training.evaluation.specs import matcher_fingerprint, matcher_label
    from training.model import build_model

    torch.manual_seed(0)
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, build_model("tiny").eval())
    dense, note = make_matcher(f"ckpt:{ckpt}+coherent+dense")
    assert dense.inner.grid_shifts == DENSE_GRID_SHIFTS == 4 and "4 half-cell shifts" in note
    assert dense.config == CoherenceConfig().for_density(4)
    assert make_matcher(f"ckpt:{ckpt}+coherent")[0].config == CoherenceConfig()
    # +sharp takes the limit chosen for the grid it runs on
    assert make_matcher(f"ckpt:{ckpt}+dense+sharp")[0].options.max_fine_std == DENSE_MAX_FINE_STD
    assert make_matcher(f"ckpt:{ckpt}+sharp")[0].options.max_fine_std == DEFAULT_MAX_FINE_STD != DENSE_MAX_FINE_STD
    assert matcher_label(f"ckpt:{ckpt}+coherent+2way+dense") == "ckpt:tiny+dense+2way+coherent"
    # the torch matcher pools the shifted grids too: image0 points at all four phases of the 8 px grid
    sample = load_dataset(tiny_dataset)[0]
    raw = make_matcher(f"ckpt:{ckpt}+dense")[0]
    raw = raw.with_options(replace(raw.options, threshold=0.0))
    m = raw.match(sample.image0, sample.image1)
    assert {tuple(p) for p in np.unique(m.points0 % 8, axis=0)} == {(0, 0), (4, 0), (0, 4), (4, 4)}
    prints = {matcher_fingerprint(f"ckpt:{ckpt}{s}") for s in ("+coherent", "+dense+coherent", "+dense",
                                                               "+sharp", "+dense+sharp")}
    assert len(prints) == 5
    with pytest.raises(InputError, match=r"\+dense applies to LoFTR"):
        make_matcher("sift+dense")
