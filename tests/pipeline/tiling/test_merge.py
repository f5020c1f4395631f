"""Merge: tiled reconstructions of surfaces crossing tile borders have no cracks,
no double walls, and match the untiled reconstruction."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.config import ReconstructConfig
from pipeline.tiling import plan_tiles
from pipeline.tiling.merge import TileMesh, boundary_edges, clip_to_box, core_box, merge_tiles
from tests.pipeline.tiling.surfaces import (
    cylinder,
    lattice_mc,
    plane_normals,
    reconstruct_whole,
    tilted_plane,
)

VOXEL = 0.02
RES = 96  # 94 voxels per tile: core 62 + 2 x 16 overlap


def _tiled(points, normals, plan, *, jitter=0.0):
    rel = points - plan.offset
    pid, tid = plan.assign(rel)
    parts = []
    for t in np.unique(tid):
        tile = plan.tile(plan.unravel(t))
        sel = pid[tid == t]
        v, f = lattice_mc(rel[sel], normals[sel], tile.grid, plan.voxel, jitter=jitter, seed=int(t))
        parts.append(TileMesh(tile, v, f))
    return merge_tiles(plan, parts), parts


def _edge_midpoints(v, f):
    be = boundary_edges(f)
    return v[be].mean(axis=1)


def _area(v, f):
    return (
        0.5
        * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
    )


def _chamfer(a, b):
    """Symmetric mean nearest-vertex distance (both meshes are ~1 voxel dense)."""
    return 0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


@pytest.mark.parametrize("shape", [tilted_plane, cylinder], ids=["plane", "cylinder"])
def test_tiled_equals_untiled_on_the_same_lattice(shape):
    pts, nrm = shape()
    plan = plan_tiles(
        np.stack([pts.min(0), pts.max(0)]),
        voxel=VOXEL,
        config=ReconstructConfig.from_flat(resolution=RES),
    )
    assert plan.shape[0] >= 2  # the 3 m surface crosses x borders (and more)
    merged, parts = _tiled(pts, nrm, plan)
    vw, fw = reconstruct_whole(pts, nrm, plan)
    vw = vw + plan.offset
    assert sum(len(p.faces) for p in parts) > 1.3 * len(fw)  # the overlaps were real
    # no double walls, nothing lost: the same area
    assert _area(merged.vertices, merged.faces) == pytest.approx(_area(vw, fw), rel=1e-3)
    # no cracks: no open edge on a seam, and every open edge of the tiled mesh is
    # an open edge of the untiled one (where the sampled surface really ends)
    assert merged.info["seam_boundary_edges"] == 0
    d, _ = cKDTree(_edge_midpoints(vw, fw)).query(_edge_midpoints(merged.vertices, merged.faces))
    assert d.max() < 0.01 * VOXEL
    assert len(boundary_edges(merged.faces)) <= len(boundary_edges(fw))
    assert _chamfer(merged.vertices, vw) < 1e-3 * VOXEL
    # float64 input coordinates throughout
    assert merged.vertices.dtype == np.float64
    assert np.all(merged.vertices.min(0) > pts.min(0) - 3 * VOXEL)


@pytest.mark.parametrize("shape", [tilted_plane, cylinder], ids=["plane", "cylinder"])
def test_weld_closes_seams_between_slightly_different_tiles(shape):
    """Each tile's vertices moved by independent noise of 0.02 voxel (two tiles'
    optimisers never agree to the last bit): the weld still closes the seams."""
    pts, nrm = shape()
    plan = plan_tiles(
        np.stack([pts.min(0), pts.max(0)]),
        voxel=VOXEL,
        config=ReconstructConfig.from_flat(resolution=RES),
    )
    exact, _ = _tiled(pts, nrm, plan)
    merged, _ = _tiled(pts, nrm, plan, jitter=0.02)
    assert merged.info["snapped_vertices"] > 100 and merged.info["split_edges"] > 50
    # open seam edges: at most 2 % of the seam's vertices (measured: plane 12 of
    # 878, cylinder 0 of 804; the plane's are where its rim meets a tile corner)
    assert merged.info["seam_boundary_edges"] <= 0.02 * merged.info["snapped_vertices"]
    assert _area(merged.vertices, merged.faces) == pytest.approx(
        _area(exact.vertices, exact.faces), rel=5e-3
    )
    assert _chamfer(merged.vertices, exact.vertices) < 0.1 * VOXEL


def test_clip_is_a_partition():
    """Clipping to the half-open cores splits every triangle among the tiles:
    the pieces' areas add up to the mesh's, and each piece is inside its core."""
    pts, nrm = tilted_plane(20_000, seed=3)
    plan = plan_tiles(
        np.stack([pts.min(0), pts.max(0)]),
        voxel=VOXEL,
        config=ReconstructConfig.from_flat(resolution=RES),
    )
    v, f = reconstruct_whole(pts, nrm, plan)
    total = 0.0
    for tile in plan.tiles():
        box = core_box(plan, tile)
        vk, fk = clip_to_box(v, f, box)
        if len(fk):
            assert np.all(vk >= box[0] - 1e-12) and np.all(vk <= box[1] + 1e-12)
            total += _area(vk, fk)
    assert total == pytest.approx(_area(v, f), rel=1e-9)


def test_empty_and_invalid():
    plan = plan_tiles(
        np.array([[0, 0, 0], [1, 1, 1.0]]),
        voxel=VOXEL,
        config=ReconstructConfig.from_flat(resolution=RES),
    )
    t = plan.tile((0, 0, 0))
    empty = merge_tiles(plan, [TileMesh(t, np.empty((0, 3)), np.empty((0, 3), np.int64))])
    assert len(empty.faces) == 0
    with pytest.raises(ValueError, match="tol"):
        merge_tiles(plan, [], tol=-1.0)
    with pytest.raises(ValueError, match="faces"):
        clip_to_box(np.zeros((3, 3)), np.zeros((2, 2), int), t.core)
    assert plane_normals(np.zeros((2, 3))).shape == (2, 3)
