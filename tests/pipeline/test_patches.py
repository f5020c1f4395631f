"""The resampling rule: subsample, centroid padding (low sigma), duplication (high)."""

import numpy as np
from scipy.spatial import cKDTree

from pipeline.patches import build_patches, hashed_uniform, resample_columns
from pipeline.queries import gather_neighbours


def _setup(n_points, radius=0.1):
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.5, 0.5, (n_points, 2)), np.zeros(n_points)]
    q = np.array([[0.0, 0.0, 0.01], [0.2, 0.1, 0.0]])
    nb = gather_neighbours(cKDTree(pts), q, radius=radius, k=512)
    return pts, q, nb


def test_centroid_padding_where_sigma_is_low():
    pts, q, nb = _setup(300)
    patches, counts = build_patches(pts, nb, 0.1, k=128, duplicate=False)
    assert (counts < 128).all() and (counts >= 6).all()
    for m in range(2):
        own = pts[nb.index[m, : counts[m]]].astype(np.float32)
        np.testing.assert_allclose(patches[m, : counts[m]], own)
        np.testing.assert_allclose(
            patches[m, counts[m] :], np.broadcast_to(own.mean(0), (128 - counts[m], 3)), atol=1e-6
        )


def test_duplication_where_sigma_is_high():
    pts, q, nb = _setup(300)
    patches, counts = build_patches(pts, nb, 0.1, k=128, duplicate=np.array([True, True]))
    for m in range(2):
        c = counts[m]
        own = pts[nb.index[m, :c]].astype(np.float32)
        np.testing.assert_allclose(patches[m], own[np.arange(128) % c])


def test_random_subsample_when_too_many():
    pts, q, nb = _setup(20000)
    patches, counts = build_patches(pts, nb, 0.1, k=128, rng=np.random.default_rng(5))
    assert (counts > 128).all()
    for m in range(2):
        ids = nb.index[m, : counts[m]]
        chosen = {tuple(p) for p in patches[m]}
        assert len(chosen) == 128  # distinct points
        assert chosen <= {tuple(p) for p in pts[ids].astype(np.float32)}  # within the radius
    again, _ = build_patches(pts, nb, 0.1, k=128, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(patches, again)  # seeded


def test_min_points_beyond_a_small_radius_and_empty_lists():
    pts, q, nb = _setup(300)
    patches, counts = build_patches(pts, nb, 1e-6, k=16, min_points=6)
    np.testing.assert_array_equal(counts, 6)
    far = gather_neighbours(cKDTree(pts), np.array([[5.0, 5, 5]]), radius=0.1)
    p, c = build_patches(pts, far, 0.1, k=16)
    assert c[0] == 0 and not p.any()


def test_columns_rule():
    cols, cen = resample_columns(
        np.array([3, 3, 5]),
        k=6,
        duplicate=np.array([False, True, False]),
        rng=np.random.default_rng(0),
    )
    np.testing.assert_array_equal(cols[1], [0, 1, 2, 0, 1, 2])
    np.testing.assert_array_equal(cen[0], [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(cen[2], [0, 0, 0, 0, 0, 1])
    assert not cen[1].any()


def test_site_keys_fix_the_subset_whatever_the_batch():
    """Two tiles see a site among different other queries and with the points at
    other indices: with the same site key and the same points they build the
    same patch."""
    pts, q, nb = _setup(20000)
    keys = np.array([11, 12], dtype=np.uint64)
    a, ca = build_patches(pts, nb, 0.1, k=128, site_keys=keys)
    assert (ca > 128).all()
    # the other tile: points shuffled, the site alone in its batch
    perm = np.random.default_rng(5).permutation(len(pts))
    nb2 = gather_neighbours(cKDTree(pts[perm]), q[1:], radius=0.1, k=512)
    b, _ = build_patches(pts[perm], nb2, 0.1, k=128, site_keys=keys[1:])
    np.testing.assert_array_equal(a[1], b[0])
    c, _ = build_patches(pts, nb, 0.1, k=128, site_keys=np.array([11, 99], dtype=np.uint64))
    np.testing.assert_array_equal(a[0], c[0])
    assert not np.array_equal(a[1], c[1])  # another key, another subset


def test_hashed_uniform_is_uniform():
    u = hashed_uniform(np.arange(2000, dtype=np.uint64), 64)
    assert u.min() >= 0 and u.max() < 1
    assert abs(u.mean() - 0.5) < 0.01 and abs(u.var() - 1 / 12) < 0.002
    assert abs(np.corrcoef(u[:, 0], u[:, 1])[0, 1]) < 0.06
