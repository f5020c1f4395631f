"""Merge: tiled reconstructions of surfaces crossing tile borders have no cracks,
no double walls, and match the untiled reconstruction."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.tiling import plan_tiles
from pipeline.tiling.merge import TileMesh, boundary_edges, crop_to_core, merge_tiles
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
    plan = plan_tiles(np.stack([pts.min(0), pts.max(0)]), voxel=VOXEL, resolution=RES)
    assert plan.shape[0] >= 2  # the 3 m surface crosses x borders (and more)
    merged, parts = _tiled(pts, nrm, plan)
    vw, fw = reconstruct_whole(pts, nrm, plan)
    vw = vw + plan.offset
    assert sum(len(p.faces) for p in parts) > 1.3 * len(fw)  # the overlaps were real
    # no double walls, nothing lost: the same area (the merge also collapses
    # the zero-area slivers marching cubes leaves, so face counts differ)
    assert _area(merged.vertices, merged.faces) == pytest.approx(_area(vw, fw), rel=1e-3)
    # no cracks: every open edge of the tiled mesh is an open edge of the untiled
    # one (where the sampled surface really ends); 0.25 voxel because the merge
    # collapses edges shorter than 0.1 voxel, which moves a rim vertex that far
    d, _ = cKDTree(_edge_midpoints(vw, fw)).query(_edge_midpoints(merged.vertices, merged.faces))
    assert d.max() < 0.25 * VOXEL
    assert merged.info["seam_boundary_edges"] <= 0.05 * merged.info["boundary_edges"]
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
    plan = plan_tiles(np.stack([pts.min(0), pts.max(0)]), voxel=VOXEL, resolution=RES)
    exact, _ = _tiled(pts, nrm, plan)
    merged, _ = _tiled(pts, nrm, plan, jitter=0.02)
    assert merged.info["welded_vertices"] > 100
    # open edges on the seams: at most 1 % more than the exact merge has there
    # (those are where the real rim crosses a seam)
    extra = merged.info["seam_boundary_edges"] - exact.info["seam_boundary_edges"]
    assert extra <= 0.01 * merged.info["welded_vertices"]
    assert _chamfer(merged.vertices, exact.vertices) < 0.1 * VOXEL


def test_crop_is_a_partition():
    """Half-open cores: every triangle of a mesh spanning many tiles is kept by
    exactly one tile, including triangles whose centroid is on a core face."""
    pts, nrm = tilted_plane(20_000, seed=3)
    plan = plan_tiles(np.stack([pts.min(0), pts.max(0)]), voxel=VOXEL, resolution=RES)
    v, f = reconstruct_whole(pts, nrm, plan)
    # add triangles whose centroid lies exactly on core faces and corners
    c = plan.core_size
    tri = np.array([[c, 0.3, 0.4], [c, 0.31, 0.4], [c, 0.3, 0.41]])
    tri[:, 1:] -= tri[:, 1:].mean(0) - [c, c]
    v = np.concatenate([v, tri])
    f = np.concatenate([f, [[len(v) - 3, len(v) - 2, len(v) - 1]]])
    from pipeline.tiling.merge import core_box

    kept = 0
    for tile in plan.tiles():
        _, fk = crop_to_core(v, f, core_box(plan, tile))
        kept += len(fk)
    assert kept == len(f)


def test_empty_and_invalid():
    plan = plan_tiles(np.array([[0, 0, 0], [1, 1, 1.0]]), voxel=VOXEL, resolution=RES)
    t = plan.tile((0, 0, 0))
    empty = merge_tiles(plan, [TileMesh(t, np.empty((0, 3)), np.empty((0, 3), np.int64))])
    assert len(empty.faces) == 0
    with pytest.raises(ValueError, match="tol"):
        merge_tiles(plan, [], tol=-1.0)
    with pytest.raises(ValueError, match="faces"):
        crop_to_core(np.zeros((3, 3)), np.zeros((2, 2), int), t.core)
    assert plane_normals(np.zeros((2, 3))).shape == (2, 3)
