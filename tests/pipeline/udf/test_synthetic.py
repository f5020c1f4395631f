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
    clean = d.noise == 0
    # a clean point within r of the query lies on the surface: the surface is within r
    assert np.all(d.udf >= 0) and np.all(d.udf[clean] <= R * 1.01) and np.all(d.udf <= 2 * R)
    # patch points lie within r of the query, up to noise and outliers (also in the ball)
    dist = np.linalg.norm(d.patches - d.queries[:, None], axis=-1)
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


# ----------------------------------------------------------------------------- LiDAR-like families
def _dense_dist(q, surf):
    """Distance from queries (m, 3) to a dense sample (s, 3) of a surface."""
    from scipy.spatial import cKDTree

    return cKDTree(surf).query(q)[0]


def _tube_samples(a, u, rho, t0, t1, n_ang=720, n_ax=400):
    u = np.asarray(u, float) / np.linalg.norm(u)
    e1 = np.cross(u, [1.0, 0.3, 0.1])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    th, t = np.meshgrid(np.linspace(0, 2 * np.pi, n_ang), np.linspace(t0, t1, n_ax))
    return (
        np.asarray(a)
        + rho * (np.cos(th)[..., None] * e1 + np.sin(th)[..., None] * e2)
        + t[..., None] * u
    ).reshape(-1, 3)


def test_tube_and_holed_plane_distances_match_dense_sampling():
    """The closed forms of a thin pole standing on the ground (a tube, a plane
    without the pole's disc) against the nearest of ~300k samples of the surface."""
    rng = np.random.default_rng(3)
    rho = 0.04 * R
    q = rng.uniform(-R, R, (400, 3)) + [0, 0, 0.5 * R]
    tube = S._Tube([0, 0, 0], [0, 0, 1], rho, 0, 2 * R)
    ground = S._HoledPlane(0, 0, rho, 4 * R)
    exact = np.minimum(tube.dist(q), ground.dist(q))
    g = np.linspace(-3 * R, 3 * R, 601)
    gx, gy = np.meshgrid(g, g)
    plane = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    plane = plane[np.hypot(plane[:, 0], plane[:, 1]) >= rho]
    ring = np.stack(
        [
            rho * np.cos(np.linspace(0, 2 * np.pi, 720)),
            rho * np.sin(np.linspace(0, 2 * np.pi, 720)),
            np.zeros(720),
        ],
        1,
    )
    surf = np.concatenate([plane, ring, _tube_samples([0, 0, 0], [0, 0, 1], rho, 0, 2 * R)])
    dense = _dense_dist(q, surf)
    assert np.all(exact <= dense + 1e-9)  # never above a sampled distance
    assert np.abs(exact - dense).max() < 0.01 * R  # sampling step 0.01 r


def test_tilted_tube_and_box_corner_distances_match_dense_sampling():
    rng = np.random.default_rng(4)
    q = rng.uniform(-R, R, (400, 3))
    u = rng.normal(size=3)
    tube = S._Tube([0.1 * R, 0, 0], u, 0.1 * R, -3 * R, 3 * R)
    dense = _dense_dist(q, _tube_samples([0.1 * R, 0, 0], u, 0.1 * R, -3 * R, 3 * R, 1440, 1200))
    np.testing.assert_allclose(tube.dist(q), dense, atol=0.006 * R)
    # box corner on the ground: footprint x, y >= 0, height 0.5 r
    prims, _, _, _, _ = _box_corner_scene()
    exact = np.min([p.dist(q) for p in prims], axis=0)
    t = np.linspace(-3 * R, 3 * R, 601)
    a, b = np.meshgrid(t, t)
    a, b = a.ravel(), b.ravel()
    h = 0.5 * R
    hz = np.linspace(0, h, 51)
    c, z = np.meshgrid(t[t >= 0], hz)
    parts = [
        np.stack([a, b, 0 * a], 1)[(a < 0) | (b < 0)],  # ground outside the footprint
        np.stack([0 * c.ravel(), c.ravel(), z.ravel()], 1),  # wall x = 0
        np.stack([c.ravel(), 0 * c.ravel(), z.ravel()], 1),  # wall y = 0
        np.stack([a, b, 0 * a + h], 1)[(a >= 0) & (b >= 0)],  # roof
    ]
    dense = _dense_dist(q, np.concatenate(parts))
    assert np.all(exact <= dense + 1e-9) and np.abs(exact - dense).max() < 0.01 * R


def _box_corner_scene():
    class Fixed:  # ground_object draws kind 1 (corner), height 0.5 r, z0 0
        def __init__(self):
            self.rng = np.random.default_rng(0)

        def integers(self, lo, hi):
            return 1

        def uniform(self, lo, hi, size=None):
            return 0.5 * R / R if hi > 2 else 0.0

        def random(self):
            return 0.5

    prims, centre, elev, az, up = S._lidar_scene("ground_object", 0.1 * R, Fixed(), R)
    assert len(prims) == 5 and prims[-1].lo[2] == 0.5 * R
    return prims, centre, elev, az, up


