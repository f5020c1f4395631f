"""Mesh connectivity with arrays: edges, face adjacency, components, manifold repair."""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph


def face_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Undirected edges of a triangle mesh and which faces use them.

    Parameters
    ----------
    faces : (f, 3) int

    Returns
    -------
    edges : (e, 2) int64
        Unique edges, each sorted (a < b).
    edge_of_corner : (f, 3) int64
        Edge index of face side (v0 v1), (v1 v2), (v2 v0).
    counts : (e,) int64
        Number of faces on each edge (2 for a manifold interior edge).
    """
    faces = np.asarray(faces, dtype=np.int64)
    a = np.minimum(faces, np.roll(faces, -1, axis=1)).ravel()
    b = np.maximum(faces, np.roll(faces, -1, axis=1)).ravel()
    # one int64 key per edge: a 1-D unique is many times faster than unique(axis=0)
    base = int(faces.max()) + 1 if faces.size else 1
    keys, inverse, counts = np.unique(a * base + b, return_inverse=True, return_counts=True)
    edges = np.stack([keys // base, keys % base], axis=1)
    return edges, inverse.reshape(-1, 3).astype(np.int64), counts.astype(np.int64)


def face_adjacency(
    faces: np.ndarray, edge_of_corner: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of faces sharing an edge, with that edge.

    ``edge_of_corner`` (from ``face_edges``) saves recomputing the edges.

    Returns
    -------
    pairs : (p, 2) int64
        Face pairs; an edge with k faces gives k - 1 pairs (consecutive ones).
    edge_ids : (p,) int64
        The shared edge of each pair (index into ``face_edges(faces)[0]``).
    """
    eoc = face_edges(faces)[1] if edge_of_corner is None else edge_of_corner
    e = eoc.ravel()
    f = np.repeat(np.arange(len(faces), dtype=np.int64), 3)
    order = np.argsort(e, kind="stable")
    e, f = e[order], f[order]
    same = e[1:] == e[:-1]
    return np.stack([f[:-1][same], f[1:][same]], axis=1), e[1:][same]


def face_components(faces: np.ndarray, pairs: np.ndarray | None = None) -> np.ndarray:
    """Label of the edge-connected component of each face, (f,) int64.

    ``pairs`` (from ``face_adjacency``) saves recomputing the adjacency.
    """
    n = len(faces)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if pairs is None:
        pairs, _ = face_adjacency(faces)
    graph = sparse.coo_matrix(
        (np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n)
    )
    _, labels = csgraph.connected_components(graph, directed=False)
    return labels.astype(np.int64)


def euler_characteristic(faces: np.ndarray) -> int:
    """V - E + F over the vertices that faces use."""
    if len(faces) == 0:
        return 0
    edges, _, _ = face_edges(faces)
    return int(len(np.unique(faces)) - len(edges) + len(faces))


def non_manifold_edge_count(faces: np.ndarray) -> int:
    """Number of edges with more than two faces."""
    if len(faces) == 0:
        return 0
    return int((face_edges(faces)[2] > 2).sum())


def boundary_edge_count(faces: np.ndarray) -> int:
    """Number of edges with exactly one face (the open boundary)."""
    if len(faces) == 0:
        return 0
    return int((face_edges(faces)[2] == 1).sum())


def drop_non_manifold_edges(faces: np.ndarray) -> np.ndarray:
    """Remove faces beyond the first two on each edge with more than two faces.

    Returns the kept-face mask, (f,) bool.
    """
    keep = np.ones(len(faces), dtype=bool)
    while True:
        sub = faces[keep]
        _, eoc, counts = face_edges(sub)
        bad = counts[eoc] > 2  # (f', 3)
        if not bad.any():
            return keep
        # on each bad edge keep its two lowest face ids
        e = eoc[bad]
        f = np.nonzero(bad)[0]
        order = np.lexsort((f, e))
        e, f = e[order], f[order]
        first = np.r_[True, e[1:] != e[:-1]]
        start = np.maximum.accumulate(np.where(first, np.arange(len(e)), 0))
        rank = np.arange(len(e)) - start
        drop = np.unique(f[rank >= 2])
        idx = np.nonzero(keep)[0]
        keep[idx[drop]] = False


def split_non_manifold_vertices(
    vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Give each fan of faces around a vertex its own copy of the vertex.

    A vertex whose faces form two or more fans (connected through edges at that
    vertex) is non-manifold; duplicating it per fan makes the mesh manifold
    without removing any face. Corners (face, vertex) are nodes; two corners of
    one vertex are joined when their faces share an edge through the vertex.

    Parameters
    ----------
    vertices : (v, 3) float
    faces : (f, 3) int, edge-manifold

    Returns
    -------
    vertices : (v', 3) float
    faces : (f, 3) int64
    """
    f = len(faces)
    if f == 0:
        return vertices, faces
    edges, eoc, _ = face_edges(faces)
    pairs, edge_ids = face_adjacency(faces, eoc)
    # corner id = face * 3 + position of the vertex in that face
    rows, cols = [], []
    for end in (0, 1):
        v = edges[edge_ids, end]
        pa = np.argmax(faces[pairs[:, 0]] == v[:, None], axis=1)
        pb = np.argmax(faces[pairs[:, 1]] == v[:, None], axis=1)
        rows.append(pairs[:, 0] * 3 + pa)
        cols.append(pairs[:, 1] * 3 + pb)
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = sparse.coo_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(3 * f, 3 * f))
    _, fan = csgraph.connected_components(graph, directed=False)
    corner_vertex = faces.ravel()
    # a new vertex per (vertex, fan); fans never span two vertices by construction
    uniq, first, inverse = np.unique(fan, return_index=True, return_inverse=True)
    new_vertices = vertices[corner_vertex[first]]
    return new_vertices, inverse.reshape(-1, 3).astype(np.int64)


def compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop vertices no face uses and renumber."""
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    return vertices[used], remap[faces].astype(np.int64)
