"""LoFTR losses on hand-made tensors with values worked out by hand."""

import math

import pytest
import torch

from nacbase.errors import InputError
from training.losses import LossConfig, coarse_focal_loss, fine_l2_std_loss, loftr_loss


def _focal_pos(c, alpha=0.25, gamma=2.0):
    return -alpha * (1 - c) ** gamma * math.log(c)


def _focal_neg(c, alpha=0.25, gamma=2.0):
    return -alpha * c ** gamma * math.log(1 - c)


def test_focal_loss_known_value():
    conf = torch.tensor([[[0.9, 0.1], [0.2, 0.5]]])
    gt = torch.tensor([[[True, False], [False, False]]])
    # one positive (0.9), three negatives (0.1, 0.2, 0.5): mean of each group, summed
    expected = _focal_pos(0.9) + (_focal_neg(0.1) + _focal_neg(0.2) + _focal_neg(0.5)) / 3
    assert expected == pytest.approx(0.0155357, rel=1e-4)
    got = coarse_focal_loss(conf, gt)
    assert float(got) == pytest.approx(expected, rel=1e-5)


def test_focal_loss_weights_and_mask():
    conf = torch.tensor([[[0.9, 0.1], [0.2, 0.5]]])
    gt = torch.tensor([[[True, False], [False, False]]])
    got = coarse_focal_loss(conf, gt, pos_weight=2.0, neg_weight=0.5)
    expected = 2.0 * _focal_pos(0.9) + 0.5 * (_focal_neg(0.1) + _focal_neg(0.2) + _focal_neg(0.5)) / 3
    assert float(got) == pytest.approx(expected, rel=1e-5)
    # masking out the 0.5 entry leaves two negatives
    weight = torch.tensor([[[1.0, 1.0], [1.0, 0.0]]])
    got = coarse_focal_loss(conf, gt, weight=weight)
    assert float(got) == pytest.approx(_focal_pos(0.9) + (_focal_neg(0.1) + _focal_neg(0.2)) / 2, rel=1e-5)


def test_focal_loss_prefers_the_right_answer_and_handles_no_positive():
    gt = torch.eye(3, dtype=torch.bool)[None]
    good = torch.eye(3)[None] * 0.98 + 0.005
    bad = torch.full((1, 3, 3), 1 / 3)
    assert float(coarse_focal_loss(good, gt)) < 0.01 < float(coarse_focal_loss(bad, gt))
    none = torch.zeros(1, 3, 3, dtype=torch.bool)
    conf = torch.full((1, 3, 3), 0.3)
    assert float(coarse_focal_loss(conf, none)) == pytest.approx(_focal_neg(0.3), rel=1e-5)


def test_focal_loss_shape_mismatch():
    with pytest.raises(InputError):
        coarse_focal_loss(torch.zeros(1, 2, 2), torch.zeros(1, 2, 3, dtype=torch.bool))


def test_fine_loss_known_value_and_stopped_std_gradient():
    expec = torch.tensor([[0.1, 0.2, 0.5], [0.0, 0.0, 0.25], [0.0, 0.0, 1.0]], requires_grad=True)
    target = torch.tensor([[0.0, 0.0], [0.5, 0.5], [1.5, 0.0]])   # the third leaves the window
    # inverse std 2 and 4, mean 3 -> weights 2/3 and 4/3; squared errors 0.05 and 0.5
    loss = fine_l2_std_loss(expec, target)
    assert loss.item() == pytest.approx((0.05 * 2 / 3 + 0.5 * 4 / 3) / 2, rel=1e-5)
    loss.backward()
    assert torch.all(expec.grad[:, 2] == 0)          # the weight does not train the std
    assert torch.all(expec.grad[2] == 0)             # the out-of-window match is ignored
    assert expec.grad[1, 0] < 0                      # pulled towards the target 0.5


