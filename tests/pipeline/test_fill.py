"""Fill: a linear field is reproduced exactly; only where the needed values exist."""

import numpy as np
import pytest

from pipeline.fill import fill_grid, scatter_values


def _linear(n):
    i, j, k = np.meshgrid(*[np.arange(n)] * 3, indexing="ij")
    return (0.5 + 0.25 * i - 0.125 * j + 0.0625 * k).astype(np.float32)


def test_linear_field_is_reproduced_exactly():
    n = 17
    truth = _linear(n)
    known = np.zeros((n, n, n), bool)
    known[::2, ::2, ::2] = True
    grid = np.where(known, truth, 10.0).astype(np.float32)
    filled = fill_grid(grid, known)
    assert filled == n**3 - 9**3 and known.all()
    np.testing.assert_array_equal(grid, truth)  # dyadic values: exact in float32


def test_only_where_the_neighbours_exist():
    n = 9
    truth = _linear(n)
    known = np.zeros((n, n, n), bool)
    known[0:3:2, 0:3:2, 0:3:2] = True  # one coarse cell: its 8 corners
    known[8, 8, 8] = True  # an isolated corner
    grid = np.where(known, truth, 10.0).astype(np.float32)
    filled = fill_grid(grid, known)
    assert filled == 27 - 8  # the cell's 12 edges, 6 faces, 1 centre
    np.testing.assert_array_equal(grid[:3, :3, :3], truth[:3, :3, :3])
    assert known.sum() == 28 and grid[7, 8, 8] == 10.0


def test_evaluated_values_are_kept():
    n = 5
    known = np.zeros((n, n, n), bool)
    known[::2, ::2, ::2] = True
    known[1, 0, 0] = True
    grid = np.where(known, 1.0, 10.0).astype(np.float32)
    grid[1, 0, 0] = 7.0
    fill_grid(grid, known)
    assert grid[1, 0, 0] == 7.0 and grid[3, 0, 0] == 1.0
    assert grid[1, 1, 0] == pytest.approx((7 + 1 + 1 + 1) / 4)


def test_scatter_and_invalid():
    g, k = scatter_values((3, 3, 3), np.array([0, 26]), np.array([1.0, 2.0]), far=10.0)
    assert g.ravel()[0] == 1 and g.ravel()[26] == 2 and g.ravel()[5] == 10 and k.sum() == 2
    with pytest.raises(ValueError, match="odd"):
        fill_grid(np.zeros((4, 4, 4)), np.zeros((4, 4, 4), bool))
