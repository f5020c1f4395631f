"""Radius neighbourhoods -> fixed-size K-point patches (the resampling rule).

Each query's patch is its points within r (at least ``min_points`` nearest, so a
shrunk radius never leaves a query without support), resampled to exactly K:

* more than K: a uniform **random** subset of K. Farthest-point sampling
  spreads points more evenly but costs a K-step loop per query; the network
  normalises each patch anyway, and random keeps patch time linear. With
  ``site_keys`` the subset is a hash of the query's site and the point's rank in
  its sorted list, not of the run's random stream: two tiles of a large scan
  that evaluate the same site from the same points then build the same patch
  and agree on its UDF, which is what lets their seams weld.
* fewer than K where sigma is low: padded with copies of the patch centroid (LoSF's
  inference rule); on a flat patch the centroid lies on the surface.
* fewer than K where sigma is high: the existing points are duplicated cyclically;
  on a curved or creased patch the centroid lies off the surface (inside the bend)
  and would act as a fake point pulling the predicted distance down.

Padding only repeats points, so :func:`build_sets` gives the same patches as
weighted sets: each distinct point once with its number of copies (a 20-point
patch padded with 108 centroids is 21 slots). The network evaluates them with
the per-point work done once per distinct point
(:meth:`pipeline.udf.UDFPredictor.predict` with ``weights``); the pipeline takes
them in size groups (:func:`grouped_sets`), :func:`build_patches` is the K-slot
reference (and the training data's form).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from .queries import Neighbours

__all__ = [
    "build_patches",
    "build_sets",
    "hashed_uniform",
    "lattice_keys",
    "grouped_sets",
    "resample_columns",
    "size_groups",
]

_MIX1, _MIX2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def lattice_keys(ijk: np.ndarray, seed: int = 0) -> np.ndarray:
    """(m,) uint64 keys of integer lattice positions (m, 3), mixed with ``seed``:
    the ``site_keys`` of :func:`build_patches` (equal positions, equal keys)."""
    u = np.asarray(ijk, dtype=np.int64).astype(np.uint64)
    with np.errstate(over="ignore"):
        return (
            u[:, 0] * _GOLDEN
            ^ u[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)
            ^ u[:, 2] * np.uint64(0x165667B19E3779F9)
            ^ np.uint64(seed) * np.uint64(0x27D4EB2F165667C5)
        )


def hashed_uniform(keys: np.ndarray, n: int) -> np.ndarray:
    """(m, n) uniforms in [0, 1) that depend only on each row's key and the column
    (splitmix64 finaliser): a random stream that is the same in every run and
    every tile for the same site."""
    x = np.asarray(keys, dtype=np.uint64)[:, None] * _GOLDEN + (
        np.arange(1, n + 1, dtype=np.uint64)[None, :] * _MIX2
    )
    with np.errstate(over="ignore"):
        x ^= x >> np.uint64(30)
        x *= _MIX1
        x ^= x >> np.uint64(27)
        x *= _MIX2
        x ^= x >> np.uint64(31)
    return (x >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def resample_columns(
    counts: np.ndarray,
    *,
    k: int,
    duplicate: np.ndarray,
    rng: np.random.Generator,
    keys: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Which neighbour of each list fills each of the K patch slots.

    Parameters
    ----------
    counts : (m,) int
        Points in each query's (sorted) list that belong to its patch; >= 1.
    k : int
        Patch size K.
    duplicate : (m,) bool
        Pad by duplicating points (True) or with the centroid (False).
    rng : numpy Generator
        For the random subset of lists longer than K (when ``keys`` is None).
    keys : (m,) int, optional
        A stable identity per list: the subset is :func:`hashed_uniform` of it.

    Returns
    -------
    columns : (m, k) int64
        Column in the neighbour list for each slot (slots of centroid padding
        hold column 0 and are flagged in ``centroid``).
    centroid : (m, k) bool
        Slots to fill with the patch centroid.
    """
    counts = np.asarray(counts, dtype=np.int64)
    if (counts < 1).any():
        raise ValueError("every patch needs at least one point")
    m = len(counts)
    slot = np.arange(k, dtype=np.int32)[None, :]
    c = counts[:, None].astype(np.int32)
    cols = np.where(duplicate[:, None], slot % c, np.minimum(slot, c - 1))
    centroid = (~duplicate[:, None]) & (slot >= c)
    big = np.flatnonzero(counts > k)
    if len(big):
        g = int(counts[big].max())
        u = rng.random((len(big), g)) if keys is None else hashed_uniform(keys[big], g)
        u[np.arange(g)[None, :] >= counts[big, None]] = 2.0  # outside the patch
        pick = np.sort(np.argpartition(u, k - 1, axis=1)[:, :k], axis=1)
        cols[big] = pick
        centroid[big] = False
    return cols, centroid if m else np.zeros((0, k), bool)


