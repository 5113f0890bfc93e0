"""The chunked dual-softmax log-sum-exps against a float64 reference, including a column whose
every similarity lies far below the chunk's maximum (summed directly, not through the one-exp
shortcut)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import logsumexp

from nacmosaic.match.dual_softmax import CoarseFeatures, dual_softmax_lse


@pytest.mark.parametrize("far_column", [False, True])
def test_row_and_column_lse_match_float64(far_column):
    rng = np.random.default_rng(0)
    f0 = (rng.normal(size=(300, 16)) / 2).astype(np.float32)
    f1 = (rng.normal(size=(250, 16)) / 2).astype(np.float32)
    if far_column:  # column 7 sits ~1000 below every row maximum: float32 products would vanish
        f1[7] = -20.0 * np.sign(f0.mean(axis=0))
        f0[:, :] = np.abs(f0) * np.sign(f0.mean(axis=0))
    coarse = CoarseFeatures(f0, f1, 0.1)
    s = f0.astype(np.float64) @ f1.T.astype(np.float64) / 0.1
    lse_row, lse_col = dual_softmax_lse(coarse, chunk=64, workers=2)
    scale = max(1.0, np.abs(s).max())
    assert np.abs(lse_row - logsumexp(s, axis=1)).max() < 2e-6 * scale
    assert np.abs(lse_col - logsumexp(s, axis=0)).max() < 2e-6 * scale
    if far_column:
        assert s[:, 7].max() < s.max(axis=1).min() - 100  # the case the fallback exists for
