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
"""

from __future__ import annotations

import numpy as np

from .queries import Neighbours

__all__ = ["build_patches", "hashed_uniform", "lattice_keys", "resample_columns"]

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
    r = np.broadcast_to(np.asarray(radius, dtype=np.float32), (m,))
    dup = np.broadcast_to(np.asarray(duplicate, dtype=bool), (m,))
    avail = np.isfinite(neighbours.dist).sum(axis=1)
    counts = np.maximum(neighbours.count_within(r), np.minimum(avail, min_points))
    ok = counts > 0
    if not ok.any():
        return np.zeros((m, k, 3), dtype=np.float32), counts
    rows = np.flatnonzero(ok) if not ok.all() else np.arange(m)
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
        # centroids of the patches' own points (columns < count), summed over the
        # (row, column) pairs inside each patch only, appended to the point table so
        # that one gather builds every patch
        gc = min(g, k)
        cc = np.minimum(c[crow], gc)
        rr, col = np.nonzero(np.arange(gc)[None, :] < cc[:, None])
        p = np.take(pts, index[crow, :gc][rr, col], axis=0)
        centre = np.zeros((nr, 3), dtype=np.float32)
        for i in range(3):
            centre[crow, i] = np.bincount(rr, p[:, i], minlength=len(crow)) / cc
        pts = np.concatenate([pts, centre])
    patch = np.take(pts, ids, axis=0)
    if len(rows) == m:
        return patch, counts
    out = np.zeros((m, k, 3), dtype=np.float32)
    out[rows] = patch
    return out, counts
