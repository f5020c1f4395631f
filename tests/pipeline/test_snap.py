"""Sub-voxel snapping onto the points' local fits (quadric by default, plane as before)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.snap import NOISY_K, SNAP_K, snap_to_points


def _sphere(n: int, radius: float, rng: np.random.Generator) -> np.ndarray:
    p = rng.normal(size=(n, 3))
    return radius * p / np.linalg.norm(p, axis=1, keepdims=True)


@pytest.mark.parametrize("fit", ["quadric", "plane"])
def test_vertices_near_a_plane_land_on_it(fit):
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-1, 1, (20_000, 2)), np.zeros(20_000)]
    v = np.c_[rng.uniform(-0.8, 0.8, (500, 2)), rng.uniform(-0.01, 0.01, 500)]
    out, info = snap_to_points(v, pts, max_shift=0.02, fit=fit)
    assert np.abs(out[:, 2]).max() < 1e-9
    np.testing.assert_allclose(out[:, :2], v[:, :2], atol=1e-9)  # moved along the normal only
    assert info["moved"] == 500 and info["fit"] == fit


def test_the_quadric_follows_curvature_the_plane_cuts_inside():
    """Sparse points on a sphere of radius 0.1 (spacing about 0.01): the plane
    through 12 neighbours lies inside by about their sagitta; the quadric
    lands on the sphere far closer."""
    rng = np.random.default_rng(3)
    pts = _sphere(1_500, 0.1, rng)
    v = _sphere(400, 0.1, rng) * (1 + rng.uniform(-0.03, 0.03, (400, 1)))
    err = {}
    for fit in ("quadric", "plane"):
        out, _ = snap_to_points(v, pts, max_shift=0.01, fit=fit, max_variation=1.0)
        err[fit] = np.abs(np.linalg.norm(out, axis=1) - 0.1)
    assert np.median(err["plane"]) > 3e-4  # inside by the sagitta (5.5e-4 here)
    assert np.median(err["quadric"]) < 0.2 * np.median(err["plane"])


def test_the_plane_leaves_creases_and_both_leave_far_vertices():
    rng = np.random.default_rng(1)
    a = np.c_[rng.uniform(-1, 0, (10_000, 1)), rng.uniform(-1, 1, (10_000, 1)), np.zeros(10_000)]
    b = np.c_[np.zeros(10_000), rng.uniform(-1, 1, (10_000, 1)), rng.uniform(0, 1, (10_000, 1))]
    pts = np.r_[a, b]  # an L: the fold at x = 0, z = 0
    crease = np.array([[0.003, 0.0, 0.003]])
    far = np.array([[-0.5, 0.0, 0.2]])  # 0.2 above the plane: more than max_shift
    out, _ = snap_to_points(np.r_[crease, far], pts, max_shift=0.02, fit="plane")
    np.testing.assert_array_equal(out, np.r_[crease, far])
    out, _ = snap_to_points(far, pts, max_shift=0.02, fit="quadric")
    np.testing.assert_array_equal(out, far)


@pytest.mark.parametrize("fit", ["quadric", "plane"])
def test_noise_is_averaged_not_followed(fit):
    """Noise of 0.4 voxel (EVAL noisy on its grid; max_shift is the voxel)."""
    rng = np.random.default_rng(2)
    pts = np.c_[rng.uniform(-1, 1, (40_000, 2)), rng.normal(0, 0.004, 40_000)]
    v = np.c_[rng.uniform(-0.8, 0.8, (2_000, 2)), np.zeros(2_000)]
    out, info = snap_to_points(v, pts, max_shift=0.01, fit=fit)
    assert np.abs(out[:, 2]).mean() < 0.004 / 2  # closer to the true plane than the points
    if fit == "quadric":  # the 12-point fits saw the noise and took more points
        assert info["k"] == NOISY_K and info["residual_voxels"] > 0.15


def test_a_clean_curved_cloud_keeps_small_fits():
    """Curvature the quadric follows is not noise: a clean sphere keeps 12 points."""
    rng = np.random.default_rng(4)
    pts = _sphere(3_000, 0.1, rng)
    v = _sphere(300, 0.1, rng) * 1.01
    _, info = snap_to_points(v, pts, max_shift=0.005)
    assert info["k"] == SNAP_K and info["residual_voxels"] < 0.05


def test_a_longer_move_needs_the_field_to_agree():
    """Vertices 1.5 voxels above a plane of points: with the one-voxel cap they
    stay; given a field that reads their distance they land on the plane; where
    the field reads a vertex on the surface (the fit of a wrong sheet) or has no
    value, or beyond ``reach``, they stay."""
    rng = np.random.default_rng(5)
    voxel = 0.01
    pts = np.c_[rng.uniform(-1, 1, (20_000, 2)), np.zeros(20_000)]
    v = np.c_[rng.uniform(-0.8, 0.8, (400, 2)), np.full(400, 1.5 * voxel)]
    v[300:, 2] = 3.5 * voxel  # beyond reach 3
    field = np.abs(v[:, 2]).copy()
    field[100:200] = 0.3 * voxel  # the field says these lie on the surface
    field[200:250] = np.nan  # no opinion
    out, info = snap_to_points(v, pts, max_shift=voxel)
    np.testing.assert_array_equal(out, v)  # the cap alone: no move
    out, info = snap_to_points(v, pts, max_shift=voxel, field=field, reach=3.0)
    assert np.abs(out[:100, 2]).max() < 1e-9 and np.abs(out[250:300, 2]).max() < 1e-9
    np.testing.assert_array_equal(out[100:250], v[100:250])
    np.testing.assert_array_equal(out[300:], v[300:])
    assert info["moved_beyond"] == 150
    out1, _ = snap_to_points(v, pts, max_shift=voxel, field=field, reach=1.0)
    np.testing.assert_array_equal(out1, v)  # reach 1: the previous rule
