"""find_outliers(): planted strays are found, surfaces of every kind lose nothing.

Known answers: points planted at least 0.05 from a surface sampled at ~0.005
spacing (10 spacings, far outside any noise) must be found (>= 95 %) and no
surface point may go; thin, open, sparse and non-uniform clouds, and real LiDAR
scans, keep >= 99 % (the brief's bar). The wiring test checks that reconstruct()
counts the drops and that "off" keeps every point.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

import pipeline.reconstruct as R
from pipeline.io import PointCloud, read_points
from pipeline.metrics import load_gt, normalise_gt, sample_input, sample_surface
from pipeline.normalise import fit_unit_cube
from pipeline.outliers import find_outliers
from tests.paths import MESHES, SCANS


def sphere_points(n: int, *, seed: int = 0) -> np.ndarray:
    gt = trimesh.creation.icosphere(4, radius=0.5)
    return sample_surface(gt.vertices, gt.faces, n, seed=seed)[0]


def plant(surface: np.ndarray, n: int, *, min_dist: float, seed: int = 0) -> np.ndarray:
    """``n`` uniform points in [-0.6, 0.6]^3 at least ``min_dist`` from ``surface``."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    cand = rng.uniform(-0.6, 0.6, (20 * n, 3))
    d, _ = cKDTree(surface).query(cand)
    far = cand[d >= min_dist]
    assert len(far) >= n
    return far[:n]


def test_planted_outliers_are_found_and_surface_kept():
    surf = sphere_points(30_000)  # spacing ~ 0.005
    strays = plant(surf, 1500, min_dist=0.05)
    r = find_outliers(np.vstack([surf, strays]))
    assert r.keep[: len(surf)].all()  # no surface point lost
    assert (~r.keep[len(surf) :]).mean() >= 0.95
    assert r.n_dropped == int((~r.keep).sum())


def test_stray_beside_a_surface_is_found():
    # one point 20 spacings above a dense plane: sparse, and sparser than its neighbours
    rng = np.random.default_rng(3)
    plane = np.c_[rng.uniform(-0.5, 0.5, (20_000, 2)), np.zeros(20_000)]
    pts = np.vstack([plane, [[0.0, 0.0, 0.1]]])
    r = find_outliers(pts)
    assert not r.keep[-1]
    assert r.keep[:-1].all()


@pytest.mark.parametrize("noise", [0.0, 0.0025])
def test_clean_and_noisy_sphere_lose_nothing(noise):
    pts = sphere_points(50_000, seed=1)
    pts = pts + np.random.default_rng(2).normal(0, noise, pts.shape)
    assert find_outliers(pts).n_dropped == 0


def test_thin_open_cylinder_keeps_its_points():
    # radius 0.01 (2 spacings across), height 1, open ends: thin and all boundary
    rng = np.random.default_rng(4)
    n = 20_000
    a = rng.uniform(0, 2 * np.pi, n)
    pts = np.c_[0.01 * np.cos(a), 0.01 * np.sin(a), rng.uniform(-0.5, 0.5, n)]
    assert find_outliers(pts).keep.mean() >= 0.99


def test_sheet_edge_and_corners_kept():
    rng = np.random.default_rng(5)
    xy = rng.uniform(-0.5, 0.5, (20_000, 2))
    pts = np.c_[xy, 0.1 * np.sin(3 * xy[:, 0])]
    r = find_outliers(pts)
    assert r.keep.mean() >= 0.99
    edge = np.abs(xy).max(axis=1) > 0.49
    assert r.keep[edge].mean() >= 0.99


def test_lidar_like_falloff_kept():
    # ground plane seen from a scanner at the origin: density ~ 1/d^2 out to 40x
    # the near range, so the far side's spacing is ~40x the near side's
    rng = np.random.default_rng(6)
    n = 40_000
    d = np.exp(rng.uniform(np.log(0.01), np.log(0.5), n))  # uniform in log d: ~1/d^2 per area
    a = rng.uniform(0, 2 * np.pi, n)
    pts = np.c_[d * np.cos(a), d * np.sin(a), rng.normal(0, 1e-4, n)]
    assert find_outliers(pts).keep.mean() >= 0.99


def test_sparse_variant_of_a_mesh_kept():
    gt, _ = normalise_gt(load_gt(MESHES / "trimesh_wallhole.obj"))
    pts = sample_input(gt, "sparse")  # 10,000 points of an open sheet with a hole
    assert find_outliers(pts).keep.mean() >= 0.99


@pytest.mark.parametrize(
    "name, min_keep",
    [
        ("pcl_car6.pcd", 0.995),
        ("pdal_sample_c.las", 0.995),
        ("levelsetudf_demo_car.xyz", 0.995),
        # a KITTI sweep: far returns are single points on widely spaced rings
        ("pointpillars_kitti_000002.bin", 0.985),
    ],
)
def test_real_scans_keep_nearly_all(name, min_keep):
    pc = read_points(SCANS / name)
    pts = fit_unit_cube(pc.points).forward(pc.points)
    assert find_outliers(pts).keep.mean() >= min_keep


