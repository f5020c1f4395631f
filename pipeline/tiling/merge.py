"""Merge per-tile meshes into one seamless mesh in input coordinates.

Each tile keeps the triangles whose centroid lies in its core (half-open
boxes, so a triangle goes to exactly one tile; the plan's outer faces are open
so nothing beyond the scan box is lost). The cut leaves boundary edges on the
core faces; the matching vertices of two neighbouring tiles are the same
lattice-aligned surface point computed twice, so they lie within a fraction of
a voxel of each other. The merge pairs boundary vertices of different tiles
by mutual nearest neighbour within a tolerance, welds each group to its mean,
drops the degenerate and duplicate faces this creates, and closes the
one-triangle holes left where both tiles' copies of a straddling triangle fell
on the other side. Vertices are float64 throughout and shifted by the plan's
offset at the very end.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pipeline.tiling.plan import Tile, TilingPlan


@dataclass
class TileMesh:
    """One tile's reconstruction, vertices relative to the plan's offset."""

    tile: Tile
    vertices: np.ndarray  # (v, 3) float64
    faces: np.ndarray  # (f, 3) int64


@dataclass
class MergedMesh:
    """The merged mesh and what the merge did.

    ``info`` keys: tiles, faces_kept (per tile name), welded_vertices,
    duplicate_faces, degenerate_faces, holes_filled, boundary_edges,
    seam_boundary_edges (open edges within ``tol`` of an inner core face:
    cracks the weld could not close; 0 for a seamless merge).
    """

    vertices: np.ndarray  # (v, 3) float64, input coordinates
    faces: np.ndarray  # (f, 3) int64
    info: dict = field(default_factory=dict)
    face_tile: np.ndarray | None = None  # (f,) int64 flat index of the owning tile


def core_box(plan: TilingPlan, tile: Tile) -> np.ndarray:
    """(2, 3) core box of ``tile`` with the plan's outer faces pushed to infinity."""
    box = tile.core.copy()
    idx = np.asarray(tile.index)
    shape = np.asarray(plan.shape)
    box[0, idx == 0] = -np.inf
    box[1, idx == shape - 1] = np.inf
    return box


