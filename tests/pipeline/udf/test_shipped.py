"""The shipped weights' accuracy on fixed held-out synthetic sets, per family.

The sets come from seeds never used in training (training chunks use seeds
1..80, validation 999331). Thresholds are MAE in units of the patch radius r,
set from what the shipped model scores (``benchmarks/bench_udf.py`` has the
full table) with about 30 % margin (the measured values are in the comments) for BLAS / platform differences; an
untrained network of the same shape scores several times higher on every
family, which the last test checks, so these tests can fail.
"""

from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.udf import LocalUDFNet, UDFPredictor, load_predictor
from pipeline.udf.baseline import plane_udf
from pipeline.udf.synthetic import generate, heldout_config

N, SEED = 400, 4242
THRESHOLDS = {  # MAE / r; shipped losf_lidar4 (losf_small in brackets) score, on these sets:
    "smooth": 0.014,  # 0.0110 [0.0107] (quadric fit 0.021, plane 0.076)
    "sharp": 0.042,  # 0.0309 [0.0322] (plane 0.129)
    "boundary": 0.026,  # 0.0197 [0.0198] (plane 0.092)
    "two_sheet": 0.045,  # 0.0329 [0.0351] (plane 0.091)
    "noisy": 0.055,  # 0.0426 [0.0419] (plane 0.095); untrained residual model 0.069
    # two sheets 1-2 r apart (a thin plate under a small radius): losf_small 0.0893
    # fails this, so it guards the fine-tune that keeps such plates open
    "wide_gap": 0.047,  # 0.0357 (plane 0.184)
}


@pytest.fixture(scope="module")
def sets():
    out = {}
    for fam in THRESHOLDS:
        f, cfg = heldout_config(fam)
        out[fam] = (generate(N, seed=SEED, config=cfg, family=f or None), cfg.r)
    return out


@pytest.fixture(scope="module")
def shipped():
    return load_predictor(device="cpu")


def _mae(pred, data, r):
    return float(np.abs(pred.predict(data.queries, data.patches) - data.udf).mean() / r)


@pytest.mark.parametrize("family", list(THRESHOLDS))
def test_shipped_mae_under_threshold(shipped, sets, family):
    data, r = sets[family]
    assert _mae(shipped, data, r) < THRESHOLDS[family]


@pytest.mark.parametrize("family", ["sharp", "boundary", "two_sheet", "noisy", "wide_gap"])
def test_shipped_beats_the_plane_fit(shipped, sets, family):
    data, r = sets[family]
    plane = float(np.abs(plane_udf(data.queries, data.patches) - data.udf).mean() / r)
    assert _mae(shipped, data, r) < plane


@pytest.mark.parametrize("geo", [False, True])
def test_untrained_network_fails_the_thresholds(shipped, sets, geo):
    """Untrained: a plain network (geo=False), and the shipped architecture at its
    initialisation (geo=True), which is the quadric-fit estimator plus a small
    random correction. Both must fail every threshold."""
    torch.manual_seed(0)
    cfg = replace(shipped.model.config, geo_features=geo, geo_skip=geo)
    untrained = UDFPredictor(LocalUDFNet(cfg), device="cpu")
    for family, (data, r) in sets.items():
        assert _mae(untrained, data, r) > 1.1 * THRESHOLDS[family], family


def test_wide_gap_set_tells_the_weights_apart(shipped):
    """The wide-gap set (two sheets 1-2 r apart: a thin plate under a small
    radius) is what the fine-tune to ``losf_lidar4.pt`` fixed: the previous
    default ``losf_small.pt`` (0.089) fails the bound the shipped weights meet."""
    from pipeline.udf.checkpoint import WEIGHTS_DIR

    f, cfg = heldout_config("wide_gap")
    data = generate(N, seed=SEED, config=cfg, family=f)
    small = load_predictor(WEIGHTS_DIR / "losf_small.pt", device="cpu")
    assert _mae(shipped, data, cfg.r) < THRESHOLDS["wide_gap"] < _mae(small, data, cfg.r)
