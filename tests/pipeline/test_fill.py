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
    filled = fill_grid(grid, known, partial=False)
    assert filled == 27 - 8  # the cell's 12 edges, 6 faces, 1 centre
    np.testing.assert_array_equal(grid[:3, :3, :3], truth[:3, :3, :3])
    assert known.sum() == 28 and grid[7, 8, 8] == 10.0


def test_partial_stencils_take_the_known_neighbours():
    """A coarse cell with one corner missing (too few points to evaluate it) would
    stay unknown inside; with ``partial`` its sites take their known neighbours'
    mean, within one fine spacing of a 1-Lipschitz field."""
    n = 5
    truth = _linear(n)
    known = np.zeros((n, n, n), bool)
    known[0:3:2, 0:3:2, 0:3:2] = True
    known[2, 2, 2] = False  # the missing corner
    grid = np.where(known, truth, 10.0).astype(np.float32)
    strict = grid.copy()
    fill_grid(strict, known.copy(), partial=False)
    assert strict[1, 1, 1] == 10.0  # the cell centre is a hole in the field
    k = known.copy()
    fill_grid(grid, k)
    inside = np.ones((3, 3, 3), bool)
    inside[2, 2, 2] = False  # the coarse corner is not a fill site: it stays unknown
    assert k[:3, :3, :3][inside].all() and not k[2, 2, 2]
    step = np.abs(np.diff(truth, axis=0)).max()  # one fine spacing of this field
    assert np.abs(grid[:3, :3, :3] - truth[:3, :3, :3])[inside].max() <= step
    assert grid[4, 4, 4] == 10.0  # nothing invented far from known sites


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


def _distance_fields(n):
    """Exact unsigned distances to a tilted plane and to a sphere on an n^3 unit grid."""
    x = np.arange(n) / (n - 1)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    nrm = np.array([0.3, 0.5, 0.81]) / np.linalg.norm([0.3, 0.5, 0.81])
    plane = np.abs(nrm[0] * X + nrm[1] * Y + nrm[2] * Z - 0.52)
    sphere = np.abs(np.sqrt((X - 0.5) ** 2 + (Y - 0.48) ** 2 + (Z - 0.51) ** 2) - 0.3)
    return {"plane": plane, "sphere": sphere}


@pytest.mark.parametrize("shape", ["plane", "sphere"])
def test_kink_fill_beats_the_paper_rule_near_the_surface(shape):
    # a UDF's kink at the zero set: the mean of two ends on opposite sides
    # overestimates; the kink rule is exact on a plane and better on a sphere
    n = 33
    h = 1.0 / (n - 1)
    truth = _distance_fields(n)[shape]
    inner = np.zeros((n, n, n), bool)
    inner[3:-3, 3:-3, 3:-3] = True  # away from the border (no outer neighbours there)
    near = inner & (truth < 2 * h)
    err = {}
    for rule in ("paper", "kink"):
        known = np.zeros((n, n, n), bool)
        known[::2, ::2, ::2] = True
        grid = np.where(known, truth, 10.0).astype(np.float32)
        fill_grid(grid, known, rule=rule, spacing=h)
        assert known.all()
        err[rule] = np.abs(grid - truth)[near]
    # measured: paper mean 0.13 h / 0.155 h, max 0.81 h / 0.95 h
    assert err["paper"].mean() > 0.1 * h
    if shape == "plane":
        assert err["kink"].max() < 1e-5
    else:  # measured mean 0.086 h, max 0.62 h
        assert err["kink"].mean() < 0.65 * err["paper"].mean()
        assert err["kink"].max() < 0.75 * err["paper"].max()


def test_kink_fill_keeps_linear_fields():
    n = 17
    truth = _linear(n) + 3.0  # positive, as distances are
    for h in (0.01, 10.0):  # the gate never / always opens: both are exact on a line
        known = np.zeros((n, n, n), bool)
        known[::2, ::2, ::2] = True
        grid = np.where(known, truth, 10.0).astype(np.float32)
        fill_grid(grid, known, rule="kink", spacing=h)
        np.testing.assert_allclose(grid, truth, atol=1e-6)


def test_kink_fill_needs_a_spacing_and_a_known_rule():
    g, k = np.zeros((5, 5, 5)), np.zeros((5, 5, 5), bool)
    with pytest.raises(ValueError, match="spacing"):
        fill_grid(g, k, rule="kink")
    with pytest.raises(ValueError, match="rule"):
        fill_grid(g, k, rule="cubic", spacing=0.1)


@pytest.mark.parametrize("rule", ["paper", "kink"])
@pytest.mark.parametrize("partial", [True, False])
@pytest.mark.parametrize("density", [0.3, 0.9])
def test_compiled_fill_gives_the_numpy_values(rule: str, partial: bool, density: float) -> None:
    """pipeline.fill_kernels against the numpy slices (the reference): the same
    sites filled with bit-identical values, on a kinked field (a plane's
    distance, so "kink" fires) with random holes in the coarse lattice and a few
    evaluated fine sites."""
    rng = np.random.default_rng(int(density * 10) + partial)
    n = 33
    x = np.arange(n) / (n - 1)
    g = np.abs(x[:, None, None] - 0.43 + 0.2 * x[None, :, None] - 0.1 * x[None, None, :])
    g = (g + rng.random((n, n, n)) * 0.005).astype(np.float32)
    known = np.zeros((n, n, n), bool)
    known[::2, ::2, ::2] = rng.random(known[::2, ::2, ::2].shape) < density
    known |= rng.random(known.shape) < 0.05
    g[~known] = 10.0
    a, ka, b, kb = g.copy(), known.copy(), g.copy(), known.copy()
    na = fill_grid(a, ka, rule=rule, spacing=1 / (n - 1), partial=partial, compiled=False)
    nb = fill_grid(b, kb, rule=rule, spacing=1 / (n - 1), partial=partial, compiled=True)
    assert na == nb > 0
    assert np.array_equal(ka, kb)
    assert np.array_equal(a, b)
