"""Scan-like clouds made here (issue 13): density steps, scan rings and thin poles are
meshed whole with the real network and extractor at the defaults (grid from the
data, capped at 128 here to keep the suite fast), scored with the scan metrics."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.config import ReconstructConfig
from pipeline.io import PointCloud
from pipeline.metrics import scan_metrics, scan_spacing
from pipeline.reconstruct import reconstruct

CFG = ReconstructConfig.from_flat(max_resolution=128, device="cpu")

pytestmark = pytest.mark.slow


def _run(points: np.ndarray):
    res = reconstruct(PointCloud.from_array(points), CFG)
    return res, scan_metrics(points, res.vertices, res.faces)


def test_density_step_of_four_between_two_halves_is_meshed_whole():
    rng = np.random.default_rng(0)
    dense = np.c_[rng.uniform(0, 5, (16_000, 1)), rng.uniform(0, 5, (16_000, 1))]
    thin = np.c_[rng.uniform(5, 10, (4_000, 1)), rng.uniform(0, 5, (4_000, 1))]
    xy = np.r_[dense, thin]
    pts = np.c_[xy, 0.1 * np.sin(xy[:, 0]) + 0.05 * np.cos(1.3 * xy[:, 1])]  # metres, gentle
    res, m = _run(pts)
    assert res.report["self_check"]["status"] == "ok"
    assert m["coverage@2"] >= 0.95, m
    s = scan_spacing(pts)
    _, d, _ = trimesh.proximity.closest_point(
        trimesh.Trimesh(res.vertices, res.faces, process=False), pts[xy[:, 0] > 5][:1500]
    )
    assert np.mean(d <= 2 * s) >= 0.95  # the thin half itself, not only on average


def test_ring_pattern_ground_is_meshed_whole():
    """A spinning-LiDAR sweep of flat ground: rings around the sensor, the spacing
    across rings 3-10 times the spacing along them."""
    along = 0.05
    radii = [2.0]
    while radii[-1] < 9.0:
        radii.append(radii[-1] + along * (3 + 7 * (radii[-1] - 2.0) / 7.0))
    rings = []
    for r in radii:
        t = np.arange(0, 2 * np.pi, along / r)
        rings.append(np.c_[r * np.cos(t), r * np.sin(t), np.zeros(len(t))])
    pts = np.concatenate(rings)
    pts = pts[(np.abs(pts[:, 0]) < 6) & (pts[:, 1] > 0)]  # a sector in front of the sensor
    res, m = _run(pts)
    assert m["coverage@2"] >= 0.95, m


def _pole_scene() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(2)
    s = 0.05
    g = np.arange(-1.5, 1.5, s)
    gx, gy = np.meshgrid(g, g)
    ground = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)] + rng.normal(0, 0.002, (gx.size, 3))
    radius = s  # 2 spacings across
    z = np.arange(0.05, 2.0, s / 2)
    t = np.linspace(0, 2 * np.pi, 7, endpoint=False)
    tz, zz = np.meshgrid(t, z)
    pole = np.c_[radius * np.cos(tz.ravel()), radius * np.sin(tz.ravel()), zz.ravel()]
    return np.r_[ground, pole], pole


def _pole_pieces(res, pts: np.ndarray, pole: np.ndarray) -> int:
    mesh = trimesh.Trimesh(res.vertices, res.faces, process=False)
    _, d, _ = trimesh.proximity.closest_point(mesh, pole)
    tol = 2 * scan_spacing(pts)
    assert np.mean(d <= tol) >= 0.9  # the pole is there
    # all the way up: every 10th of its height holds pole points on the mesh
    band = np.minimum((pole[:, 2] / 0.2).astype(int), 9)
    assert all(np.mean(d[band == b] <= tol) >= 0.8 for b in range(10))
    # the pieces of its faces above the ground
    up = mesh.submesh([np.flatnonzero(mesh.triangles_center[:, 2] > 0.3)], append=True)
    return len(up.split(only_watertight=False))


def test_thin_pole_two_spacings_across_survives_whole_height():
    """A pole 2 spacings across on a ground plane is meshed over its whole
    height. Its cover is thinner than the cut can split (best cut 0.40
    unbalanced with ``losf_lidar4.pt``), so the restore of supported faces puts
    the dropped side back: the pole is one tube plus, with these weights, an
    overlapping piece of the kept side over part of its height (2 pieces;
    whether it is 1 or 2 flips with float rounding, docs/udf.md), never
    broken into pieces that leave part of it bare."""
    pts, pole = _pole_scene()
    res, _ = _run(pts)
    assert _pole_pieces(res, pts, pole) <= 2
