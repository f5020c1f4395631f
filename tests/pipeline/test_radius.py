"""r(sigma) at and between the percentiles."""

import numpy as np
import pytest

from pipeline.radius import fit_schedule, radius_scale

P = (0.01, 0.04, 0.06, 0.09)


def test_at_the_percentiles():
    s = radius_scale(np.array([0.0, 0.01, 0.04, 0.05, 0.06, 0.09, 0.2]), P)
    np.testing.assert_allclose(s, [1.35, 1.35, 1.0, 1.0, 1.0, 2 / 3, 2 / 3])


def test_between_the_percentiles():
    # halfway p10 -> p40: g1 = 0.5 ** 0.5; halfway p60 -> p90: g2 = 0.5 ** 1.5
    s = radius_scale(np.array([0.025, 0.075]), P)
    g1, g2 = 0.5**0.5, 0.5**1.5
    np.testing.assert_allclose(s, [(1 - g1) * 1.35 + g1, 1 - (1 - 2 / 3) * g2])


def test_monotone_and_r0():
    sig = np.linspace(0, 0.12, 1000)
    s = radius_scale(sig, P)
    assert (np.diff(s) <= 1e-12).all()
    sched = fit_schedule(np.random.default_rng(0).uniform(0, 0.1, 10_001))
    np.testing.assert_allclose([sched.p10, sched.p90], [0.01, 0.09], atol=3e-3)
    assert 0.018 * sched.scale(np.array([1.0]))[0] == pytest.approx(0.012)


def test_degenerate_and_invalid():
    np.testing.assert_allclose(fit_schedule(np.zeros(10)).scale(np.zeros(3)), 1.35)
    with pytest.raises(ValueError, match="non-decreasing"):
        radius_scale(np.zeros(1), (0.1, 0.05, 0.2, 0.3))
    with pytest.raises(ValueError, match="non-empty"):
        fit_schedule(np.zeros(0))
