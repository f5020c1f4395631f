"""Known-answer tests of the EVAL.md metrics (pipeline.metrics)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.integrate import quad

from pipeline.metrics import (
    load_gt,
    mesh_metrics,
    normalise_gt,
    point_triangle_distance,
    points_to_mesh,
    points_to_mesh_distance,
    sample_input,
    sampling_floor,
    scan_metrics,
    scan_spacing,
)
from tests.paths import MESHES

M = 100_000


def _expected_nn(h: float, area: float) -> tuple[float, float]:
    """E[d] and E[d^2] from a point to the nearest of M uniform samples on a
    surface of ``area`` lying at normal offset ``h`` (2-D Poisson process:
    tangential r^2 ~ Exp(pi rho))."""
    lam = np.pi * M / area
    e1 = quad(lambda y: np.sqrt(h * h + y / lam) * np.exp(-y), 0, np.inf)[0]
    return e1, h * h + 1 / lam


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=5)


def test_identical_meshes_score_the_floor(sphere):
    got = mesh_metrics(sphere, sphere)
    e1, e2 = _expected_nn(0.0, 4 * np.pi)
    assert not got["failed"]
    assert got["cd"] == pytest.approx(e1 * 100, rel=0.02)  # 0.56 on a unit sphere
    assert got["cd_l2"] == pytest.approx(e2 * 1e4, rel=0.03)
    assert got["f1_0.01"] > 0.9
    assert got["nc"] > 0.999
    # a perfect reconstruction scores exactly the sampling floor (seeds 1 and 2)
    assert got == sampling_floor(sphere)


def test_sphere_against_radius_1_01(sphere):
    big = sphere.copy()
    big.vertices = big.vertices * 1.01
    got = mesh_metrics(big, sphere)
    a1, a2 = _expected_nn(0.01, 4 * np.pi)  # recon samples -> GT samples
    b1, b2 = _expected_nn(0.01, 4 * np.pi * 1.01**2)  # GT samples -> recon samples
    assert got["cd"] == pytest.approx((a1 + b1) / 2 * 100, rel=0.02)  # ~1.17
    assert got["cd_l2"] == pytest.approx((a2 + b2) / 2 * 1e4, rel=0.03)
    assert got["f1_0.005"] == 0.0  # every sample is >= 0.01 from the other surface
    assert got["f1_0.01"] < 0.01
    assert got["nc"] > 0.999


def test_offset_half_the_surface_halves_recall():
    """A plane shifted beyond both thresholds on one half: P = R = 0.5."""
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    gt = trimesh.Trimesh(
        np.vstack([v, v + [1, 0, 0]]), [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], process=False
    )
    rec = gt.copy()
    rec.vertices[4:, 2] += 0.05  # beyond both thresholds; small keeps the k-d search short
    got = mesh_metrics(rec, gt)
    assert got["f1_0.01"] == pytest.approx(0.5, abs=0.01)
    assert got["nc"] > 0.99


@pytest.mark.parametrize("recon", [None, trimesh.Trimesh()])
def test_empty_reconstruction_fails(sphere, recon):
    got = mesh_metrics(recon, sphere)
    assert got == {
        "cd": float("inf"),
        "cd_l2": float("inf"),
        "f1_0.005": 0.0,
        "f1_0.01": 0.0,
        "nc": 0.0,
        "failed": True,
    }


def test_normalise_gt_drops_back_to_back_duplicates():
    box = trimesh.creation.box(extents=(2.0, 4.0, 1.0))
    box.apply_translation([10.0, -3.0, 5.0])
    # every face twice, the copy reversed, on unmerged vertex copies
    v = np.vstack([box.vertices, box.vertices])
    f = np.vstack([box.faces, box.faces[:, ::-1] + len(box.vertices)])
    doubled = trimesh.Trimesh(v, f, process=False)
    got, transform = normalise_gt(doubled)
    assert len(got.faces) == len(box.faces)
    assert len(got.vertices) == 8
    assert np.allclose(got.bounds, [[-0.25, -0.5, -0.125], [0.25, 0.5, 0.125]])
    mapped = trimesh.transform_points(box.vertices, transform)
    assert np.allclose(np.sort(mapped, axis=0), np.sort(got.vertices, axis=0))


def test_normalise_gt_concatenates_scenes():
    a = trimesh.creation.box(extents=(1, 1, 1))
    b = trimesh.creation.box(extents=(1, 1, 1))
    b.apply_translation([3, 0, 0])
    got, _ = normalise_gt(trimesh.Scene([a, b]))
    assert len(got.faces) == 24
    assert np.allclose(got.bounds[:, 0], [-0.5, 0.5])


def test_normalise_gt_rejects_empty():
    with pytest.raises(ValueError, match="empty"):
        normalise_gt(trimesh.Trimesh())


def test_real_gt_loads_and_fits_unit_cube():
    gt, _ = normalise_gt(load_gt(MESHES / "fandisk.obj"))
    assert np.isclose(np.ptp(gt.vertices, axis=0).max(), 1.0)
    assert np.allclose(gt.bounds.sum(axis=0), 0.0)
    floor = sampling_floor(gt)
    assert 0.1 < floor["cd"] < 0.3 and floor["f1_0.005"] > 0.95  # EVAL.md's stated range


def test_sample_input_variants(sphere):
    gt, _ = normalise_gt(sphere)
    clean = sample_input(gt, "clean")
    noisy = sample_input(gt, "noisy")
    outl = sample_input(gt, "outliers")
    sparse = sample_input(gt, "sparse")
    assert clean.shape == noisy.shape == outl.shape == (50_000, 3)
    assert sparse.shape == (10_000, 3)
    assert np.array_equal(clean, sample_input(gt, "clean"))  # fixed seed
    assert np.std(noisy - clean) == pytest.approx(0.0025, rel=0.02)
    moved = np.linalg.norm(outl - noisy, axis=1) > 0
    assert moved.sum() == 5_000
    assert np.abs(outl).max() <= 0.52
    r = np.linalg.norm(clean, axis=1)
    assert np.allclose(r, 0.5, atol=1e-3)  # on the (faceted) sphere of diameter 1
    with pytest.raises(ValueError, match="unknown variant"):
        sample_input(gt, "dense")


def test_points_to_mesh_distance_on_a_shell(sphere):
    rng = np.random.default_rng(0)
    d = rng.normal(size=(20_000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = d * (1 + rng.uniform(-0.05, 0.05, (len(d), 1)))
    exact = trimesh.proximity.closest_point(sphere, p)[1]
    got = points_to_mesh_distance(p, sphere)
    assert got["mean"] == pytest.approx(exact.mean(), rel=1e-6)
    assert got["p95"] == pytest.approx(np.percentile(exact, 95), rel=1e-6)
    assert got["mean"] <= exact.mean() + 1e-12  # exact: never above trimesh's search
    assert points_to_mesh_distance(p, trimesh.Trimesh())["mean"] == float("inf")


# ---------------------------------------------------------------- scan metrics (issue 13)

TRI = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])


@pytest.mark.parametrize(
    ("point", "want"),
    [
        ((0.2, 0.2, 0.5), 0.5),  # face region: straight down onto the face
        ((0.25, 0.25, -2.0), 2.0),  # face region, from below
        ((-1.0, -1.0, 0.0), np.sqrt(2)),  # vertex region of (0, 0, 0)
        ((2.0, -1.0, 1.0), np.sqrt(3)),  # vertex region of (1, 0, 0)
        ((0.5, -1.0, 1.0), np.sqrt(2)),  # edge y = 0: closest (0.5, 0, 0)
        ((1.0, 1.0, 0.0), np.sqrt(0.5)),  # hypotenuse: closest (0.5, 0.5, 0)
        ((-3.0, 0.5, 4.0), 5.0),  # edge x = 0: closest (0, 0.5, 0)
        ((0.3, 0.3, 0.0), 0.0),  # on the face
    ],
)
def test_point_triangle_distance_by_region(point, want):
    got = point_triangle_distance(np.array([point]), TRI[None])
    assert got[0] == pytest.approx(want, abs=1e-12)


def test_points_to_mesh_is_exact_against_brute_force():
    """Every face tried for every point; includes a big face beside small ones,
    where the nearest centroid is a poor guess."""
    rng = np.random.default_rng(3)
    small = trimesh.creation.icosphere(subdivisions=2)
    big = np.array([[-3.0, -3, 1.2], [3, -3, 1.2], [0, 3, 1.2]])
    v = np.vstack([small.vertices, big])
    f = np.vstack([small.faces, [[len(small.vertices) + i for i in range(3)]]])
    p = rng.uniform(-2, 2, (400, 3))
    tri = v[f]
    brute = point_triangle_distance(
        np.repeat(p, len(f), axis=0), np.tile(tri, (len(p), 1, 1))
    ).reshape(len(p), len(f))
    np.testing.assert_allclose(points_to_mesh(p, v, f), brute.min(axis=1), rtol=0, atol=1e-12)
    assert np.isinf(points_to_mesh(p, v, np.zeros((0, 3), int))).all()


def _plane(n: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The unit square z = 0 as an n x n grid of quads (2 triangles each)."""
    g = np.linspace(0, 1, n + 1)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    v = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], axis=1)
    i = np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]
    a, b, c, d = i.ravel(), i.ravel() + n + 1, i.ravel() + n + 2, i.ravel() + 1
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _grid_points(h: float, x_max: float = 1.0) -> np.ndarray:
    """A square grid of spacing h on the plane (cell centres, so inside the square)."""
    xs = np.arange(h / 2, x_max, h)
    ys = np.arange(h / 2, 1.0, h)
    xx, yy = np.meshgrid(xs, ys, indexing="ij")
    return np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], axis=1)


