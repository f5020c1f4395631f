"""Open3D peers reconstruct a sphere close to the sampling floor."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.evaluation.peers import ball_pivoting, mean_spacing, poisson
from pipeline.metrics import mesh_metrics, normalise_gt, sample_surface, sampling_floor

pytest.importorskip("open3d")


@pytest.fixture(scope="module")
def sphere():
    gt, _ = normalise_gt(trimesh.creation.icosphere(subdivisions=4))
    pts, _ = sample_surface(gt.vertices, gt.faces, 20_000, seed=0)
    return gt, pts


def test_mean_spacing_of_a_grid():
    g = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), [0.0], indexing="ij"), -1)
    assert mean_spacing(g.reshape(-1, 3) * 0.5) == pytest.approx(0.5)


@pytest.mark.parametrize("method", [poisson, ball_pivoting])
def test_peer_on_a_sphere(sphere, method):
    gt, pts = sphere
    res = method(pts)
    assert res.faces.shape[1] == 3 and len(res.faces) > 1000
    assert res.timings["total"] >= res.timings["normals"] > 0
    got = mesh_metrics(trimesh.Trimesh(res.vertices, res.faces, process=False), gt)
    floor = sampling_floor(gt)
    # 20k input points on a sphere of area pi: both peers land within 40 % of
    # the floor (CD ~0.28); a wrong orientation or scale would be far above
    assert not got["failed"]
    assert got["cd"] < 1.4 * floor["cd"]
    assert got["f1_0.01"] > 0.95
    assert got["nc"] > 0.95