def crop_to_core(
    vertices: np.ndarray, faces: np.ndarray, box: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Keep the faces whose centroid lies in the half-open ``box`` and the
    vertices they use.

    Parameters
    ----------
    vertices : (v, 3) float
    faces : (f, 3) int
    box : (2, 3) float
        ``[lo, hi)`` per axis; infinite sides allowed.

    Returns
    -------
    vertices : (v', 3) float64
    faces : (f', 3) int64
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (v, 3), got {v.shape}")
    if f.size == 0:
        return np.empty((0, 3)), np.empty((0, 3), np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (f, 3), got {f.shape}")
    c = v[f].mean(axis=1)
    keep = np.all((c >= box[0]) & (c < box[1]), axis=1)
    f = f[keep]
    used, inverse = np.unique(f.ravel(), return_inverse=True)
    return v[used], inverse.reshape(-1, 3).astype(np.int64)


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """(e, 2) int64 edges used by exactly one face (sorted vertex pairs)."""
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return np.empty((0, 2), np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    return uniq[counts == 1]


def merge_tiles(
    plan: TilingPlan,
    parts: list[TileMesh],
    *,
    tol: float | None = None,
    collapse: float | None = None,
    fill_holes: bool = True,
) -> MergedMesh:
    """Crop each tile to its core, weld the seams and map to input coordinates.

    Parameters
    ----------
    plan : TilingPlan
    parts : list of TileMesh
        Tile meshes with vertices relative to ``plan.offset``; empty ones allowed.
    tol : float, optional
        Weld distance; default half a voxel (copies of one lattice-aligned
        surface point differ by much less, distinct vertices are about a
        voxel apart).
    collapse : float, optional
        Within each tile, vertices closer than this are merged first (default
        0.1 voxel): the slivers marching cubes leaves around sites whose value
        is the iso value would otherwise make the seam matching ambiguous.
    fill_holes : bool
        Close 3-edge boundary loops on the seams (a straddling triangle that
        both tiles assigned to the other).

    Returns
    -------
    MergedMesh
    """
    tol = 0.5 * plan.voxel if tol is None else float(tol)
    collapse = 0.1 * plan.voxel if collapse is None else float(collapse)
    if tol < 0:
        raise ValueError(f"tol must be >= 0, got {tol}")
    verts, faces, owner, face_owner, kept = [], [], [], [], {}
    base = 0
    for i, part in enumerate(parts):
        v, f = crop_to_core(part.vertices, part.faces, core_box(plan, part.tile))
        if collapse > 0 and len(f):
            v, f = _collapse_short(v, f, collapse)
        kept[part.tile.name] = len(f)
        if len(f) == 0:
            continue
        verts.append(v)
        faces.append(f + base)
        owner.append(np.full(len(v), i, dtype=np.int64))
        face_owner.append(np.full(len(f), plan.flat_index(part.tile.index), dtype=np.int64))
        base += len(v)
    if not faces:
        return MergedMesh(
            np.empty((0, 3)), np.empty((0, 3), np.int64), {"tiles": len(parts), "faces_kept": kept}
        )
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    owner = np.concatenate(owner)
    ftile = np.concatenate(face_owner)

    # copies of one point inside a tile (marching cubes emits one per edge when
    # a site value is exactly the iso value; tiles' float32 grids differ by ~1e-6 h)
    label = _coincident(v, 1e-4 * plan.voxel)
    n_coincident = int((label != np.arange(len(v))).sum())
    f = label[f]
    n_welded = 0
    border = np.unique(boundary_edges(f))
    if len(border) and len(parts) > 1:
        rep = _weld_groups(v[border], owner[border], tol)
        groups = border[rep]
        moved = groups != border
        n_welded = int(moved.sum())
        # every vertex of a group takes the group's mean position and one index
        label = np.arange(len(v))
        label[border] = groups
        sums = np.zeros_like(v)
        np.add.at(sums, label, v)
        cnt = np.bincount(label, minlength=len(v)).astype(np.float64)
        v = np.where(cnt[:, None] > 0, sums / np.maximum(cnt, 1)[:, None], v)
        f = label[f]
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    f, ftile = f[~degenerate], ftile[~degenerate]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    n_dup = len(f) - len(first)
    first = np.sort(first)
    f, ftile = f[first], ftile[first]
    n_filled = 0
    if fill_holes:
        holes = _triangle_holes(f)
        if len(holes):
            near = _near_inner_face(plan, v[holes].mean(axis=1), 2.0 * plan.voxel)
            holes = holes[near]
            f = np.concatenate([f, holes])
            ftile = np.concatenate([ftile, _owner_of(plan, v[holes].mean(axis=1))])
            n_filled = len(holes)
    used, inverse = np.unique(f.ravel(), return_inverse=True)
    v = v[used]
    f = inverse.reshape(-1, 3).astype(np.int64)
    be = boundary_edges(f)
    seam = _near_inner_face(plan, v[be].mean(axis=1), tol) if len(be) else np.zeros(0, bool)
    info = {
        "tiles": len(parts),
        "faces_kept": kept,
        "coincident_vertices": n_coincident,
        "welded_vertices": n_welded,
        "degenerate_faces": int(degenerate.sum()),
        "duplicate_faces": int(n_dup),
        "holes_filled": int(n_filled),
        "boundary_edges": int(len(be)),
        "seam_boundary_edges": int(seam.sum()),
        "tol": tol,
    }
    return MergedMesh(vertices=v + plan.offset, faces=f, info=info, face_tile=ftile)


def _collapse_short(v: np.ndarray, f: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than ``eps`` (to the group's first), drop the
    faces that degenerate and the vertices left unused."""
    label = _coincident(v, eps)
    f = label[f]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    used, inv = np.unique(f.ravel(), return_inverse=True)
    return v[used], inv.reshape(-1, 3).astype(np.int64)


def _coincident(points: np.ndarray, eps: float) -> np.ndarray:
    """(n,) representative index per point: points closer than ``eps`` join."""
    n = len(points)
    pairs = cKDTree(points).query_pairs(eps, output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(n)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    rep = np.full(label.max() + 1, n, dtype=np.int64)
    np.minimum.at(rep, label, np.arange(n))
    return rep[label]


def _weld_groups(points: np.ndarray, owner: np.ndarray, tol: float) -> np.ndarray:
    """Group index (into ``points``) per point: mutual nearest neighbours from
    different tiles within ``tol`` are joined, transitively (a vertex on a
    tile edge or corner has copies in up to 8 tiles)."""
    n = len(points)
    tree = cKDTree(points)
    k = min(9, n)
    d, j = tree.query(points, k=k, distance_upper_bound=tol)
    d = np.atleast_2d(d.reshape(n, k))
    j = np.atleast_2d(j.reshape(n, k))
    valid = np.isfinite(d) & (j < n)
    jj = np.where(valid, j, 0)
    other = valid & (owner[jj] != owner[:, None])
    # nearest neighbour in each other tile: first hit per (point, tile) pair
    rows = np.repeat(np.arange(n), k)[other.ravel()]
    cols = jj[other]
    dist = d[other]
    pair_tile = owner[cols]
    order = np.lexsort((dist, pair_tile, rows))
    rows, cols, pair_tile = rows[order], cols[order], pair_tile[order]
    first = np.ones(len(rows), bool)
    first[1:] = (rows[1:] != rows[:-1]) | (pair_tile[1:] != pair_tile[:-1])
    rows, cols = rows[first], cols[first]
    # mutual: (a -> b) and (b -> a) both present
    code = rows * n + cols
    mutual = np.isin(code, cols * n + rows)
    a, b = rows[mutual], cols[mutual]
    # second pass: a point left without a mutual partner joins its nearest
    # other-tile candidate if that one is also unpartnered (two close vertices
    # of one tile can steal each other's mutual match under small differences)
    matched = np.zeros(n, bool)
    matched[a] = matched[b] = True
    lone = ~matched[rows] & ~matched[cols]
    a = np.concatenate([a, rows[lone]])
    b = np.concatenate([b, cols[lone]])
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    # representative = smallest member of each component
    rep = np.full(label.max() + 1, n, dtype=np.int64)
    np.minimum.at(rep, label, np.arange(n))
    return rep[label]


def _triangle_holes(faces: np.ndarray) -> np.ndarray:
    """(h, 3) boundary loops of exactly three edges, as triangles."""
    be = boundary_edges(faces)
    if len(be) < 3:
        return np.empty((0, 3), np.int64)
    verts, deg = np.unique(be, return_counts=True)
    # only simple loops: every vertex on two boundary edges
    ok_vertex = np.zeros(int(faces.max()) + 1, bool)
    ok_vertex[verts[deg == 2]] = True
    be = be[ok_vertex[be[:, 0]] & ok_vertex[be[:, 1]]]
    if len(be) < 3:
        return np.empty((0, 3), np.int64)
    m = int(faces.max()) + 1
    adj = coo_matrix((np.ones(2 * len(be)), (be.ravel(), be[:, ::-1].ravel())), shape=(m, m))
    n_comp, label = connected_components(adj, directed=False)
    comp_edges = np.bincount(label[be[:, 0]], minlength=n_comp)
    tri = np.flatnonzero(comp_edges == 3)
    if len(tri) == 0:
        return np.empty((0, 3), np.int64)
    sel = be[np.isin(label[be[:, 0]], tri)]
    order = np.argsort(label[sel[:, 0]], kind="stable")
    sel = sel[order].reshape(-1, 3, 2)
    # the three edges (a,b), (.,.), (.,.) of a loop touch exactly three vertices
    out = np.empty((len(sel), 3), np.int64)
    for_each = np.sort(sel.reshape(len(sel), 6), axis=1)[:, ::2]
    out[:] = for_each
    return out


def _owner_of(plan: TilingPlan, points: np.ndarray) -> np.ndarray:
    """(n,) flat index of the tile whose (outer-open) core holds each point."""
    idx = np.floor(np.asarray(points) / plan.core_size).astype(np.int64)
    idx = np.clip(idx, 0, np.asarray(plan.shape) - 1)
    return np.ravel_multi_index(idx.T, plan.shape).astype(np.int64)


def _near_inner_face(plan: TilingPlan, points: np.ndarray, tol: float) -> np.ndarray:
    """(n,) bool: within ``tol`` of a core face between two tiles (relative coords)."""
    rel = np.asarray(points, dtype=np.float64)
    c = plan.core_size
    near = np.zeros(len(rel), bool)
    for ax in range(3):
        if plan.shape[ax] < 2:
            continue
        k = np.clip(np.round(rel[:, ax] / c), 1, plan.shape[ax] - 1)
        near |= np.abs(rel[:, ax] - k * c) <= tol
    return near
