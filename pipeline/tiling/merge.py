"""Merge per-tile meshes into one seamless mesh in input coordinates.

Two tiles reconstruct their overlap independently: the DCUDF optimisation and
cut of each tile move the vertices off the lattice, so neighbouring tiles do
not share vertices there (measured on the pipeline: copies differ by ~0.3
voxel, nearest vertices are ~0.3 voxel apart). The merge therefore:

1. **clips** each tile's mesh exactly to its core box (half-open boxes, outer
   faces of the plan open; triangles crossing a core face are split there, the
   new vertices placed exactly on the face), so every seam vertex of a tile
   lies on the shared plane and the tiles' pieces partition the surface;
2. **snaps** the seam vertices of the higher-numbered tile of each pair onto
   the nearest seam edge of a lower-numbered neighbour (within ``tol``), so
   both seam polylines are the same curve;
3. **splits** the seam edges at the other side's vertices that now lie on
   them (T-junctions), and merges coincident vertices: the seam becomes
   shared edges, with no crack and no double wall;
4. drops degenerate and duplicate faces and adds the plan's float64 offset.

Where the surfaces of two tiles are farther apart than ``tol`` the seam stays
open; ``info["seam_boundary_edges"]`` counts those open seam edges.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pipeline.tiling.plan import Tile, TilingPlan

# Holes left on a seam with at most this many edges and this perimeter (voxels) are filled.
HOLE_EDGES = 8
HOLE_PERIMETER = 4.0
# Seam vertices closer than this (voxels) become one before the splits.
MERGE_TOL = 0.1
# A seam vertex this close (voxels) to the inside of a seam edge splits it.
SPLIT_TOL = 0.5


@dataclass
class TileMesh:
    """One tile's reconstruction, vertices relative to the plan's offset."""

    tile: Tile
    vertices: np.ndarray  # (v, 3) float64
    faces: np.ndarray  # (f, 3) int64


@dataclass
class MergedMesh:
    """The merged mesh and what the merge did.

    ``info`` keys: tiles, faces_kept (per tile name, after clipping),
    snapped_vertices, split_edges, coincident_vertices, degenerate_faces,
    duplicate_faces, boundary_edges, seam_boundary_edges (open edges lying
    on an inner core face: cracks left; 0 for a seamless merge), tol.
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


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """(e, 2) int64 edges used by exactly one face (sorted vertex pairs)."""
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return np.empty((0, 2), np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    return uniq[counts == 1]


def clip_to_box(
    vertices: np.ndarray, faces: np.ndarray, box: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Clip a triangle mesh to an axis-aligned box, splitting the triangles that
    cross a face of it; new vertices lie exactly on the face.

    Parameters
    ----------
    vertices : (v, 3) float
    faces : (f, 3) int
    box : (2, 3) float
        ``[lo, hi]`` per axis; infinite sides are not clipped.

    Returns
    -------
    vertices : (v', 3) float64
    faces : (f', 3) int64
        Orientation kept; vertices not used by a face removed.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (v, 3), got {v.shape}")
    if f.size == 0:
        return np.empty((0, 3)), np.empty((0, 3), np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (f, 3), got {f.shape}")
    b = np.asarray(box, dtype=np.float64)
    for axis in range(3):
        if np.isfinite(b[0, axis]):
            v, f = _clip_halfspace(v, f, axis, b[0, axis], keep_above=True)
        if np.isfinite(b[1, axis]):
            v, f = _clip_halfspace(v, f, axis, b[1, axis], keep_above=False)
        if len(f) == 0:
            return np.empty((0, 3)), np.empty((0, 3), np.int64)
    used, inverse = np.unique(f.ravel(), return_inverse=True)
    return v[used], inverse.reshape(-1, 3).astype(np.int64)


def _clip_halfspace(
    v: np.ndarray, f: np.ndarray, axis: int, value: float, *, keep_above: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Keep the part of the mesh with ``x[axis] >= value`` (or ``<=``)."""
    d = (value - v[:, axis]) if keep_above else (v[:, axis] - value)  # inside: d <= 0
    inside = d[f] <= 0
    n_in = inside.sum(axis=1)
    keep = f[n_in == 3]
    cross = (n_in == 1) | (n_in == 2)
    if not cross.any():
        return v, keep
    fc = f[cross]
    ic = inside[cross]
    nc = n_in[cross]
    # roll each face so the odd vertex (the lone inside one, or the lone outside
    # one) comes first; rolling keeps the orientation
    odd = np.where(nc[:, None] == 1, ic, ~ic)
    first = np.argmax(odd, axis=1)
    roll = (first[:, None] + np.arange(3)) % 3
    tri = np.take_along_axis(fc, roll, axis=1)  # (m, 3): odd, a, b
    # one new vertex per crossing edge (shared by the two faces of the edge)
    e = np.concatenate([tri[:, [0, 1]], tri[:, [0, 2]]])  # odd-a, odd-b
    key = np.sort(e, axis=1)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    p, q = uniq[:, 0], uniq[:, 1]
    t = d[p] / (d[p] - d[q])
    new = v[p] + (v[q] - v[p]) * t[:, None]
    new[:, axis] = value
    base = len(v)
    m = len(tri)
    x_a = base + inv[:m]  # on edge odd-a
    x_b = base + inv[m:]  # on edge odd-b
    one = nc == 1
    o, a, bb = tri[:, 0], tri[:, 1], tri[:, 2]
    # lone inside vertex: triangle (o, x_a, x_b)
    t1 = np.stack([o, x_a, x_b], axis=1)[one]
    # lone outside vertex o: quad (a, b, x_b, x_a) -> (a, b, x_b), (a, x_b, x_a)
    two = ~one
    t2 = np.concatenate([np.stack([a, bb, x_b], axis=1)[two], np.stack([a, x_b, x_a], axis=1)[two]])
    return np.concatenate([v, new]), np.concatenate([keep, t1, t2])


def merge_tiles(
    plan: TilingPlan,
    parts: list[TileMesh],
    *,
    tol: float | None = None,
) -> MergedMesh:
    """Clip each tile to its core, stitch the seams and map to input coordinates.

    Parameters
    ----------
    plan : TilingPlan
    parts : list of TileMesh
        Tile meshes with vertices relative to ``plan.offset``; empty ones allowed.
    tol : float, optional
        Largest gap between two tiles' seam curves that is stitched; default
        1.5 voxels (measured gaps between tiles of the pipeline: mean 0.1-0.3,
        95th percentile 0.4-0.6 voxel at the seam).

    Returns
    -------
    MergedMesh
    """
    tol = 1.5 * plan.voxel if tol is None else float(tol)
    if tol < 0:
        raise ValueError(f"tol must be >= 0, got {tol}")
    verts, faces, owner, kept = [], [], [], {}
    base = 0
    for part in parts:
        v, f = clip_to_box(part.vertices, part.faces, core_box(plan, part.tile))
        kept[part.tile.name] = len(f)
        if len(f) == 0:
            continue
        verts.append(v)
        faces.append(f + base)
        owner.append(np.full(len(v), plan.flat_index(part.tile.index), dtype=np.int64))
        base += len(v)
    info: dict = {"tiles": len(parts), "faces_kept": kept, "tol": tol}
    if not faces:
        info.update(boundary_edges=0, seam_boundary_edges=0)
        return MergedMesh(np.empty((0, 3)), np.empty((0, 3), np.int64), info, np.empty(0, np.int64))
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    vowner = np.concatenate(owner)
    ftile = vowner[f[:, 0]]
    eps = 1e-6 * plan.voxel
    n_snapped = n_split = 0
    if len(parts) > 1:
        v, n_snapped = _snap_seams(plan, v, f, vowner, tol)
        # seam vertices closer than the split tolerance become one (clipping near
        # a vertex leaves seam edges of a hundredth of a voxel): after this, a
        # vertex near an edge is either at its end or inside it, never both
        f = _merge_seam_vertices(plan, v, f, MERGE_TOL * plan.voxel)
        for _ in range(3):  # a face may need one split per seam edge
            f, ftile, k = _split_t_junctions(
                plan, v, f, ftile, SPLIT_TOL * plan.voxel, MERGE_TOL * plan.voxel
            )
            n_split += k
            if k == 0:
                break
    label = _coincident(v, eps)
    n_coincident = int((label != np.arange(len(v))).sum())
    f = label[f]
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    f, ftile = f[~degenerate], ftile[~degenerate]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    n_dup = len(f) - len(first)
    first = np.sort(first)
    f, ftile = f[first], ftile[first]
    n_filled = 0
    if len(parts) > 1:
        f, ftile, n_filled = _fill_seam_holes(plan, v, f, ftile, eps)
    used, inverse = np.unique(f.ravel(), return_inverse=True)
    v = v[used]
    f = inverse.reshape(-1, 3).astype(np.int64)
    be = boundary_edges(f)
    seam = _on_inner_face(plan, v[be[:, 0]], eps) & _on_inner_face(plan, v[be[:, 1]], eps)
    info.update(
        snapped_vertices=int(n_snapped),
        split_edges=int(n_split),
        coincident_vertices=n_coincident,
        degenerate_faces=int(degenerate.sum()),
        duplicate_faces=int(n_dup),
        seam_holes_filled=int(n_filled),
        boundary_edges=int(len(be)),
        seam_boundary_edges=int(seam.sum()),
    )
    return MergedMesh(vertices=v + plan.offset, faces=f, info=info, face_tile=ftile)


def _seam_edges(
    plan: TilingPlan, v: np.ndarray, f: np.ndarray, eps: float
) -> tuple[np.ndarray, np.ndarray]:
    """Directed boundary edges lying on an inner core face, with the opposite
    vertex's face index: returns (edges (e, 2) in face order, face ids (e,))."""
    de = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    fid = np.tile(np.arange(len(f)), 3)
    key = np.sort(de, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    once = counts[inv] == 1
    de, fid = de[once], fid[once]
    on = _on_inner_face(plan, v[de[:, 0]], eps) & _on_inner_face(plan, v[de[:, 1]], eps)
    return de[on], fid[on]


def _snap_seams(
    plan: TilingPlan, v: np.ndarray, f: np.ndarray, vowner: np.ndarray, tol: float
) -> tuple[np.ndarray, int]:
    """Move each seam vertex onto the nearest seam edge of a lower-numbered
    tile within ``tol`` (onto its endpoint when that is within a tenth of a
    voxel, so the coincident merge joins them)."""
    eps = 1e-6 * plan.voxel
    edges, _ = _seam_edges(plan, v, f, eps)
    if len(edges) == 0:
        return v, 0
    seam_v = np.unique(edges)
    a, b = v[edges[:, 0]], v[edges[:, 1]]
    eown = vowner[edges[:, 0]]
    seg_len = np.linalg.norm(b - a, axis=1)
    reach = tol + 0.5 * float(seg_len.max())
    tree = cKDTree(0.5 * (a + b))
    k = min(16, len(edges))
    dist, idx = tree.query(v[seam_v], k=k, distance_upper_bound=reach)
    idx = np.atleast_2d(idx.reshape(len(seam_v), k))
    valid = idx < len(edges)
    ii = np.where(valid, idx, 0)
    # only edges of a lower tile lying on a seam plane the vertex lies on (a
    # vertex near a tile corner must not jump onto the perpendicular seam)
    # and only from the face neighbour across that plane (not a diagonal tile)
    planes = _seam_planes(plan, v, eps)
    n_k = planes.shape[1] // 3
    eplane = planes[edges[:, 0]] & planes[edges[:, 1]]
    shared = (eplane[ii] & planes[seam_v][:, None, :]).reshape(*ii.shape, 3, n_k).any(axis=3)
    ijk = np.stack(np.unravel_index(np.arange(int(np.prod(plan.shape))), plan.shape), axis=1)
    differ = ijk[eown[ii]] != ijk[vowner[seam_v]][:, None, :]
    across = shared & differ & (differ.sum(axis=2) == 1)[..., None]
    lower = valid & across.any(axis=2) & (eown[ii] < vowner[seam_v][:, None])
    p = v[seam_v][:, None, :]
    ab = (b - a)[ii]
    t = np.einsum("mkj,mkj->mk", p - a[ii], ab) / np.maximum(
        np.einsum("mkj,mkj->mk", ab, ab), 1e-300
    )
    t = np.clip(t, 0.0, 1.0)
    foot = a[ii] + t[..., None] * ab
    d = np.linalg.norm(p - foot, axis=2)
    d = np.where(lower, d, np.inf)
    best = np.argmin(d, axis=1)
    rows = np.arange(len(seam_v))
    dbest = d[rows, best]
    ok = dbest <= tol
    if not ok.any():
        return v, 0
    target = foot[rows, best]
    tb = t[rows, best]
    e_best = ii[rows, best]
    # close to an endpoint: take the endpoint itself
    lb = seg_len[e_best]
    near_a = tb * lb < 0.1 * plan.voxel
    near_b = (1 - tb) * lb < 0.1 * plan.voxel
    target = np.where(near_a[:, None], a[e_best], target)
    target = np.where(near_b[:, None] & ~near_a[:, None], b[e_best], target)
    v = v.copy()
    v[seam_v[ok]] = target[ok]
    return v, int(ok.sum())


def _split_t_junctions(
    plan: TilingPlan,
    v: np.ndarray,
    f: np.ndarray,
    ftile: np.ndarray,
    eps: float,
    end: float,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Split seam edges at the seam vertices lying within ``eps`` of their
    inside (farther than ``end`` from both ends), each vertex into its nearest
    edge only, at most one edge per face per call (a fan from the opposite
    corner)."""
    edges, fid = _seam_edges(plan, v, f, 1e-6 * plan.voxel)
    if len(edges) == 0:
        return f, ftile, 0
    seam_v = np.unique(edges)
    a, b = v[edges[:, 0]], v[edges[:, 1]]
    seg_len = np.linalg.norm(b - a, axis=1)
    tree = cKDTree(v[seam_v])
    # candidate vertices within half an edge of each edge's midpoint
    lists = tree.query_ball_point(0.5 * (a + b), np.hypot(0.5 * seg_len, eps))
    counts = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
    if counts.sum() == 0:
        return f, ftile, 0
    e_of = np.repeat(np.arange(len(edges)), counts)
    cand = seam_v[np.concatenate([np.asarray(x, dtype=np.int64) for x in lists if len(x)])]
    ab = b[e_of] - a[e_of]
    t = np.einsum("ij,ij->i", v[cand] - a[e_of], ab) / np.maximum(seg_len[e_of] ** 2, 1e-300)
    foot = a[e_of] + t[:, None] * ab
    dist = np.linalg.norm(v[cand] - foot, axis=1)
    interior = (t * seg_len[e_of] > end) & ((1 - t) * seg_len[e_of] > end)
    # any seam vertex inside a seam edge on the same seam plane is a T-junction,
    # whichever tile it came from (after the seam merge a vertex may be shared)
    planes = _seam_planes(plan, v, 1e-6 * plan.voxel)
    pe = planes[edges[e_of, 0]] & planes[edges[e_of, 1]]
    same = (pe & planes[cand]).any(axis=1)
    hit = interior & same & (dist <= eps)
    if not hit.any():
        return f, ftile, 0
    e_of, cand, t, dist = e_of[hit], cand[hit], t[hit], dist[hit]
    # each vertex goes into its nearest edge
    order = np.lexsort((dist, cand))
    e_of, cand, t = e_of[order], cand[order], t[order]
    nearest = np.ones(len(cand), bool)
    nearest[1:] = cand[1:] != cand[:-1]
    e_of, cand, t = e_of[nearest], cand[nearest], t[nearest]
    # one split edge per face: keep the edge with the most hits of each face
    face = fid[e_of]
    per_edge = np.bincount(e_of, minlength=len(edges))
    edge_ok = np.zeros(len(edges), bool)
    e_hit = np.flatnonzero(per_edge)
    order = np.lexsort((-per_edge[e_hit], fid[e_hit]))
    e_sorted = e_hit[order]
    first = np.ones(len(e_sorted), bool)
    first[1:] = fid[e_sorted][1:] != fid[e_sorted][:-1]
    edge_ok[e_sorted[first]] = True
    sel = edge_ok[e_of]
    e_of, cand, t, face = e_of[sel], cand[sel], t[sel], face[sel]
    # fan: (a, c1, o), (c1, c2, o), ..., (ck, b, o) with o the opposite vertex
    order = np.lexsort((t, e_of))
    e_of, cand, face = e_of[order], cand[order], face[order]
    fv = f[face]
    ea = edges[e_of, 0]
    eb = edges[e_of, 1]
    opp = fv.sum(axis=1) - ea - eb  # the third vertex of the face
    start = np.ones(len(e_of), bool)
    start[1:] = e_of[1:] != e_of[:-1]
    prev = np.where(start, ea, np.roll(cand, 1))
    fans = np.stack([prev, cand, opp], axis=1)
    last = np.ones(len(e_of), bool)
    last[:-1] = e_of[1:] != e_of[:-1]
    closing = np.stack([cand[last], eb[last], opp[last]], axis=1)
    new_faces = np.concatenate([fans, closing])
    new_tile = np.concatenate([ftile[face], ftile[face[last]]])
    drop = np.zeros(len(f), bool)
    drop[np.unique(face)] = True
    f = np.concatenate([f[~drop], new_faces])
    ftile = np.concatenate([ftile[~drop], new_tile])
    return f, ftile, int(edge_ok.sum())


def _fill_seam_holes(
    plan: TilingPlan,
    v: np.ndarray,
    f: np.ndarray,
    ftile: np.ndarray,
    eps: float,
    *,
    max_edges: int = HOLE_EDGES,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Close the small holes the stitch leaves on a seam: simple boundary loops
    of at most ``max_edges`` edges, within a voxel of an inner core face, with
    a perimeter under ``HOLE_PERIMETER`` voxels, fanned from one vertex.

    Loops are walked undirected: two tiles' meshes need not agree on
    orientation (an unsigned field has none), so the fan's orientation is
    arbitrary.
    """
    be = boundary_edges(f)
    if len(be) < 3:
        return f, ftile, 0
    n = len(v)
    deg = np.bincount(be.ravel(), minlength=n)
    be = be[(deg[be[:, 0]] == 2) & (deg[be[:, 1]] == 2)]
    if len(be) < 3:
        return f, ftile, 0
    graph = coo_matrix((np.ones(len(be)), (be[:, 0], be[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    n_comp = label.max() + 1
    comp_edges = np.bincount(label[be[:, 0]], minlength=n_comp)
    near = _on_inner_face(plan, v, plan.voxel)
    comp_far = np.bincount(label[be.ravel()], weights=~near[be.ravel()], minlength=n_comp)
    length = np.linalg.norm(v[be[:, 1]] - v[be[:, 0]], axis=1)
    perim = np.bincount(label[be[:, 0]], weights=length, minlength=n_comp)
    good = (
        (comp_edges >= 3)
        & (comp_edges <= max_edges)
        & (comp_far == 0)
        & (perim <= HOLE_PERIMETER * plan.voxel)
    )
    be = be[good[label[be[:, 0]]]]
    if len(be) == 0:
        return f, ftile, 0
    # the two loop neighbours of every loop vertex
    both = np.concatenate([be, be[:, ::-1]])
    both = both[np.argsort(both[:, 0], kind="stable")]
    nb = np.full((n, 2), -1, dtype=np.int64)
    nb[both[0::2, 0], 0] = both[0::2, 1]
    nb[both[1::2, 0], 1] = both[1::2, 1]
    first = np.full(n_comp, n, dtype=np.int64)
    np.minimum.at(first, label[be.ravel()], be.ravel())
    loops = first[first < n]
    k = comp_edges[label[loops]]
    ring = np.empty((len(loops), max_edges), dtype=np.int64)
    ring[:, 0] = loops
    ring[:, 1] = nb[loops, 0]
    for j in range(2, max_edges):
        cur, prev = ring[:, j - 1], ring[:, j - 2]
        ring[:, j] = np.where(nb[cur, 0] == prev, nb[cur, 1], nb[cur, 0])
    # owner of the fill: the tile of the core holding the loop's centre
    inside = np.arange(max_edges)[None, :] < k[:, None]
    centre = (v[ring] * inside[..., None]).sum(axis=1) / k[:, None]
    owner = np.ravel_multi_index(
        np.clip(np.floor(centre / plan.core_size), 0, np.asarray(plan.shape) - 1)
        .astype(np.int64)
        .T,
        plan.shape,
    )
    new, new_owner = [], []
    for j in range(1, max_edges - 1):  # fan (v0, v_j, v_{j+1}) while j + 1 < k
        use = j + 1 < k
        if not use.any():
            break
        new.append(np.stack([ring[use, 0], ring[use, j], ring[use, j + 1]], axis=1))
        new_owner.append(owner[use])
    return np.concatenate([f, *new]), np.concatenate([ftile, *new_owner]), int(len(loops))


def _merge_seam_vertices(plan: TilingPlan, v: np.ndarray, f: np.ndarray, eps: float) -> np.ndarray:
    """Faces with seam vertices closer than ``eps`` relabelled to one of them."""
    on = np.flatnonzero(_on_inner_face(plan, v, 1e-6 * plan.voxel))
    if len(on) < 2:
        return f
    rep = _coincident(v[on], eps)
    label = np.arange(len(v))
    label[on] = on[rep]
    g = label[f]
    ok = (g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 2] != g[:, 0])
    # keep degenerate faces out of the seam detection (removed later anyway)
    return np.where(ok[:, None], g, f[:, [0, 0, 0]])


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


def _seam_planes(plan: TilingPlan, points: np.ndarray, tol: float) -> np.ndarray:
    """(n, 3 * max(shape)) bool: which inner core plane (axis, index) each point lies on."""
    rel = np.asarray(points, dtype=np.float64)
    c = plan.core_size
    n_k = max(plan.shape)
    out = np.zeros((len(rel), 3 * n_k), bool)
    for ax in range(3):
        if plan.shape[ax] < 2:
            continue
        k = np.clip(np.round(rel[:, ax] / c), 1, plan.shape[ax] - 1).astype(np.int64)
        on = np.abs(rel[:, ax] - k * c) <= tol
        out[np.flatnonzero(on), ax * n_k + k[on]] = True
    return out


def _on_inner_face(plan: TilingPlan, points: np.ndarray, tol: float) -> np.ndarray:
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
