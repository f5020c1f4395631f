"""The synthetic generator: deterministic, exact ground truth, patches built as the pipeline builds them."""

import numpy as np
import pytest

from pipeline.udf import K
from pipeline.udf import synthetic as S

R = 0.05


def _sheets(kind, prm, n, cut=None):
    eye = np.broadcast_to(np.eye(3), (n, 1, 3, 3)).copy()
    cut = np.zeros((n, 1, 5)) if cut is None else cut
    return S._Sheets([kind], prm, eye, np.zeros((n, 1, 3)), 2 * R, cut)


@pytest.fixture(scope="module")
def queries():
    return np.random.default_rng(0).uniform(-R, R, (150, 4, 3))


def test_exact_distance_plane_and_halfplane(queries):
    n = len(queries)
    d = S.surface_distance(_sheets("quadric", np.zeros((n, 1, 3)), n), queries, R)
    np.testing.assert_allclose(d, np.abs(queries[..., 2]), atol=1e-5 * R)
    cut = np.zeros((n, 1, 5))
    cut[:, 0] = [1, 1, 0, 0.3 * R, 1]  # keep x <= 0.3 r: an open boundary
    d = S.surface_distance(_sheets("quadric", np.zeros((n, 1, 3)), n, cut), queries, R)
    exact = np.hypot(np.maximum(queries[..., 0] - 0.3 * R, 0), queries[..., 2])
    np.testing.assert_allclose(d, exact, atol=1e-4 * R)


def test_exact_distance_cone_both_sides(queries):
    n = len(queries)
    s = np.random.default_rng(1).uniform(0.2, 5, n)
    prm = np.zeros((n, 1, 3))
    prm[:, 0, 0] = s
    d = S.surface_distance(_sheets("cone", prm, n), queries, R)
    rho, z, ss = np.hypot(queries[..., 0], queries[..., 1]), queries[..., 2], s[:, None]
    t = (rho - ss * z) / np.sqrt(1 + ss**2)
    exact = np.where(t >= 0, np.abs(ss * rho + z) / np.sqrt(1 + ss**2), np.hypot(rho, z))
    assert np.any(z < -ss * rho)  # queries inside the cone (the concave side) are covered
    err = np.abs(d - exact)
    assert err.max() < 1e-3 * R
    assert np.quantile(err, 0.99) < 1e-5 * R


def test_exact_distance_parallel_sheets():
    n = 50
    gap = np.linspace(0.1, 1.0, n) * R
    rot = np.broadcast_to(np.eye(3), (n, 2, 3, 3)).copy()
    shift = np.zeros((n, 2, 3))
    shift[:, 1, 2] = gap
    sh = S._Sheets(
        ["quadric", "quadric"], np.zeros((n, 2, 3)), rot, shift, 3 * R, np.zeros((n, 2, 5))
    )
    q = np.random.default_rng(2).uniform(-R, R, (n, 4, 3))
    d = S.surface_distance(sh, q, R)
    exact = np.minimum(np.abs(q[..., 2]), np.abs(q[..., 2] - gap[:, None]))
    np.testing.assert_allclose(d, exact, atol=1e-5 * R)


@pytest.mark.parametrize("family", S.FAMILIES)
def test_families(family):
    d = S.generate(200, seed=5, family=family)
    assert len(d) == 200
    assert d.patches.shape == (200, K, 3) and d.patches.dtype == np.float32
    assert np.all(d.family == S.FAMILIES.index(family))
    assert np.all(d.n_neighbours >= 8)
    assert np.all((d.udf >= 0) & (d.udf <= R * 1.01))
    # patch points lie within r of the query, up to noise and outliers (also in the ball)
    dist = np.linalg.norm(d.patches - d.queries[:, None], axis=-1)
    clean = d.noise == 0
    assert np.all(dist[clean] <= R * (1 + 1e-5))


def test_deterministic_and_seeded():
    a, b, c = S.generate(64, seed=9), S.generate(64, seed=9), S.generate(64, seed=10)
    np.testing.assert_array_equal(a.patches, b.patches)
    np.testing.assert_array_equal(a.udf, b.udf)
    assert not np.array_equal(a.udf, c.udf)


def test_queries_on_both_sides_of_sharp_features():
    """Above and below the feature, close to the apex: both are in the data."""
    cfg = S.SyntheticConfig(noise_p=0.0, outlier_p=0.0)
    rng = np.random.default_rng(0)
    groups, centre = S._make_sheets("sharp", 400, rng, cfg)
    q = S._sample_queries(centre, rng, cfg, 4)
    z = q[..., 2]
    assert (z > 0.3 * R).mean() > 0.1 and (z < -0.3 * R).mean() > 0.1


def test_rotations_cover_so3():
    """Patch normals (PCA of clean flat patches) point in every direction, not a cap."""
    cfg = S.SyntheticConfig(noise_p=0.0, outlier_p=0.0, families={"smooth": 1.0})
    d = S.generate(600, seed=11, config=cfg)
    x = d.patches - d.patches.mean(1, keepdims=True)
    _, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", x, x))
    normal = np.abs(vec[:, :, 0])  # sign-free
    hist = np.histogram(normal[:, 2], bins=4, range=(0, 1))[0]
    assert hist.min() > 0.15 * len(d)  # uniform directions: |n_z| is uniform on [0, 1]


def test_resample_patch_padding_and_subsample():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(3, 300, 3))
    valid = np.zeros((3, 300), bool)
    valid[0, :20] = True  # short: padded
    valid[1, :20] = True
    valid[2, :] = True  # long: farthest-point subsample
    out, count = S.resample_patch(
        pts,
        valid,
        rng,
        k=K,
        fps=np.array([False, False, True]),
        centroid_pad=np.array([True, False, False]),
    )
    assert out.shape == (3, K, 3)
    np.testing.assert_array_equal(count, [20, 20, 300])
    centre = pts[0, :20].mean(0)
    assert np.sum(np.all(np.isclose(out[0], centre), axis=1)) == K - 20
    assert {tuple(p) for p in out[1]} <= {tuple(p) for p in pts[1, :20]}  # duplicates only
    assert len({tuple(p) for p in out[2]}) == K  # distinct points
    # farthest-point spreads wider than a random subset would
    rnd, _ = S.resample_patch(pts[2:], valid[2:], rng, k=K)
    spread = lambda a: np.linalg.norm(a - a.mean(0), axis=1).mean()  # noqa: E731
    assert spread(out[2]) > spread(rnd[0])
    with pytest.raises(ValueError, match="at least one"):
        S.resample_patch(pts, np.zeros((3, 300), bool), rng, k=K)


def test_unknown_family():
    with pytest.raises(ValueError, match="unknown family"):
        S.generate(4, family="torus")