def _selection(
    neighbours: Neighbours,
    radius: np.ndarray | float,
    duplicate: np.ndarray | bool,
    min_points: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per query: the points of its patch (a prefix of its sorted list), whether it
    pads by duplication, and the rows that have any point."""
    m = len(neighbours)
    r = np.broadcast_to(np.asarray(radius, dtype=np.float32), (m,))
    dup = np.broadcast_to(np.asarray(duplicate, dtype=bool), (m,))
    avail = np.isfinite(neighbours.dist).sum(axis=1)
    counts = np.maximum(neighbours.count_within(r), np.minimum(avail, min_points))
    return counts, dup, np.flatnonzero(counts > 0)


def size_groups(counts: np.ndarray, k: int, bounds: tuple[int, ...] = (32, 64)) -> list[np.ndarray]:
    """Rows of queries grouped by the slots their weighted set needs (at most each of
    ``bounds``, then the rest): :func:`build_sets` of a group is as wide as its
    widest row, so one patch of 200 points no longer widens the whole chunk to K."""
    need = np.minimum(np.asarray(counts) + 1, k)
    edges = [b for b in bounds if b < k]
    g = np.searchsorted(np.asarray(edges), need, side="left")
    return [rows for i in range(len(edges) + 1) if len(rows := np.flatnonzero(g == i))]


def _centroids(pts: np.ndarray, index: np.ndarray, c: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(len(rows), 3) float32 centroid of the first ``c`` listed points of each row of
    ``index`` (summed over the (row, column) pairs inside each patch only)."""
    gc = index.shape[1]
    cc = np.minimum(c[rows], gc)
    rr, col = np.nonzero(np.arange(gc)[None, :] < cc[:, None])
    p = np.take(pts, index[rows][rr, col], axis=0)
    centre = np.zeros((len(rows), 3), dtype=np.float32)
    for i in range(3):
        centre[:, i] = np.bincount(rr, p[:, i], minlength=len(rows)) / cc
    return centre


def build_sets(
    points: np.ndarray,
    neighbours: Neighbours,
    radius: np.ndarray | float,
    *,
    k: int = 128,
    duplicate: np.ndarray | bool = False,
    min_points: int = 6,
    rng: np.random.Generator | None = None,
    site_keys: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The patches of :func:`build_patches` as weighted sets (same arguments).

    Returns
    -------
    points : (m, s, 3) float32
        s = min(K, longest patch + 1) slots: a patch's distinct points (a
        centroid-padded one: its points, then the centroid), then copies of its
        first slot.
    weights : (m, s) float32
        Copies of each slot in the K-slot patch (a row sums to K; 0 for the
        trailing copies, and for the whole row of an empty list).
    counts : (m,) int64
        As :func:`build_patches` (0: empty list, callers drop such queries).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    m = len(neighbours)
    counts, dup, rows = _selection(neighbours, radius, duplicate, min_points)
    if len(rows) == 0:
        return np.zeros((m, 1, 3), np.float32), np.zeros((m, 1), np.float32), counts
    patch, weights = _sets(points, neighbours, counts, dup, rows, k, rng, site_keys)
    if len(rows) == m:
        return patch, weights, counts
    out = np.zeros((m, patch.shape[1], 3), dtype=np.float32)
    out[rows] = patch
    w_out = np.zeros((m, patch.shape[1]), dtype=np.float32)
    w_out[rows] = weights
    return out, w_out, counts


def grouped_sets(
    points: np.ndarray,
    neighbours: Neighbours,
    radius: np.ndarray | float,
    *,
    k: int = 128,
    duplicate: np.ndarray | bool = False,
    min_points: int = 6,
    site_keys: np.ndarray | None = None,
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The :func:`build_sets` of the queries that have a point, in groups of similar
    size (:func:`size_groups`), each group as wide as its widest set: yields
    ``(rows, points, weights)``. Queries with no point in reach are left out (the
    pipeline fills them). Without ``site_keys`` each group draws its own random
    subsets (the pipeline always passes keys)."""
    counts, dup, rows = _selection(neighbours, radius, duplicate, min_points)
    rng = np.random.default_rng(0)
    pts = np.asarray(points, dtype=np.float32)  # once for every group
    for g in size_groups(counts[rows], k):
        patch, weights = _sets(pts, neighbours, counts, dup, rows[g], k, rng, site_keys)
        yield rows[g], patch, weights


def _sets(
    points: np.ndarray,
    neighbours: Neighbours,
    counts: np.ndarray,
    dup: np.ndarray,
    rows: np.ndarray,
    k: int,
    rng: np.random.Generator,
    site_keys: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted sets (see :func:`build_sets`) of the given ``rows`` (counts >= 1)."""
    c = counts[rows]
    d = dup[rows]
    big = c > k
    s = k if big.any() else int(min(k, (c + (~d)).max()))
    slot = np.arange(s, dtype=np.int64)[None, :]
    pts = np.asarray(points, dtype=np.float32)
    index = neighbours.index[rows, : min(s, neighbours.index.shape[1])]
    if index.shape[1] < s:
        index = np.pad(index, ((0, 0), (0, s - index.shape[1])))
    cs = c[:, None]
    # duplicated patches: slot j of the K is column j % c, so column j has
    # K // c copies, one more for j < K % c; centroid-padded: one each, then K - c
    w_dup = np.where(slot < cs, k // cs + (slot < k % cs), 0)
    w_cen = np.where(slot < cs, 1, np.where(slot == cs, k - cs, 0))
    weights = np.where(d[:, None], w_dup, w_cen).astype(np.float32)
    ids = np.where(slot < cs, index, index[:, :1])
    crow = np.flatnonzero(~d & ~big & (c < k))
    if len(crow):  # the centroid slot: appended to the point table, one gather for all
        ids[crow, c[crow]] = len(pts) + np.arange(len(crow))
        pts = np.concatenate([pts, _centroids(pts, index[:, : min(s, k)], c, crow)])
    brow = np.flatnonzero(big)
    if len(brow):  # longer than K: the random K-subset of build_patches, one copy each
        sk = None if site_keys is None else np.asarray(site_keys)[rows[brow]]
        cols, _ = resample_columns(c[brow], k=k, duplicate=d[brow], rng=rng, keys=sk)
        g = int(c[brow].max())
        lists = neighbours.index[rows[brow], :g]
        ids[brow] = np.take_along_axis(lists, cols, axis=1)
        weights[brow] = 1.0
    return np.take(pts, ids, axis=0), weights


def build_patches(
    points: np.ndarray,
    neighbours: Neighbours,
    radius: np.ndarray | float,
    *,
    k: int = 128,
    duplicate: np.ndarray | bool = False,
    min_points: int = 6,
    rng: np.random.Generator | None = None,
    site_keys: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """K-point patches of queries from their sorted neighbour lists.

    Parameters
    ----------
    points : (p, 3) float
    neighbours : Neighbours
        m sorted lists (from :func:`pipeline.queries.gather_neighbours`).
    radius : float or (m,) float
        Patch radius of each query.
    k : int
        Patch size K (the network's).
    duplicate : bool or (m,) bool
        Per query: pad by duplicating points instead of with the centroid.
    min_points : int
        A patch takes at least this many nearest points (when the list has them),
        even beyond its radius.
    rng : numpy Generator, optional
        Default ``np.random.default_rng(0)`` (deterministic).
    site_keys : (m,) int, optional
        A stable identity of each query's site (see :func:`resample_columns`);
        replaces ``rng``.

    Returns
    -------
    patches : (m, k, 3) float32
    counts : (m,) int64
        Distinct points in each patch before resampling (0: empty list, and that
        patch is all zeros; callers drop such queries).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    m = len(neighbours)
    counts, dup, rows = _selection(neighbours, radius, duplicate, min_points)
    if len(rows) == 0:
        return np.zeros((m, k, 3), dtype=np.float32), counts
    g = int(counts.max())  # the patch points are a prefix of the sorted lists
    c = counts[rows]
    d = dup[rows]
    nr = len(rows)
    # slot j of a centroid-padded patch holds list column j (j < count) or the
    # centroid: that is the list itself, padded, with no gather; only duplicated
    # and oversized patches need a column gather (resample_columns)
    index = neighbours.index[rows, : min(g, k)]
    if index.shape[1] < k:
        index = np.pad(index, ((0, 0), (0, k - index.shape[1])))
    slot = np.arange(k, dtype=np.int32)[None, :]
    pts = np.asarray(points, dtype=np.float32)
    n_pts = len(pts)
    cen = (~d[:, None]) & (slot >= c[:, None])
    ids = np.where(cen, n_pts + np.arange(nr, dtype=np.int32)[:, None], index)
    special = np.flatnonzero(d | (c > k))
    if len(special):
        sk = None if site_keys is None else np.asarray(site_keys)[rows[special]]
        cols, scen = resample_columns(c[special], k=k, duplicate=d[special], rng=rng, keys=sk)
        lists = neighbours.index[rows[special], :g]
        ids[special] = np.take_along_axis(lists, cols, axis=1)
        cen[special] = scen
    crow = np.flatnonzero(cen.any(axis=1))
    if len(crow):
        # centroids appended to the point table, so that one gather builds every patch
        centre = np.zeros((nr, 3), dtype=np.float32)
        centre[crow] = _centroids(pts, index[:, : min(g, k)], c, crow)
        pts = np.concatenate([pts, centre])
    patch = np.take(pts, ids, axis=0)
    if len(rows) == m:
        return patch, counts
    out = np.zeros((m, k, 3), dtype=np.float32)
    out[rows] = patch
    return out, counts
