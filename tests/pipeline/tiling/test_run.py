"""Local tiled run: tile -> reconstruct each tile (in a pool) -> merge, with
retries, failures named by tile, cancel, and per-tile output meshes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from pipeline.config import ReconstructConfig
from pipeline.tiling.merge import boundary_edges
from pipeline.tiling.run import TileError, reconstruct_tiled
from tests.pipeline.tiling.surfaces import Failing, LatticeMC, tilted_plane

VOXEL = 0.02
RES = 96


@pytest.fixture(scope="module")
def plane_scan(tmp_path_factory):
    pts, _ = tilted_plane(30_000, seed=5)
    path = tmp_path_factory.mktemp("scan") / "plane.npy"
    np.save(path, pts)
    return path, pts


def test_sequential_and_pool_agree(plane_scan, tmp_path):
    path, pts = plane_scan
    seen = []
    seq = reconstruct_tiled(
        path,
        voxel=VOXEL,
        config=ReconstructConfig.from_flat(resolution=RES),
        reconstructor=LatticeMC("plane"),
        progress=lambda s, f: seen.append((s, f)),
        tile_meshes=tmp_path / "tiles",
    )
    pool = reconstruct_tiled(
        path,
        voxel=VOXEL,
        config=ReconstructConfig.from_flat(resolution=RES),
        reconstructor=LatticeMC("plane"),
        workers=2,
    )
    np.testing.assert_array_equal(seq.faces, pool.faces)
    np.testing.assert_array_equal(seq.vertices, pool.vertices)
    r = seq.report
    assert r["counts"]["tiles"] == len(r["tiles"]) >= 3
    assert r["counts"]["points_read"] == len(pts)
    assert r["counts"]["tile_points"] > len(pts)
    assert r["merge"]["seam_boundary_edges"] <= 0.05 * r["merge"]["boundary_edges"]
    assert all(t["attempts"] == 1 and t["seconds"] > 0 for t in r["tiles"])
    json.dumps(r)  # JSON-ready
    # progress: monotone, tiles done / total reaches 0.95 before the merge
    fr = [f for _, f in seen]
    assert fr == sorted(fr) and fr[-1] == 1.0
    assert {"tile", "reconstruct", "merge"} <= {s for s, _ in seen}
    # the merged mesh lies on the plane in input coordinates
    x, y, z = seq.vertices.T
    resid = z - (0.3 * (x - 100) + 0.2 * (y - 200) + 10.5)
    assert np.abs(resid).max() < 0.5 * VOXEL
    # per-tile meshes: together they are the merged mesh, seams shared exactly
    index = json.loads((tmp_path / "tiles" / "tiles.json").read_text())
    meshes = [trimesh.load(tmp_path / "tiles" / e["file"], process=False) for e in index["tiles"]]
    assert sum(len(m.faces) for m in meshes) == len(seq.faces)
    both = trimesh.util.concatenate(meshes)
    both.merge_vertices(digits_vertex=9)
    assert len(boundary_edges(both.faces)) == len(boundary_edges(seq.faces))
    assert np.abs(both.vertices[:, 0]).max() > 100  # input coordinates, not tile-relative


def test_failed_tile_is_retried_then_named(plane_scan, tmp_path):
    path, _ = plane_scan
    log = tmp_path / "calls.txt"
    with pytest.raises(TileError, match=r"tile t001_000_000 failed: RuntimeError: out of memory"):
        reconstruct_tiled(
            path,
            voxel=VOXEL,
            config=ReconstructConfig.from_flat(resolution=RES),
            reconstructor=Failing("t001_000_000", str(log)),
            retries=2,
        )
    calls = log.read_text().split()
    assert calls.count("t001_000_000") == 3  # 1 + 2 retries


def test_cancel_stops_remaining_tiles(plane_scan, tmp_path):
    path, _ = plane_scan
    log = tmp_path / "calls.txt"

    def cancel(stage, fraction):
        if stage == "reconstruct" and fraction > 0.1:
            raise KeyboardInterrupt("cancelled")

    with pytest.raises(KeyboardInterrupt):
        reconstruct_tiled(
            path,
            voxel=VOXEL,
            config=ReconstructConfig.from_flat(resolution=RES),
            reconstructor=Failing("none", str(log)),
            progress=cancel,
        )
    assert len(log.read_text().split()) == 1  # stopped after the first tile


def test_invalid_workers(plane_scan):
    with pytest.raises(ValueError, match="workers"):
        reconstruct_tiled(plane_scan[0], voxel=VOXEL, workers=0)