def test_fine_loss_no_valid_match_is_zero():
    expec = torch.zeros(2, 3)
    target = torch.full((2, 2), 2.0)
    assert float(fine_l2_std_loss(expec, target)) == 0.0
    with pytest.raises(InputError):
        fine_l2_std_loss(torch.zeros(2, 2), target)


def test_total_loss_combines_parts():
    conf = torch.tensor([[[0.9, 0.1], [0.2, 0.5]]])
    gt = torch.tensor([[[True, False], [False, False]]])
    expec = torch.tensor([[0.1, 0.2, 0.5]])
    target = torch.zeros(1, 2)
    total, parts = loftr_loss(conf, gt, expec, target, LossConfig(fine_weight=2.0))
    assert parts["coarse"] == pytest.approx(0.0155357, rel=1e-4)
    assert parts["fine"] == pytest.approx(0.05, rel=1e-5)
    assert float(total) == pytest.approx(parts["coarse"] + 2.0 * 0.05, rel=1e-5)


def test_bilinear_window_target_sums_to_one_and_has_the_target_as_expectation():
    from training.losses import bilinear_window_target
    from training.model import fine_grid

    target = torch.tensor([[0.0, 0.0], [0.3, -0.7], [-0.99, 0.51], [0.5, 0.5]])
    q = bilinear_window_target(target, 5)
    assert q.shape == (4, 25)
    assert torch.allclose(q.sum(1), torch.ones(4))
    assert torch.allclose(q @ fine_grid(q), target, atol=1e-6)
    # an offset on a grid cell is one-hot: (0.5, 0.5) is cell (row 3, col 3)
    assert float(q[3, 3 * 5 + 3]) == pytest.approx(1.0)
    assert int((q[1] > 0).sum()) == 4


def test_fine_heat_ce_is_smallest_for_the_bilinear_heat_and_pulls_a_flat_heat_to_the_target():
    from training.losses import bilinear_window_target, fine_heat_ce_loss
    from training.model import fine_expectation

    target = torch.tensor([[0.3, -0.7]])
    q = bilinear_window_target(target, 5)
    ideal = torch.log(q.clamp_min(1e-12))
    flat = torch.zeros(1, 25, requires_grad=True)
    assert float(fine_heat_ce_loss(ideal, target)) < float(fine_heat_ce_loss(flat.detach(), target))
    opt = torch.optim.SGD([flat], lr=5.0)
    for _ in range(200):
        opt.zero_grad()
        fine_heat_ce_loss(flat, target).backward()
        opt.step()
    assert torch.allclose(fine_expectation(flat.detach())[:, :2], target, atol=0.02)
    # targets on or beyond the window edge are ignored; none left -> 0
    assert float(fine_heat_ce_loss(torch.zeros(1, 25), torch.tensor([[1.0, 0.0]]))) == 0.0
    with pytest.raises(InputError):
        fine_heat_ce_loss(torch.zeros(2, 24), torch.zeros(2, 2))


def test_loftr_loss_adds_the_weighted_heat_term_only_when_asked():
    conf = torch.full((1, 4, 4), 0.1)
    gt = torch.zeros(1, 4, 4, dtype=torch.bool)
    gt[0, 0, 0] = True
    logits = torch.zeros(2, 25)
    from training.model import fine_expectation
    expec = fine_expectation(logits)
    target = torch.tensor([[0.2, 0.1], [-0.4, 0.6]])
    base, parts0 = loftr_loss(conf, gt, expec, target, LossConfig())
    total, parts = loftr_loss(conf, gt, expec, target, LossConfig(fine_ce_weight=0.5), fine_logits=logits)
    assert "fine_ce" not in parts0 and parts["fine_ce"] > 0
    assert float(total) == pytest.approx(float(base) + 0.5 * parts["fine_ce"], rel=1e-6)
    with pytest.raises(InputError):
        loftr_loss(conf, gt, expec, target, LossConfig(fine_ce_weight=0.5))