H = 0.01  # grid spacing: its 4th nearest neighbour is at exactly H


def test_scan_spacing_is_the_4th_neighbour_and_ignores_duplicate_pairs():
    p = _grid_points(H)
    assert scan_spacing(p) == pytest.approx(H, rel=1e-9)
    # every point doubled 1e-6 away (overlapping strips): the 1st neighbour
    # collapses, the 4th is still H
    twin = np.vstack([p, p + [1e-6, 0, 0]])
    assert scan_spacing(twin) == pytest.approx(H, rel=1e-3)


def test_points_on_the_plane_cover_it_and_it_is_precise():
    v, f = _plane()
    got = scan_metrics(_grid_points(H), v, f)
    assert got["spacing"] == pytest.approx(H)
    assert got["coverage@2"] == 1.0 and got["coverage@4"] == 1.0
    assert got["precision@2"] == 1.0 and got["precision@4"] == 1.0
    assert got["p95_over_s"] == pytest.approx(0.0, abs=1e-9)
    assert got["faces"] == 8 and got["area"] == pytest.approx(1.0)
    assert got["samples"] == 200_000  # 20 per s^2 of area = 200k > the 100k floor
    assert not got["failed"]


def test_points_on_half_the_plane_make_half_the_area_precise():
    """Points on x < 0.5 only: the area within k·s of them is x < 0.5 + k·s
    (less the last half-cell), so precision@k = 0.5 + k·s within sampling noise."""
    v, f = _plane()
    got = scan_metrics(_grid_points(H, x_max=0.5), v, f)
    assert got["coverage@2"] == 1.0
    for k in (2, 4):
        want = 0.5 - H / 2 + k * H  # the band beyond the last column, x = 0.495
        assert got[f"precision@{k}"] == pytest.approx(want, abs=0.005)


def test_points_3s_off_the_mesh_are_covered_at_4_not_2():
    v, f = _plane()
    p = _grid_points(H) + [0, 0, 3 * H]
    got = scan_metrics(p, v, f)
    assert got["coverage@2"] == 0.0
    assert got["coverage@4"] == 1.0
    assert got["p95_over_s"] == pytest.approx(3.0, rel=1e-6)
    assert got["precision@2"] == 0.0 and got["precision@4"] == 1.0


@pytest.mark.parametrize("faces", [None, np.zeros((0, 3), int)])
def test_scan_metrics_of_no_mesh_is_a_failure(faces):
    got = scan_metrics(_grid_points(0.1), None if faces is None else np.zeros((0, 3)), faces)
    assert got["failed"] and got["coverage@2"] == 0.0 and got["precision@4"] == 0.0
    assert got["p95_over_s"] == float("inf")
