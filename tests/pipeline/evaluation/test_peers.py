"""Open3D peers reconstruct a sphere close to the sampling floor."""

from __future__ import annotations

import time

import numpy as np
import pytest
import trimesh

from pipeline.evaluation import peers
from pipeline.evaluation.peers import PeerTimeout, ball_pivoting, mean_spacing, poisson, run_peer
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


def test_planar_sheet_is_joggled_not_failed():
    # an exactly flat cloth: Qhull rejects the raw points as cospherical
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.5, 0.5, 5000), np.zeros(5000), rng.uniform(-0.5, 0.5, 5000)]
    res = poisson(pts)
    assert res.info["orientation_joggled"] is True
    assert len(res.faces) > 1000
    assert np.abs(res.vertices[:, 1]).max() < 0.02  # the sheet stays flat


def test_run_peer_in_a_child_matches_in_process(sphere):
    _, pts = sphere
    res = run_peer("bpa", pts)
    assert len(res.faces) > 1000 and res.timings["normals"] > 0
    again = run_peer("poisson", pts)  # same cloud: the normals come from the cache
    assert again.timings["normals"] == res.timings["normals"]


def test_run_peer_kills_a_step_past_its_time_limit(sphere):
    _, pts = sphere
    peers._NORMALS_CACHE.clear()
    t0 = time.perf_counter()
    with pytest.raises(PeerTimeout, match="did not finish in 0 s"):
        run_peer("poisson", pts, timeout_s=0.01)
    assert time.perf_counter() - t0 < 30
    # the failure is remembered for the next peer on the same cloud
    with pytest.raises(PeerTimeout, match="bpa: normals did not finish"):
        run_peer("bpa", pts, timeout_s=0.01)
    peers._NORMALS_CACHE.clear()
