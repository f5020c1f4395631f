"""Unit-cube fit: largest extent 1, centred, exact round trip."""

import numpy as np
import pytest

from pipeline.normalise import fit_unit_cube


def test_unit_cube_and_inverse():
    rng = np.random.default_rng(0)
    pts = rng.uniform([10, -5, 100], [14, -4, 102], (500, 3))
    unit = fit_unit_cube(pts)
    u = unit.forward(pts)
    np.testing.assert_allclose(np.ptp(u, axis=0).max(), 1.0)
    np.testing.assert_allclose((u.max(0) + u.min(0)) / 2, 0.0, atol=1e-12)
    np.testing.assert_allclose(unit.inverse(u), pts, atol=1e-12)
    off = np.array([5e5, 5e6, 0.0])
    np.testing.assert_allclose(unit.inverse(u, offset=off), pts + off)
    m = unit.matrix(offset=off)
    np.testing.assert_allclose(u @ m[:3, :3].T + m[:3, 3], pts + off)


def test_invalid_input():
    with pytest.raises(ValueError, match="coincide"):
        fit_unit_cube(np.ones((4, 3)))
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        fit_unit_cube(np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        fit_unit_cube(np.zeros((0, 3)))
