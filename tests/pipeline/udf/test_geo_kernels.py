"""The compiled geometric features (pipeline.udf.geo_kernels) against the torch code."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.udf.model import geometric_features, normalise_patches
from pipeline.udf.synthetic import FAMILIES, generate

#: families whose patches are planes, creases and sheets: every eigenvalue is
#: separated, so both paths must give the same features
WELL_POSED = ("smooth", "sharp", "boundary", "two_sheet", "noisy_sheets")


@pytest.mark.parametrize("family", FAMILIES)
def test_compiled_features_match_torch(family: str) -> None:
    """Within float32 rounding on well-posed patches; elsewhere (collinear scan
    lines, poles a few points across: the normal of a degenerate plane is
    arbitrary) for 98 % of them (measured on an Intel Xeon: 4 of the 300
    ``thin`` patches beyond 5e-3, 99th percentile 7.0e-3; 0-1 on the others)."""
    ps = generate(300, seed=3, family=family)
    qn, pn, _ = normalise_patches(torch.as_tensor(ps.queries), torch.as_tensor(ps.patches))
    ref = geometric_features(qn, pn, compiled=False)
    got = geometric_features(qn, pn, compiled=True)
    assert got.shape == ref.shape and got.dtype == torch.float32
    worst = (got - ref).abs().max(1).values.numpy()
    if family in WELL_POSED:
        assert np.percentile(worst, 99.5) < 2e-3, np.sort(worst)[-5:]
    assert np.percentile(worst, 98) < 5e-3
    assert np.median(worst) < 1e-4


def test_compiled_features_of_weighted_sets() -> None:
    """A weighted set gives the features of the K-slot patch it expands to."""
    ps = generate(300, seed=4)
    q = torch.as_tensor(ps.queries)
    p = torch.as_tensor(ps.patches)
    qn, pn, _ = normalise_patches(q, p)
    full = geometric_features(qn, pn, compiled=True)
    # a set per row: its distinct points with their copy counts (duplicates padded)
    half = p[:, ::2]  # 64 distinct points each, every one counted twice
    w = torch.full(half.shape[:2], 2.0)
    qs, ps_, _ = normalise_patches(q, half, weights=w)
    sets = geometric_features(qs, ps_, weights=w, compiled=True)
    qd, pd, _ = normalise_patches(q, half.repeat_interleave(2, dim=1))
    dup = geometric_features(qd, pd, compiled=True)
    assert torch.allclose(sets, dup, atol=1e-4)
    assert not torch.allclose(sets, full, atol=1e-4)  # the test sees a different patch