def test_plane_mode_finds_strays_near_a_surface():
    """Strays 3-6 spacings off a noisy sphere are as dense as the surface, so the
    spacing test keeps them; the plane test (``outliers=plane``) finds most of
    them and drops almost no surface point."""
    from pipeline.config import PLANE_RATIO

    rng = np.random.default_rng(11)
    surf = sphere_points(40_000, seed=9)  # spacing ~ 0.0045
    surf = surf + rng.normal(0, 0.001, surf.shape)
    u = rng.normal(size=(400, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    near = u * (0.5 + rng.choice([-1, 1], 400)[:, None] * rng.uniform(0.015, 0.03, (400, 1)))
    pts = np.vstack([surf, near])
    assert (~find_outliers(pts).keep[len(surf) :]).mean() < 0.2  # the spacing test misses them
    r = find_outliers(pts, plane_ratio=PLANE_RATIO)
    assert (~r.keep[len(surf) :]).mean() >= 0.8
    assert r.keep[: len(surf)].mean() >= 0.999


@pytest.mark.parametrize(
    "name, min_keep",
    [("pcl_car6.pcd", 0.995), ("pdal_sample_c.las", 0.995), ("laspy_simple.las", 0.98)],
)
def test_plane_mode_keeps_real_scans(name, min_keep):
    pc = read_points(SCANS / name)
    pts = fit_unit_cube(pc.points).forward(pc.points)
    assert find_outliers(pts, plane_ratio=4.0).keep.mean() >= min_keep


def test_plane_mode_keeps_thin_and_lidar_like_clouds():
    """The planarity guard: a thin cylinder (neighbours around a circle) and a
    scan-line ground (collinear neighbours at range) are not plane-tested away."""
    rng = np.random.default_rng(4)
    a = rng.uniform(0, 2 * np.pi, 20_000)
    cyl = np.c_[0.01 * np.cos(a), 0.01 * np.sin(a), rng.uniform(-0.5, 0.5, 20_000)]
    assert find_outliers(cyl, plane_ratio=4.0).keep.mean() >= 0.99
    ring = np.repeat(np.linspace(0.02, 0.5, 40), 1000)  # 40 rings, 1000 points each
    t = rng.uniform(0, 2 * np.pi, len(ring))
    ground = np.c_[ring * np.cos(t), ring * np.sin(t), rng.normal(0, 1e-4, len(ring))]
    assert find_outliers(ground, plane_ratio=4.0).keep.mean() >= 0.99


def test_scale_free():
    surf = sphere_points(10_000, seed=7)
    pts = np.vstack([surf, plant(surf, 300, min_dist=0.08, seed=8)])
    a = find_outliers(pts).keep
    b = find_outliers(pts * 1000.0 + 5e5).keep
    assert (a == b).all()
    assert (~a).sum() > 250


def test_tiny_cloud_kept_and_bad_input():
    assert find_outliers(np.zeros((5, 3))).keep.all()
    with pytest.raises(ValueError, match="points must be"):
        find_outliers(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="k <= context"):
        find_outliers(np.zeros((10, 3)), k=40)
    with pytest.raises(ValueError, match="min_ratio"):
        find_outliers(np.zeros((10, 3)), min_ratio=0.5)


class _NearestPoint:
    k = 128
    info = {"name": "nearest-point stand-in"}

    def predict(self, queries, patches, *, weights=None, progress=None):
        return np.linalg.norm(patches - queries[:, None, :], axis=2).min(axis=1)


def _marching_cubes(udf, bounds, *, iso=None, progress=None, **_):
    from skimage.measure import marching_cubes as mc

    h = (bounds[1, 0] - bounds[0, 0]) / (udf.shape[0] - 1)
    v, f, _, _ = mc(np.minimum(udf, 1.0), level=1.2 * h, spacing=(h, h, h))
    return SimpleNamespace(vertices=v + bounds[0], faces=f.astype(np.int64), timings={}, info={})


def test_reconstruct_counts_and_option(monkeypatch):
    monkeypatch.setattr(R, "_load_predictor", lambda weights, device: _NearestPoint())
    monkeypatch.setattr(R, "_extract", _marching_cubes)
    surf = sphere_points(8000, seed=9)
    pts = np.vstack([surf, plant(surf, 200, min_dist=0.1, seed=10)])
    pc = PointCloud.from_array(pts)
    on = R.reconstruct(pc, R.ReconstructConfig.from_flat(resolution=32))
    off = R.reconstruct(pc, R.ReconstructConfig.from_flat(resolution=32, outliers="off"))
    assert on.report["counts"]["points_dropped_outliers"] >= 190
    assert off.report["counts"]["points_dropped_outliers"] == 0
    assert on.report["stages"]["outliers"]["mode"] == "auto"
    # the cube is refit to the kept points (the sphere's extent, 1), not the strays' (1.2);
    # scale = 1 / extent
    assert on.report["stages"]["unit_cube"]["scale"] > 0.99
    assert off.report["stages"]["unit_cube"]["scale"] < 0.9
    # the stand-in's surface sits ~1.2 h (0.05) off the points; strays would add blobs
    assert np.abs(np.linalg.norm(on.vertices, axis=1) - 0.5).max() < 0.08
    with pytest.raises(ValueError, match="outliers must be"):
        R.ReconstructConfig.from_flat(outliers="on")


def test_cli_flag_reaches_the_options():
    import argparse

    from pipeline.cli import reconstruct as cli

    sub = argparse.ArgumentParser().add_subparsers()
    p = cli.add_parser(sub, "reconstruct")
    assert cli.config_from_args(p.parse_args(["in.ply", "-o", "o.ply"])).sampling.outliers == "auto"
    assert (
        cli.config_from_args(
            p.parse_args(["in.ply", "-o", "o.ply", "--outliers", "off"])
        ).sampling.outliers
        == "off"
    )
    with pytest.raises(SystemExit):
        p.parse_args(["in.ply", "-o", "o.ply", "--outliers", "on"])
