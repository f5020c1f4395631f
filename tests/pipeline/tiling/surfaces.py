"""Seeded test surfaces that cross tile borders, and a local lattice reconstructor.

The reconstructor is a real (if simple) surface reconstruction: marching
cubes of the signed distance to the nearest oriented sample, evaluated on the
tile's lattice-aligned grid and masked to within two voxels of the samples so
open surfaces end where the samples end. Like the UDF pipeline it is local,
which is what tiling relies on; unlike it, it needs no network, so the merge
can be tested in CI in a second.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

from pipeline.tiling.plan import TilingPlan


def tilted_plane(n: int = 40_000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A 3 x 1.2 plane z = 0.3 x + 0.2 y (open edges on all four sides), with normals."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform([0.0, 0.0], [3.0, 1.2], size=(n, 2))
    pts = np.column_stack([xy, 0.3 * xy[:, 0] + 0.2 * xy[:, 1] + 0.5])
    nrm = np.array([-0.3, -0.2, 1.0]) / np.linalg.norm([-0.3, -0.2, 1.0])
    return pts + [100.0, 200.0, 10.0], np.broadcast_to(nrm, pts.shape).copy()


def cylinder(n: int = 40_000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """An open tube of radius 0.4 and length 3 along x (two circular rims)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 3.0, n)
    a = rng.uniform(0.0, 2 * np.pi, n)
    nrm = np.column_stack([np.zeros(n), np.cos(a), np.sin(a)])
    pts = np.column_stack([x, 0.5 + 0.4 * nrm[:, 1], 0.5 + 0.4 * nrm[:, 2]])
    return pts + [100.0, 200.0, 10.0], nrm


def lattice_mc(
    points: np.ndarray,
    normals: np.ndarray,
    grid: np.ndarray,
    voxel: float,
    *,
    jitter: float = 0.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Mesh of the oriented samples on the grid box ``grid`` ((2, 3), lattice-aligned).

    ``jitter`` (in voxels) moves every output vertex by seeded noise, standing
    in for two tiles' optimisers converging to slightly different positions.
    """
    n = np.round((grid[1] - grid[0]) / voxel).astype(int) + 1
    axes = [grid[0, a] + np.arange(n[a]) * voxel for a in range(3)]
    sites = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    if len(points) == 0:
        return np.empty((0, 3)), np.empty((0, 3), np.int64)
    # signs are known up to 5 voxels; the masked cubes (first corner within 2
    # voxels) reach at most 2 + sqrt(3) voxels, so they never see the unknown sign
    d, j = cKDTree(points).query(sites, distance_upper_bound=5 * voxel)
    near = np.isfinite(d)
    sdf = np.full(len(sites), 5 * voxel)
    sdf[near] = np.einsum("ij,ij->i", sites[near] - points[j[near]], normals[j[near]])
    mask = (np.where(near, d, np.inf) < 2 * voxel).reshape(n)
    if not mask.any():
        return np.empty((0, 3)), np.empty((0, 3), np.int64)
    try:
        v, f, _, _ = marching_cubes(sdf.reshape(n), 0.0, mask=mask)
    except (ValueError, RuntimeError):
        return np.empty((0, 3)), np.empty((0, 3), np.int64)
    v = grid[0] + v.astype(np.float64) * voxel
    # one vertex per lattice point (marching cubes repeats a site whose value is 0)
    v, inv = np.unique(np.round(v / voxel, 6), axis=0, return_inverse=True)
    v = v * voxel
    f = inv.reshape(-1)[f]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    if jitter:
        v = v + np.random.default_rng(seed).normal(scale=jitter * voxel, size=v.shape)
    return v, f.astype(np.int64)


def reconstruct_whole(points, normals, plan: TilingPlan):
    """Untiled reference: one grid over all tiles' grids, same lattice."""
    m = (plan.overlap_voxels + plan.margin_voxels) * plan.voxel
    lo = -m * np.ones(3)
    hi = np.asarray(plan.shape) * plan.core_size + m
    return lattice_mc(points - plan.offset, normals, np.stack([lo, hi]), plan.voxel)


def plane_normals(points: np.ndarray) -> np.ndarray:
    nrm = np.array([-0.3, -0.2, 1.0]) / np.linalg.norm([-0.3, -0.2, 1.0])
    return np.broadcast_to(nrm, np.shape(points)).copy()


def cylinder_normals(points: np.ndarray) -> np.ndarray:
    """Radial normals of :func:`cylinder` (axis y = z = 0.5 + the offset)."""
    p = np.asarray(points)
    r = p[:, 1:] - np.array([200.5, 10.5])
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    return np.column_stack([np.zeros(len(p)), r])


NORMALS = {"plane": plane_normals, "cylinder": cylinder_normals}


@dataclass
class LatticeMC:
    """Picklable tile reconstructor for :func:`pipeline.tiling.run.reconstruct_tiled`.

    The shape's normals come from its analytic form (the tiler stores only xyz).
    """

    shape: str
    jitter: float = 0.0

    def __call__(self, points, tile, plan):
        normals = NORMALS[self.shape](points + plan.offset)
        seed = int(plan.flat_index(tile.index))
        v, f = lattice_mc(points, normals, tile.grid, plan.voxel, jitter=self.jitter, seed=seed)
        return (
            v,
            f,
            {"sites": int(np.prod(np.round((tile.grid[1] - tile.grid[0]) / plan.voxel) + 1))},
        )


@dataclass
class Failing:
    """Reconstructor that fails on the tile named ``bad`` (every attempt) and
    counts its calls in a file, to test retries and the error message."""

    bad: str
    log: str

    def __call__(self, points, tile, plan):
        with open(self.log, "a") as f:
            f.write(tile.name + "\n")
        if tile.name == self.bad:
            raise RuntimeError("out of memory (simulated)")
        return np.zeros((3, 3)), np.array([[0, 1, 2]]), {}
