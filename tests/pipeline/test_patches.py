"""The resampling rule: subsample, centroid padding (low sigma), duplication (high)."""

import numpy as np
from scipy.spatial import cKDTree

from pipeline.patches import (
    build_patches,
    build_sets,
    grouped_sets,
    hashed_uniform,
    resample_columns,
    size_groups,
)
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


def _as_multiset(rows: np.ndarray) -> np.ndarray:
    return np.sort(np.ascontiguousarray(rows, dtype=np.float32).view("V12").ravel())


def _set_scene(*, seed: int, n_queries: int):
    """A noisy sheet, queries around it (the first out of reach), their lists,
    mixed radii (short, mid and > K-point lists) and padding rules."""
    rng = np.random.default_rng(seed)
    pts = np.c_[rng.uniform(-0.5, 0.5, (6000, 2)), 0.01 * rng.normal(size=6000)]
    q = np.c_[rng.uniform(-0.6, 0.6, (n_queries, 2)), rng.uniform(-0.05, 0.05, n_queries)]
    q[0] = [5.0, 5.0, 5.0]  # nothing in reach
    nb = gather_neighbours(cKDTree(pts), q, radius=0.08, k=256)
    radius = rng.choice([0.01, 0.03, 0.08], len(q))
    dup = rng.random(len(q)) < 0.5
    return pts, q, nb, radius, dup


def test_sets_expand_to_the_k_slot_patches():
    """build_sets is build_patches as weighted sets: every row expands (each slot
    repeated by its weight) to the same multiset of points, for centroid padding,
    duplication, lists longer than K (with the run's rng and with site keys) and
    an empty list; weights sum to K and the trailing slots copy slot 0 at weight 0."""
    pts, q, nb, radius, dup = _set_scene(seed=3, n_queries=400)
    for keys in (None, np.arange(len(q), dtype=np.uint64)):
        p, c1 = build_patches(pts, nb, radius, k=128, duplicate=dup, site_keys=keys)
        s, w, c2 = build_sets(pts, nb, radius, k=128, duplicate=dup, site_keys=keys)
        np.testing.assert_array_equal(c1, c2)
        assert c1[0] == 0 and (w[0] == 0).all()
        assert (c1 > 128).any() and (c1[1:] < 20).any()  # every rule is exercised
        ok = c1 > 0
        np.testing.assert_array_equal(w[ok].sum(axis=1), 128)
        for i in np.flatnonzero(ok):
            np.testing.assert_array_equal(
                _as_multiset(np.repeat(s[i], w[i].astype(int), axis=0)), _as_multiset(p[i])
            )
            tail = np.flatnonzero(w[i] > 0).max() + 1
            np.testing.assert_array_equal(s[i, tail:], np.broadcast_to(s[i, 0], s[i, tail:].shape))
    # a centroid-padded patch of c points is c + 1 slots; a duplicated one c
    short = np.flatnonzero(ok & (c1 < 100))
    used = (w > 0).sum(axis=1)
    np.testing.assert_array_equal(used[short], c1[short] + ~dup[short])


def test_size_groups_partition_rows_by_set_width():
    counts = np.array([5, 31, 32, 63, 64, 200, 1])
    groups = size_groups(counts, 128)
    assert [g.tolist() for g in groups] == [[0, 1, 6], [2, 3], [4, 5]]
    assert [g.tolist() for g in size_groups(counts, 16)] == [list(range(7))]


def test_grouped_sets_are_the_sets_of_their_rows():
    """grouped_sets: every query with a point in exactly one group, each group as
    wide as its widest set, each row the build_sets row cut to that width."""
    pts, q, nb, radius, dup = _set_scene(seed=4, n_queries=300)
    keys = np.arange(len(q), dtype=np.uint64)
    s, w, counts = build_sets(pts, nb, radius, k=128, duplicate=dup, site_keys=keys)
    seen = []
    groups = list(grouped_sets(pts, nb, radius, k=128, duplicate=dup, site_keys=keys))
    assert len(groups) > 1
    for rows, gs, gw in groups:
        width = gs.shape[1]
        assert (gw[:, -1] > 0).any() or width == 1
        np.testing.assert_array_equal(gs, s[rows, :width])
        np.testing.assert_array_equal(gw, w[rows, :width])
        assert (w[rows, width:] == 0).all()
        seen.append(rows)
    np.testing.assert_array_equal(np.sort(np.concatenate(seen)), np.flatnonzero(counts > 0))