def test_ray_hits_lie_on_the_surfaces_and_scan_lines_are_spaced():
    """First hits of the simulated scanner are on the surface (UDF 0); on a plane with
    rings, the rows are ``ratio`` times farther apart than the points along them."""
    rng = np.random.default_rng(5)
    scenes = [
        [S._Rect([-8 * R, -8 * R, 0], [8 * R, 8 * R, 0])],
        [S._Quadric(15.0, -10.0, 3 * R, R)],
        list(_box_corner_scene()[0]),
        [S._HoledPlane(0, 0, 0.05 * R, 8 * R), S._Tube([0, 0, 0], [0, 0, 1], 0.05 * R, 0, 8 * R)],
    ]
    for prims in scenes:
        sensor = np.array([-6 * R, -2 * R, 3 * R])
        p, rng_t = S._scan(prims, sensor, np.zeros(3), np.array([0, 0, 1.0]), 0.05 * R, 5.0, R, rng)
        assert len(p) > 50
        assert np.min([pr.dist(p) for pr in prims], axis=0).max() < 2e-4 * R  # quadric: < 1e-4 r
        np.testing.assert_allclose(np.linalg.norm(p - sensor, axis=1), rng_t)
    # rings on the ground: along-ring spacing s at the centre, rings ratio * s apart (times
    # the grazing stretch 1 / sin(elevation) across them)
    sensor = np.array([-20 * R, 0, 10 * R])
    s, ratio = 0.02 * R, 6.0
    p, _ = S._scan(scenes[0], sensor, np.zeros(3), np.array([0, 0, 1.0]), s, ratio, R, rng)
    near = p[np.linalg.norm(p, axis=1) < R]
    rad = np.linalg.norm(near[:, :2] - sensor[:2], axis=1)  # rings: circles about the sensor
    rings = np.unique(np.round(rad / R, 9)) * R  # one radius per ring
    across = np.median(np.diff(rings))
    along = np.median(np.sort(np.linalg.norm(near[:, None] - near[None], axis=-1), 1)[:, 1])
    stretch = 1 / np.sin(np.arctan2(10, 20))
    assert abs(along / s - 1) < 0.1
    assert abs(across / (ratio * s * stretch) - 1) < 0.15
    assert 3 <= across / along <= 10 * stretch


def test_noisy_scan_targets_are_clean_distances(monkeypatch):
    """With a plane scene and no final rotation, the UDF of every noisy patch is |q_z|
    (the clean plane), not the distance to its noisy points."""
    monkeypatch.setattr(
        S,
        "_lidar_scene",
        lambda name, s, rng, r: (
            [S._Rect([-8 * r, -8 * r, 0], [8 * r, 8 * r, 0])],
            np.zeros(3),
            (5.0, 60.0),
            (0.0, 360.0),
            True,
        ),
    )

    class Identity:
        @staticmethod
        def random(n, random_state=None):
            from scipy.spatial.transform import Rotation

            return Rotation.identity(n)

    monkeypatch.setattr(S, "Rotation", Identity)
    cfg = S.SyntheticConfig(outlier_p=0.0)
    cfg.scan.update(noise_p=1.0, noise_max=0.35)
    d = S.generate(300, seed=2, config=cfg, family="scan_lines")
    assert d.noise.max() > 0.3  # noise up to 0.35 r at the centre's range
    np.testing.assert_allclose(d.udf, np.abs(d.queries[:, 2]), atol=1e-7)
    noisy = d.noise > 0.2
    spread = np.abs(d.patches[noisy, :, 2]).mean(1)
    assert np.median(spread) > 0.05 * R  # the points are off the plane
    nearest = np.linalg.norm(d.patches - d.queries[:, None], axis=-1).min(1)
    assert np.mean(np.abs(nearest - d.udf)[noisy]) > 0.03 * R  # so not their distance


def test_lidar_mix_keeps_the_old_families():
    old = sum(S.LIDAR_MIX[f] for f in S.SHEET_FAMILIES)
    assert abs(sum(S.LIDAR_MIX.values()) - 1) < 1e-9 and 0.6 <= old <= 0.7
    assert set(S.SyntheticConfig().families) == set(S.SHEET_FAMILIES)  # default unchanged
    d = S.generate(400, seed=1, config=S.SyntheticConfig(families=S.LIDAR_MIX))
    assert set(np.unique(d.family)) == set(range(len(S.FAMILIES)))
    assert d.patches.shape == (400, K, 3)
    heavy = d.family == S.FAMILIES.index("noisy_sheets")
    assert np.all((d.noise[heavy] >= 0.1) & (d.noise[heavy] <= 0.35))


def test_two_sheet_gap_range_is_honoured_and_validated():
    """The parallel gap follows ``two_sheet_gap`` (the wide held-out set: 1-2 r apart,
    a thin plate thicker than the patch radius that the field must keep open)."""

    def parallel_gaps(cfg):
        groups, centre = S._make_sheets("two_sheet", 600, np.random.default_rng(5), cfg)
        ((idx, sheets),) = groups
        parallel = centre[idx, 2] > 0  # crossing sheets are centred at 0
        return sheets.shift[parallel, 1, 2] / cfg.r

    default = parallel_gaps(S.SyntheticConfig())
    assert default.min() >= 0.1 - 1e-9 and default.max() <= 1.0 + 1e-9
    _, wide_cfg = S.heldout_config("wide_gap")
    wide = parallel_gaps(wide_cfg)
    assert wide.min() >= 1.0 - 1e-9 and wide.max() <= 2.0 + 1e-9 and wide.max() > 1.8
    d = S.generate(200, seed=3, config=wide_cfg, family="two_sheet")
    assert d.patches.shape == (200, K, 3) and d.udf.max() > 0.5 * wide_cfg.r
    with pytest.raises(ValueError, match="two_sheet_gap"):
        S.SyntheticConfig(two_sheet_gap=(0.0, 1.0))
    with pytest.raises(ValueError, match="two_sheet_gap"):
        S.SyntheticConfig(two_sheet_gap=(2.0, 1.0))
