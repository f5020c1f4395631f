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
    assert np.mean(d <= 2 * scan_spacing(pts)) >= 0.9  # the pole is there
    # the pieces of its faces above the ground
    up = mesh.submesh([np.flatnonzero(mesh.triangles_center[:, 2] > 0.3)], append=True)
    return len(up.split(only_watertight=False))


def test_thin_pole_two_spacings_across_survives_as_one_component():
    pts, pole = _pole_scene()
    res, _ = _run(pts)
    assert _pole_pieces(res, pts, pole) == 1


def test_whole_imbalance_keeps_the_lidar_weights_pole_in_one_piece():
    """With ``losf_lidar3.pt`` the pole's min-cut is badly unbalanced (0.48) and
    the restore of supported faces leaves it in two pieces; keeping a sausage
    whose best cut is that unbalanced whole (``whole_imbalance``) joins them."""
    pts, pole = _pole_scene()
    w = "pipeline/udf/weights/losf_lidar3.pt"
    pieces = {}
    for wi in (None, 0.4):
        cfg = ReconstructConfig.from_flat(CFG.to_flat(), weights=w, whole_imbalance=wi)
        res = reconstruct(PointCloud.from_array(pts), cfg)
        pieces[wi] = _pole_pieces(res, pts, pole)
    assert pieces == {None: 2, 0.4: 1}
