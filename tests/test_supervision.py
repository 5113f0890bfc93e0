"""Coarse and fine ground truth from known translations and masks."""

import pytest
import torch

from nacbase.errors import InputError
from training.model import FINE_OFFSET_SCALE, cell_to_pixel
from training.supervision import cell_valid, coarse_targets, fine_targets, grid_mapping, translation_mapping


def _all_valid(b, h, w):
    return torch.ones(b, h, w, dtype=torch.bool)


def test_integer_cell_shift():
    # 64 x 64 px = 8 x 8 cells; shift (16, -8) px = (+2, -1) cells
    v = _all_valid(1, 64, 64)
    gt = coarse_targets(translation_mapping(torch.tensor([[16.0, -8.0]])), (64, 64), v, v)
    assert gt.grid == (8, 8)
    assert gt.b_ids.numel() == 6 * 7          # columns 0-5 land inside, rows 1-7
    assert int(gt.matrix.sum()) == 42
    r0, c0 = gt.i_ids // 8, gt.i_ids % 8
    assert torch.equal(gt.j_ids, (r0 - 1) * 8 + c0 + 2)
    assert bool(gt.matrix[0, 1 * 8 + 0, 0 * 8 + 2])
    _, _, _, offsets = fine_targets(gt)
    assert torch.allclose(offsets, torch.zeros_like(offsets))


def test_subpixel_shift_fine_targets_reproduce_the_mapping():
    v = _all_valid(2, 64, 96)
    shift = torch.tensor([[3.0, 5.0], [-2.5, 0.25]])
    gt = coarse_targets(translation_mapping(shift), (64, 96), v, v)
    b, i, j, offsets = fine_targets(gt)
    # x: 8c + 3 rounds to cell c (offset 3/4); y: 8r + 5 rounds to cell r + 1 (offset -3/4)
    first = b == 0
    assert torch.allclose(offsets[first], torch.tensor([0.75, -0.75]).expand(int(first.sum()), 2))
    # the model's pixel convention: anchor1 + 4 * offset is the exact mapped anchor of image0
    p0 = cell_to_pixel(i, 12).float()
    p1 = cell_to_pixel(j, 12).float() + offsets * FINE_OFFSET_SCALE
    assert torch.allclose(p1, p0 + shift[b], atol=1e-5)
    assert offsets.abs().max() <= 1.0


def test_shadow_and_invalid_cells_get_no_match():
    h = w = 64
    v0 = _all_valid(1, h, w)
    v1 = _all_valid(1, h, w)
    v1[:, :, :32] = False                      # left half of image1 in shadow
    v0[:, :16, :] = False                      # top two cell rows of image0 invalid
    gt = coarse_targets(translation_mapping(torch.zeros(1, 2)), (h, w), v0, v1)
    cols1 = gt.j_ids % 8
    rows0 = gt.i_ids // 8
    assert gt.b_ids.numel() > 0
    assert bool((cols1 >= 4).all()) and bool((rows0 >= 2).all())
    # cell validity needs half of the 8 x 8 pixels around the anchor
    cv = cell_valid(v1)
    assert not bool(cv[0, 3]) and bool(cv[0, 4])


def test_grid_mapping_matches_translation_and_nan_means_no_match():
    h, w = 32, 48
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                            indexing="ij")
    grid = torch.stack([xs + 8.0, ys + 2.0], -1)[None]
    v = _all_valid(1, h, w)
    a = coarse_targets(grid_mapping(grid), (h, w), v, v)
    b = coarse_targets(translation_mapping(torch.tensor([[8.0, 2.0]])), (h, w), v, v)
    assert torch.equal(a.matrix, b.matrix)
    nan = coarse_targets(grid_mapping(torch.full_like(grid, float("nan"))), (h, w), v, v)
    assert nan.b_ids.numel() == 0


def test_one_to_one_when_cells_collide():
    # a 0.5x zoom maps two image0 cells onto most image1 cells: keep one each
    def zoom(p):
        return p * 0.5

    v = _all_valid(1, 64, 64)
    gt = coarse_targets(zoom, (64, 64), v, v)
    assert gt.j_ids.unique().numel() == gt.j_ids.numel()
    assert int(gt.matrix.sum(1).max()) == 1 and int(gt.matrix.sum(2).max()) == 1


def test_fine_targets_cap_and_bad_input():
    v = _all_valid(1, 64, 64)
    gt = coarse_targets(translation_mapping(torch.zeros(1, 2)), (64, 64), v, v)
    b, i, j, off = fine_targets(gt, max_matches=10, generator=torch.Generator().manual_seed(0))
    assert b.numel() == 10 and off.shape == (10, 2)
    with pytest.raises(InputError):
        coarse_targets(translation_mapping(torch.zeros(1, 2)), (60, 64), v, v)
    with pytest.raises(InputError):
        translation_mapping(torch.zeros(3))
