"""The tiled mode on the real pipeline (network + DCUDF): a tilted plane
crossing a tile border, reconstructed tiled (through the CLI helper) and
untiled at the same voxel size."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from pipeline.config import ReconstructConfig
from pipeline.io import PointCloud
from pipeline.reconstruct import reconstruct
from pipeline.tiling.cli import add_tiling_arguments, run_tiled
from tests.pipeline.tiling.surfaces import cylinder, tilted_plane

VOXEL = 0.02
RES = 96


def _plane_residual(v: np.ndarray) -> float:
    """Mean distance (voxels) of vertices to the sampled plane."""
    x, y, z = v.T
    n = np.linalg.norm([0.3, 0.2, 1.0])
    return float(np.abs(z - (0.3 * (x - 100) + 0.2 * (y - 200) + 10.5)).mean() / n / VOXEL)


@pytest.mark.slow
def test_tiled_pipeline_matches_untiled(tmp_path):
    pts, _ = tilted_plane(60_000, seed=0)
    pts = pts[(pts[:, 0] < 101.8) & (pts[:, 1] < 200.8)]  # 1.8 x 0.8 m: two tiles along x
    np.save(tmp_path / "plane.npy", pts)
    p = argparse.ArgumentParser()
    p.add_argument("input")
    p.add_argument("-o", "--output")
    add_tiling_arguments(p)
    args = p.parse_args(
        [str(tmp_path / "plane.npy"), "-o", str(tmp_path / "tiled.ply"), "--voxel", str(VOXEL)]
    )
    options = ReconstructConfig.from_flat(resolution=RES, device="cpu")
    assert run_tiled(args, options) == 0
    report = json.loads((tmp_path / "tiled.json").read_text())
    assert report["counts"]["tiles"] == 2 and report["plan"]["shape"] == [2, 1, 1]
    tiled = trimesh.load(tmp_path / "tiled.ply", process=False)

    # untiled: one grid over the whole plane with about the same voxel
    off = pts.min(axis=0)
    res = 2 * int(np.ceil((1.8 * 1.04 / VOXEL + 2) / 2))
    cloud = PointCloud(
        points=pts - off,
        offset=off,
        source="plane",
        format="npy",
        n_read=len(pts),
        n_nonfinite=0,
        n_duplicates=0,
    )
    whole = reconstruct(cloud, ReconstructConfig.from_flat(resolution=res, device="cpu"))

    # as accurate as the untiled run (measured 0.43 vs 0.45 voxel)
    assert _plane_residual(tiled.vertices) < 1.25 * _plane_residual(whole.vertices) + 0.05
    # the same surface: symmetric mean distance under one voxel (measured 0.56)
    a = trimesh.Trimesh(tiled.vertices - off, tiled.faces)
    b = trimesh.Trimesh(whole.vertices - off, whole.faces)
    sa = trimesh.sample.sample_surface(a, 30_000, seed=1)[0]
    sb = trimesh.sample.sample_surface(b, 30_000, seed=1)[0]
    cd = 0.5 * (cKDTree(sb).query(sa)[0].mean() + cKDTree(sa).query(sb)[0].mean())
    assert cd < 1.0 * VOXEL
    # the seam is stitched: most of it closed (measured 14 open edges of ~110
    # seam vertices on this network; see docs/tiling.md), no double wall
    m = report["merge"]
    assert m["snapped_vertices"] > 50
    assert m["seam_boundary_edges"] <= 0.1 * m["snapped_vertices"]
    assert a.area == pytest.approx(b.area, rel=0.08)
    # one radius schedule for the scan, not one per tile
    schedules = [t["report"]["stages"]["sigma_percentiles"] for t in report["tiles"]]
    assert all(s == schedules[0] for s in schedules)


def _run_tiled(tmp_path, pts, name):
    np.save(tmp_path / f"{name}.npy", pts)
    p = argparse.ArgumentParser()
    p.add_argument("input")
    p.add_argument("-o", "--output")
    add_tiling_arguments(p)
    args = p.parse_args(
        [str(tmp_path / f"{name}.npy"), "-o", str(tmp_path / f"{name}.ply"), "--voxel", str(VOXEL)]
    )
    assert run_tiled(args, ReconstructConfig.from_flat(resolution=RES, device="cpu")) == 0
    return json.loads((tmp_path / f"{name}.json").read_text())


@pytest.mark.slow
def test_noisy_tube_tiles_agree_on_their_seams(tmp_path):
    """A noisy open tube across three tiles: the tiles evaluate the shared sites
    with the same radius and the same patch, so most seam vertices coincide
    before any snapping, and every tile keeps the same layer of the tube (the
    outer: ``cut._which_layer``), so almost all do (measured 700 of 700 with
    losf_small and losf_lidar4; 504 of 655 and 318 of 656 when the cut's random
    seed chose the layer per tile, 270 of 656 with per-tile schedules and
    per-run random subsets) and no seam edge stays open."""
    pts, _ = cylinder(120_000, seed=0)
    pts = pts + np.random.default_rng(1).normal(0.0, 0.2 * VOXEL, pts.shape)  # 4 mm
    report = _run_tiled(tmp_path, pts, "tube")
    assert report["counts"]["tiles"] == 3
    m = report["merge"]
    assert m["snapped_vertices"] > 300
    assert m["coincident_vertices"] >= 0.95 * m["snapped_vertices"]
    assert m["seam_boundary_edges"] == 0
