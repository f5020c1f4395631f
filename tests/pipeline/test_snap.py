"""Sub-voxel snapping onto the points' local planes."""

from __future__ import annotations

import numpy as np

from pipeline.snap import snap_to_points


def test_vertices_near_a_plane_land_on_it():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-1, 1, (20_000, 2)), np.zeros(20_000)]
    v = np.c_[rng.uniform(-0.8, 0.8, (500, 2)), rng.uniform(-0.01, 0.01, 500)]
    out, info = snap_to_points(v, pts, max_shift=0.02)
    assert np.abs(out[:, 2]).max() < 1e-9
    np.testing.assert_allclose(out[:, :2], v[:, :2], atol=1e-9)  # moved along the normal only
    assert info["moved"] == 500


def test_creases_and_far_vertices_stay_where_they_are():
    rng = np.random.default_rng(1)
    a = np.c_[rng.uniform(-1, 0, (10_000, 1)), rng.uniform(-1, 1, (10_000, 1)), np.zeros(10_000)]
    b = np.c_[np.zeros(10_000), rng.uniform(-1, 1, (10_000, 1)), rng.uniform(0, 1, (10_000, 1))]
    pts = np.r_[a, b]  # an L: the fold at x = 0, z = 0
    crease = np.array([[0.003, 0.0, 0.003]])
    far = np.array([[-0.5, 0.0, 0.2]])  # 0.2 above the plane: more than max_shift
    out, _ = snap_to_points(np.r_[crease, far], pts, max_shift=0.02)
    np.testing.assert_array_equal(out, np.r_[crease, far])


def test_noise_is_averaged_not_followed():
    rng = np.random.default_rng(2)
    pts = np.c_[rng.uniform(-1, 1, (40_000, 2)), rng.normal(0, 0.003, 40_000)]
    v = np.c_[rng.uniform(-0.8, 0.8, (2_000, 2)), np.zeros(2_000)]
    out, _ = snap_to_points(v, pts, max_shift=0.01)
    assert np.abs(out[:, 2]).mean() < 0.003 / 2  # closer to the true plane than the points
