"""Grid convention, near-surface selection against brute force, refinement sites."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.neighbour_kernels import CellIndex
from pipeline.queries import (
    Grid,
    gather_neighbours,
    near_surface_neighbours,
    near_surface_sites,
    point_scales,
    refinement_sites,
    supported_sites,
)


def test_grid_convention():
    g = Grid.for_resolution(256)
    assert g.n == 255 and (g.lo, g.hi) == (-0.52, 0.52)
    np.testing.assert_allclose(g.h, 1.04 / 254)
    s = g.flat(np.array([[0, 0, 0], [254, 254, 254], [2, 4, 6]]))
    np.testing.assert_allclose(
        g.xyz(s), [[-0.52] * 3, [0.52] * 3, -0.52 + np.array([2, 4, 6]) * g.h]
    )
    np.testing.assert_array_equal(g.ijk(s)[2], [2, 4, 6])
    assert Grid.for_resolution(64).n == 63
    with pytest.raises(ValueError, match="even"):
        Grid.for_resolution(65)


def _brute(points, grid, step, radius, min_nb):
    idx = np.arange(0, grid.n, step)
    ijk = np.stack(np.meshgrid(idx, idx, idx, indexing="ij"), -1).reshape(-1, 3)
    xyz = grid.lo + ijk * grid.h
    counts = cKDTree(points).query_ball_point(xyz, radius, return_length=True)
    return np.sort(grid.flat(ijk[counts > min_nb]))


@pytest.mark.parametrize("step", [1, 2])
def test_near_surface_matches_brute_force(step):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(3000, 3))
    pts = 0.4 * pts / np.linalg.norm(pts, axis=1, keepdims=True)  # a sphere
    grid = Grid.for_resolution(32)
    r = 0.06
    got = near_surface_sites(pts, cKDTree(pts), grid, step=step, radius=r, min_neighbours=5)
    np.testing.assert_array_equal(got, _brute(pts, grid, step, r, 5))
    assert len(got) > 100


@pytest.mark.parametrize("scaled", [False, True])
def test_supported_sites_is_the_selection_rule(scaled):
    """Asked of every fine site, :func:`supported_sites` keeps exactly the sites
    :func:`near_surface_neighbours` selects, with and without the data scale
    (a dense disc and a thin strip beside it, so the scale widens some radii)."""
    rng = np.random.default_rng(4)
    disc = rng.uniform(-0.3, 0.3, (4000, 2))
    strip = np.c_[rng.uniform(0.32, 0.45, 150), rng.uniform(-0.3, 0.3, 150)]
    pts = np.c_[np.r_[disc, strip], np.zeros(4150)]
    tree, grid, r = cKDTree(pts), Grid.for_resolution(32), 0.04
    scale = point_scales(pts, tree, k=16, factor=1.5, cap=3 * r) if scaled else None
    chosen = np.concatenate(
        [s for s, _, _ in near_surface_neighbours(pts, tree, grid, step=1, radius=r,
                                                  point_scale=scale)]
    )  # fmt: skip
    every = np.arange(grid.n**3)
    ok = supported_sites(tree, grid.xyz(every), radius=r, min_neighbours=5, point_scale=scale)
    np.testing.assert_array_equal(np.flatnonzero(ok), chosen)
    assert 100 < len(chosen) < grid.n**3 // 4


def test_neighbour_lists_are_sorted_and_complete():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.5, 0.5, (20000, 3))
    tree = cKDTree(pts)
    q = rng.uniform(-0.4, 0.4, (50, 3))
    nb = gather_neighbours(tree, q, radius=0.1, k=256)  # ~84 points: second pass needed
    ball = tree.query_ball_point(q, 0.1, return_length=True)
    np.testing.assert_array_equal(np.isfinite(nb.dist).sum(1), np.minimum(ball, 256))
    d = np.where(np.isfinite(nb.dist), nb.dist, 1e9)
    assert (np.diff(d, axis=1) >= 0).all()
    assert not nb.truncated.any()
    small = gather_neighbours(tree, q, radius=0.1, k=20)
    assert small.truncated.all() and small.index.shape[1] == 20


def test_gather_radius_extends_the_lists_not_the_selection():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.3, 0.3, (2000, 3)) * [1, 1, 0]
    grid = Grid.for_resolution(32)
    tree = cKDTree(pts)
    a = list(near_surface_neighbours(pts, tree, grid, step=2, radius=0.05))
    b = list(near_surface_neighbours(pts, tree, grid, step=2, radius=0.05, gather_radius=0.08))
    np.testing.assert_array_equal(
        np.concatenate([s for s, _, _ in a]), np.concatenate([s for s, _, _ in b])
    )
    assert sum(np.isfinite(n.dist).sum() for _, n, _ in b) > sum(
        np.isfinite(n.dist).sum() for _, n, _ in a
    )


def test_refinement_one_parent_adds_26():
    g = Grid.for_resolution(32)
    p = g.flat(np.array([[10, 10, 10]]))
    sites, owner = refinement_sites(g, p)
    assert len(sites) == 26 and (owner == 0).all()
    ijk = g.ijk(sites)
    assert (np.abs(ijk - 10).max(axis=1) == 1).all()
    assert (ijk % 2).any(axis=1).all()  # none is a coarse site


def test_refinement_neighbours_share_a_face_of_9():
    g = Grid.for_resolution(32)
    p = g.flat(np.array([[10, 10, 10], [12, 10, 10]]))
    sites, owner = refinement_sites(g, p, priority=np.array([0.1, 0.2]))
    assert len(sites) == 2 * 26 - 9
    shared = g.ijk(sites)[:, 0] == 11
    assert shared.sum() == 9 and (owner[shared] == 1).all()  # the higher priority wins
    assert len(np.unique(sites)) == len(sites)


def test_refinement_at_the_border_and_diagonal():
    g = Grid.for_resolution(32)
    sites, _ = refinement_sites(g, g.flat(np.array([[0, 0, 0]])))
    assert len(sites) == 7  # the octant inside the grid, minus the parent
    diag, _ = refinement_sites(g, g.flat(np.array([[10, 10, 10], [12, 12, 12]])))
    assert len(diag) == 2 * 26 - 1  # one shared cell centre
    with pytest.raises(ValueError, match="coarse"):
        refinement_sites(g, g.flat(np.array([[1, 2, 2]])))


@pytest.mark.parametrize(
    "radius, k",
    [(0.02, 256), (0.05, 256), (0.05, 20), (0.004, 64), (0.5, 64)],  # crowded: the tree
)
def test_cell_gather_matches_the_tree(radius, k):
    """The compiled cell-grid search returns the tree's lists: same points in the
    same order, same float32 distances, same truncation flags, same width."""
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(20000, 3))
    pts = 0.4 * pts / np.linalg.norm(pts, axis=1, keepdims=True)  # a sphere
    tree = cKDTree(pts)
    q = np.concatenate(
        [pts[rng.integers(0, len(pts), 6000)] + rng.normal(0, 0.02, (6000, 3)), [[5.0, 5, 5]]]
    )  # and one query far from everything
    got = gather_neighbours(tree, q, radius=radius, k=k)
    ref = gather_neighbours(tree, q, radius=radius, k=k, search="tree")
    np.testing.assert_array_equal(got.index, ref.index)
    np.testing.assert_array_equal(got.dist, ref.dist)
    np.testing.assert_array_equal(got.truncated, ref.truncated)
    assert np.isinf(got.dist[-1]).all() and (got.index[-1] == len(pts)).all()


def test_cell_index_falls_back_where_its_table_would_be_huge():
    pts = np.array([[0.0, 0, 0], [1000.0, 0, 0]])  # two points 1000 radii apart
    assert CellIndex.build(pts, CellIndex.cell_for(0.01)) is None
    nb = gather_neighbours(cKDTree(pts), pts, radius=0.01, k=4)
    np.testing.assert_array_equal(nb.index[:, 0], [0, 1])
