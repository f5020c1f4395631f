"""Query sites: the fine grid, near-surface selection, neighbour lists, refinement sites.

Grid convention (exact for the fill's edge/face/cell structure)
---------------------------------------------------------------
A reconstruction at ``resolution = R`` (even, default 256) uses a *fine* grid of
``n = R - 1`` sites per axis (255 at R = 256) over ``[-0.5 - m, 0.5 + m]^3`` with
``m = 0.02 * 256 / R`` (LoSF's [-0.52, 0.52]^3 at 256), site ``(i, j, k)`` at
``lo + (i, j, k) * h``, ``h = (hi - lo) / (n - 1)``. The *coarse* grid (R/2 = 128
sites per axis) is the fine sites with all-even indices, so every other fine site
is exactly an edge midpoint (one odd index), a face centre (two) or a cell centre
(three) of the coarse lattice. Sites are named by their flat index
``(i * n + j) * n + k`` (C order, axis order x, y, z), the layout of the UDF grid
handed to the extractor.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from itertools import product

import numpy as np
from scipy.spatial import cKDTree

from .config import check_resolution
from .neighbour_kernels import CellIndex, gather_sorted

__all__ = [
    "Grid",
    "Neighbours",
    "near_surface_sites",
    "near_surface_neighbours",
    "point_scales",
    "supported_sites",
    "gather_neighbours",
    "refinement_sites",
]

#: Queries per cKDTree call: bounds the (chunk, k) result arrays (memory), not speed.
_CHUNK = 32768
#: Cap of the first kNN pass; lists that fill it are searched again with the full cap.
_FIRST_K = 64


def grid_margin(resolution: int) -> float:
    """Room around the unit cube, unit-cube units: 0.02 * 256 / resolution, i.e.
    the same 5 voxels at every resolution (LoSF's [-0.52, 0.52]^3 at 256). The
    tiler lays its tiles with the same margin."""
    return 0.02 * 256.0 / check_resolution(resolution)


@dataclass(frozen=True)
class Grid:
    """The fine sampling grid of a reconstruction (see the module notes).

    Attributes
    ----------
    n : int
        Fine sites per axis (odd); the coarse grid has (n + 1) / 2.
    lo, hi : float
        The cube's corners (same on every axis), unit-cube units.
    """

    n: int
    lo: float
    hi: float

    @classmethod
    def for_resolution(cls, resolution: int = 256, *, margin: float | None = None) -> Grid:
        """The grid of a nominal ``resolution`` (even, >= 8): n = resolution - 1.

        ``margin`` defaults to 0.02 * 256 / resolution, i.e. the same number of
        voxels (5) of room around the unit cube at every resolution.
        """
        resolution = check_resolution(resolution)
        if margin is None:
            margin = grid_margin(resolution)
        if margin < 0:
            raise ValueError(f"margin must be >= 0, got {margin}")
        return cls(n=int(resolution) - 1, lo=-0.5 - margin, hi=0.5 + margin)

    @property
    def h(self) -> float:
        """Fine-grid spacing."""
        return (self.hi - self.lo) / (self.n - 1)

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) float64: the extractor's ``bounds`` (first and last site)."""
        return np.array([[self.lo] * 3, [self.hi] * 3], dtype=np.float64)

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.n, self.n, self.n)

    def ijk(self, sites: np.ndarray) -> np.ndarray:
        """(m,) flat ids -> (m, 3) int64 indices."""
        return np.stack(np.unravel_index(np.asarray(sites, dtype=np.int64), self.shape), axis=1)

    def flat(self, ijk: np.ndarray) -> np.ndarray:
        """(m, 3) indices -> (m,) int64 flat ids (indices must be inside the grid)."""
        ijk = np.asarray(ijk, dtype=np.int64)
        return (ijk[:, 0] * self.n + ijk[:, 1]) * self.n + ijk[:, 2]

    def xyz(self, sites: np.ndarray) -> np.ndarray:
        """(m,) flat ids -> (m, 3) float64 positions."""
        return self.lo + self.ijk(sites) * self.h


@dataclass
class Neighbours:
    """Up to ``g`` nearest points of each query, sorted by distance.

    Attributes
    ----------
    index : (m, g) int32
        Point ids; ``n_points`` (one past the last) where there is none.
    dist : (m, g) float32
        Distances; ``inf`` where there is none.
    truncated : (m,) bool
        The list is full (``g`` = the gather cap), so points within the search
        radius may have been left out.
    """

    index: np.ndarray
    dist: np.ndarray
    truncated: np.ndarray

    def __len__(self) -> int:
        return len(self.index)

    def take(self, rows: np.ndarray) -> Neighbours:
        """The lists of some queries (a boolean mask or row ids)."""
        return Neighbours(self.index[rows], self.dist[rows], self.truncated[rows])

    @staticmethod
    def concat(parts: list[Neighbours], *, sentinel: int) -> Neighbours:
        """Stack lists of different widths (padding with ``sentinel`` / inf)."""
        if not parts:
            return Neighbours(
                np.full((0, 1), sentinel, np.int32),
                np.full((0, 1), np.inf, np.float32),
                np.zeros(0, bool),
            )
        g = max(p.index.shape[1] for p in parts)
        pad = [(0, 0), (0, 0)]
        idx = [
            np.pad(p.index, [pad[0], (0, g - p.index.shape[1])], constant_values=sentinel)
            for p in parts
        ]
        dst = [
            np.pad(p.dist, [pad[0], (0, g - p.dist.shape[1])], constant_values=np.inf)
            for p in parts
        ]
        return Neighbours(
            np.concatenate(idx), np.concatenate(dst), np.concatenate([p.truncated for p in parts])
        )

    def trim(self) -> Neighbours:
        """Drop the columns past the longest list (they hold no neighbour)."""
        g = max(int(np.isfinite(self.dist).sum(axis=1).max(initial=0)), 1)
        if g == self.index.shape[1]:
            return self
        return Neighbours(
            np.ascontiguousarray(self.index[:, :g]),
            np.ascontiguousarray(self.dist[:, :g]),
            self.truncated,
        )

    def count_within(self, radius: np.ndarray | float) -> np.ndarray:
        """(m,) int64: neighbours at distance <= radius (a prefix, the lists are sorted)."""
        r = np.broadcast_to(np.asarray(radius, dtype=np.float32), (len(self),))
        return (self.dist <= r[:, None]).sum(axis=1)


def _candidate_sites(points: np.ndarray, grid: Grid, *, step: int, radius: float) -> np.ndarray:
    """Lattice sites (indices multiple of ``step``) that *may* lie within ``radius``
    of a point: a superset, by block hashing.

    Blocks of ``b`` lattice steps with ``b * step * h >= radius``: a ball of that
    radius around a point reaches only the 27 blocks around the point's block, so
    the candidates are all lattice sites of the dilated set of occupied blocks.
    """
    spacing = step * grid.h
    b = max(1, int(np.ceil(radius / spacing)))
    m = (grid.n - 1) // step + 1  # lattice sites per axis
    nb = -(-m // b)  # blocks per axis
    blk = np.floor((points - grid.lo) / (b * spacing)).astype(np.int64)
    blk = np.unique(np.clip(blk, -1, nb), axis=0)
    offs = np.array(list(product((-1, 0, 1), repeat=3)), dtype=np.int64)
    blk = (blk[:, None, :] + offs[None, :, :]).reshape(-1, 3)
    blk = blk[((blk >= 0) & (blk < nb)).all(axis=1)]
    key = np.unique((blk[:, 0] * nb + blk[:, 1]) * nb + blk[:, 2])
    blk = np.stack(np.unravel_index(key, (nb, nb, nb)), axis=1)
    inner = np.array(list(product(range(b), repeat=3)), dtype=np.int64)
    lat = (blk[:, None, :] * b + inner[None, :, :]).reshape(-1, 3)
    lat = lat[(lat < m).all(axis=1)]
    return grid.flat(lat * step)


def point_scales(
    points: np.ndarray, tree: cKDTree, *, k: int, factor: float, cap: float, workers: int = -1
) -> np.ndarray:
    """The data's own scale at each point: ``factor`` x the distance to its
    ``k``-th nearest neighbour, capped at ``cap`` (unit-cube units).

    A patch whose radius is at least this around a point holds about ``k``
    points whatever the local density, so the thin half of a scan (far range,
    one strip instead of two, the far end of a single-view object) gets patches
    as full as the dense half instead of being dropped (issue 13).
    """
    kk = int(min(k + 1, len(points)))
    if kk < 2:
        return np.zeros(len(points))
    d, _ = tree.query(points, k=kk, workers=workers)
    return np.minimum(factor * d[:, kk - 1], cap)


def _bucket_rows(r: np.ndarray, base: float, ratio: float = 1.25) -> list[np.ndarray]:
    """Rows grouped by radius in geometric steps of ``ratio`` above ``base``: one
    fixed-radius tree query per group keeps dense sites' queries small."""
    b = np.ceil(np.log(np.maximum(r / base, 1.0)) / np.log(ratio) - 1e-9).astype(np.int64)
    order = np.argsort(b, kind="stable")
    cuts = np.flatnonzero(np.diff(b[order])) + 1
    return np.split(order, cuts)


def near_surface_neighbours(
    points: np.ndarray,
    tree: cKDTree,
    grid: Grid,
    *,
    step: int,
    radius: float,
    gather_radius: float | None = None,
    k: int = 256,
    min_neighbours: int = 5,
    point_scale: np.ndarray | None = None,
    chunk: int = _CHUNK,
    workers: int = -1,
) -> Iterator[tuple[np.ndarray, Neighbours, np.ndarray]]:
    """Near-surface sites of the ``step`` lattice with their neighbour lists, in chunks.

    A site is near the surface when more than ``min_neighbours`` points lie within
    its selection radius: ``radius`` (LoSF drops queries with 5 or fewer within
    r0), or, with ``point_scale``, max(radius, scale of its nearest point), so
    the band and the patches widen where the data is thin. Selection and
    gathering are one kNN search per chunk of candidate sites (block-hashed, see
    :func:`_candidate_sites`): far candidates find nothing and cost little.

    Parameters
    ----------
    points : (p, 3) float64
        The unit-cube cloud ``tree`` was built on.
    tree : cKDTree
    grid : Grid
    step : int
        2 for the coarse (128^3) lattice, 1 for the fine (256^3) grid.
    radius : float
        Selection radius, unit-cube units.
    gather_radius : float, optional
        Radius of the returned lists (>= ``radius``; default ``radius``); with
        ``point_scale`` it grows with each site's selection radius.
    k : int
        Gather cap per site.
    min_neighbours : int
        Keep sites with at least ``min_neighbours + 1`` points within their radius.
    point_scale : (p,) float, optional
        :func:`point_scales` of the points.
    chunk : int
        Candidate sites per tree query (bounds memory).

    Yields
    ------
    sites : (s,) int64
        Flat ids, increasing within and across chunks.
    neighbours : Neighbours
        Their sorted lists within the gather radius.
    scale : (s,) float64
        The data scale at each site (its nearest point's ``point_scale``; 0
        without one): patch radii are at least this.
    """
    if step not in (1, 2):
        raise ValueError(f"step must be 1 (fine) or 2 (coarse), got {step}")
    if radius <= 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    gather_radius = radius if gather_radius is None else gather_radius
    if gather_radius < radius:
        raise ValueError(f"gather_radius {gather_radius} must be >= radius {radius}")
    if len(points) <= min_neighbours:
        return
    factor = gather_radius / radius
    if point_scale is None:
        cand = _candidate_sites(points, grid, step=step, radius=radius)
        r_max = radius
    else:  # candidates per scale group: a thin region's wide band costs only there
        scale = np.asarray(point_scale, dtype=np.float64)
        sel = np.maximum(scale, radius)
        r_max = float(sel.max())
        cand = np.unique(
            np.concatenate(
                [
                    _candidate_sites(points[g], grid, step=step, radius=float(sel[g].max()))
                    for g in _bucket_rows(sel, radius, ratio=2.0)
                ]
            )
        )
    cand = np.sort(cand)
    k = max(int(k), min_neighbours + 1)
    for start in range(0, len(cand), chunk):
        sites = cand[start : start + chunk]
        # cheap 1-NN pre-filter: a site with no point within its radius cannot
        # qualify, and the full gather is costly only on the sites that remain
        d1, i1 = tree.query(
            grid.xyz(sites), k=1, distance_upper_bound=r_max * (1 + 1e-6), workers=workers
        )
        found = np.isfinite(d1)
        sites, d1, i1 = sites[found], d1[found], i1[found]
        if point_scale is None:
            site_scale = np.zeros(len(sites))
        else:
            site_scale = scale[i1]
            near = d1 <= np.maximum(site_scale, radius) * (1 + 1e-6)
            sites, site_scale = sites[near], site_scale[near]
        if len(sites) == 0:
            continue
        sel_r = np.maximum(site_scale, radius)
        xyz = grid.xyz(sites)
        if point_scale is None or np.all(sel_r == radius):
            nb = gather_neighbours(tree, xyz, radius=gather_radius, k=k, workers=workers)
        else:
            parts, rows = [], []
            for g in _bucket_rows(sel_r, radius):
                r_g = float(sel_r[g].max()) * factor
                parts.append(gather_neighbours(tree, xyz[g], radius=r_g, k=k, workers=workers))
                rows.append(g)
            nb = Neighbours.concat(parts, sentinel=len(points)).take(
                np.argsort(np.concatenate(rows))
            )
            # every list reaches exactly its own site's gather radius
            beyond = nb.dist > (sel_r * factor)[:, None] * (1 + 1e-6)
            nb = Neighbours(
                np.where(beyond, len(points), nb.index).astype(np.int32),
                np.where(beyond, np.inf, nb.dist).astype(np.float32),
                nb.truncated,
            )
        keep = nb.count_within(sel_r) > min_neighbours
        if keep.any():
            nb = nb.take(keep)
            yield sites[keep], nb.trim(), site_scale[keep]


def near_surface_sites(
    points: np.ndarray,
    tree: cKDTree,
    grid: Grid,
    *,
    step: int,
    radius: float,
    min_neighbours: int = 5,
    workers: int = -1,
) -> np.ndarray:
    """Flat ids (sorted int64) of the near-surface sites of the ``step`` lattice.

    See :func:`near_surface_neighbours`; this keeps only the sites.
    """
    parts = [
        s
        for s, _, _ in near_surface_neighbours(
            points,
            tree,
            grid,
            step=step,
            radius=radius,
            k=min_neighbours + 1,
            min_neighbours=min_neighbours,
            chunk=4 * _CHUNK,
            workers=workers,
        )
    ]
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


def supported_sites(
    tree: cKDTree,
    xyz: np.ndarray,
    *,
    radius: float,
    min_neighbours: int,
    point_scale: np.ndarray | None = None,
    workers: int = -1,
) -> np.ndarray:
    """Whether each of the positions ``xyz`` passes the near-surface selection of
    :func:`near_surface_neighbours`: more than ``min_neighbours`` points within
    max(``radius``, the ``point_scale`` of its nearest point).

    Why: the adaptive grid selects only its coarse sites by that rule; the fine
    sites between them are refined or filled whatever data lies around them,
    where the baseline's field stops (FAR) at every fine site the rule rejects.
    Asked here of those fine sites, the two modes stop the field at the same
    data. One kNN search of ``min_neighbours + 1`` points per position: the
    rule holds where the last of them is within the selection radius.
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    n = tree.n
    if n <= min_neighbours or len(xyz) == 0:
        return np.zeros(len(xyz), dtype=bool)
    d, i = tree.query(xyz, k=min_neighbours + 1, workers=workers)
    d, i = d.reshape(len(xyz), -1), i.reshape(len(xyz), -1)
    sel = np.full(len(xyz), float(radius))
    if point_scale is not None:
        sel = np.maximum(np.asarray(point_scale, dtype=np.float64)[i[:, 0]], radius)
    return d[:, min_neighbours] <= sel * (1 + 1e-6)


def gather_neighbours(
    tree: cKDTree,
    queries: np.ndarray,
    *,
    radius: float,
    k: int = 256,
    workers: int = -1,
    search: str = "auto",
) -> Neighbours:
    """The ``k`` nearest points within ``radius`` of each query, sorted.

    The tree's points binned on a cell grid (:mod:`pipeline.neighbour_kernels`,
    cached for the last tree and cell size) are scanned by one compiled loop per
    core; where that table would be too large (a radius tiny against the
    cloud's extent) or crowded, and with ``search="tree"`` (the reference), the
    tree answers (:func:`_gather_tree`). Columns past the largest count are
    trimmed.

    Parameters
    ----------
    tree : cKDTree
    queries : (m, 3) float
    radius : float
    k : int
        The gather cap (the patch size K is subsampled from these).
    workers : int
        Threads (-1: every core this process may use).
    search : {"auto", "tree"}
        The cell grid where it pays, or always the tree.

    Returns
    -------
    Neighbours
    """
    queries = np.ascontiguousarray(queries, dtype=np.float64)
    m = len(queries)
    k = int(min(k, max(tree.n, 1)))
    ub = radius * (1 + 1e-6)
    if search not in ("auto", "tree"):
        raise ValueError(f"search must be 'auto' or 'tree', got {search!r}")
    cells = _cell_index(tree, ub) if m and tree.n and search == "auto" else None
    if cells is None or cells.crowded(ub):
        return _gather_tree(tree, queries, ub, k, workers)
    reach = cells.reach(ub)
    # the lists' width from a sample (writing k columns for lists of 40 points
    # would cost more than the search); the few longer lists are searched again
    sample = queries[:: max(1, m // 512)]
    _, _, c = _gather_cells(cells, reach, sample, ub, k, tree.n, 1)
    width = int(min(k, max(8, 1.5 * c.max())))
    index, dist, count = _gather_cells(cells, reach, queries, ub, width, tree.n, workers)
    long = np.flatnonzero(count > width)
    if len(long):
        i2, d2, _ = _gather_cells(cells, reach, queries[long], ub, k, tree.n, workers)
        g = int(min(count.max(), k))
        index = np.pad(index, ((0, 0), (0, g - width)), constant_values=tree.n)
        dist = np.pad(dist, ((0, 0), (0, g - width)), constant_values=np.inf)
        index[long], dist[long] = i2[:, :g], d2[:, :g]
    return Neighbours(index, dist, count >= k).trim()


def _gather_cells(
    cells: CellIndex,
    reach: int,
    queries: np.ndarray,
    radius: float,
    width: int,
    sentinel: int,
    workers: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`pipeline.neighbour_kernels.gather_sorted` over ``workers`` threads."""
    m = len(queries)
    index = np.empty((m, width), dtype=np.int32)
    dist = np.empty((m, width), dtype=np.float32)
    count = np.empty(m, dtype=np.int64)
    cut = np.linspace(0, m, max(1, min(_n_workers(workers), m // 2048)) + 1).astype(int)

    def part(i: int) -> None:
        sl = slice(cut[i], cut[i + 1])
        gather_sorted(
            cells.points, cells.order, cells.start, cells.lo, cells.cell, cells.n,
            reach, queries[sl], radius, width, sentinel, index[sl], dist[sl], count[sl],
        )  # fmt: skip

    if len(cut) == 2:
        part(0)
    else:
        with ThreadPoolExecutor(len(cut) - 1) as pool:
            list(pool.map(part, range(len(cut) - 1)))
    return index, dist, count


def _gather_tree(tree: cKDTree, queries: np.ndarray, ub: float, k: int, workers: int) -> Neighbours:
    """:func:`gather_neighbours` by cKDTree (``ub``: the radius with its slack,
    ``k`` already capped): one kNN query with an upper bound, first with a small
    cap (64) and again with ``k`` only for the lists that came back full, so the
    (m, k) result arrays stay small on ordinary densities."""
    m = len(queries)
    first = min(k, _FIRST_K)
    index = np.full((m, first), tree.n, dtype=np.int32)
    dist = np.full((m, first), np.inf, dtype=np.float32)
    for start in range(0, m, _CHUNK):
        sl = slice(start, min(start + _CHUNK, m))
        d, i = tree.query(queries[sl], k=first, distance_upper_bound=ub, workers=workers)
        dist[sl] = np.asarray(d).reshape(-1, first)
        index[sl] = np.asarray(i).reshape(-1, first)
    full = np.flatnonzero(np.isfinite(dist[:, first - 1])) if k > first else np.zeros(0, int)
    if len(full):
        d, i = tree.query(queries[full], k=k, distance_upper_bound=ub, workers=workers)
        g = int(np.isfinite(d).sum(axis=1).max())
        dist = np.pad(dist, ((0, 0), (0, g - first)), constant_values=np.inf)
        index = np.pad(index, ((0, 0), (0, g - first)), constant_values=tree.n)
        dist[full] = d[:, :g]
        index[full] = i[:, :g]
    counts = np.isfinite(dist).sum(axis=1)
    return Neighbours(index, dist, counts >= k).trim()


#: The last cell index built: (tree, cell side, index); a run asks for one tree.
_LAST_CELLS: tuple[cKDTree, float, CellIndex | None] | None = None


def _cell_index(tree: cKDTree, radius: float) -> CellIndex | None:
    """The cell index of ``tree``'s points for ``radius`` (cached), or None."""
    global _LAST_CELLS
    cell = CellIndex.cell_for(radius)
    last = _LAST_CELLS
    if last is not None and last[0] is tree and last[1] == cell:
        return last[2]
    cells = CellIndex.build(tree.data, cell)
    _LAST_CELLS = (tree, cell, cells)
    return cells


def _n_workers(workers: int) -> int:
    """Threads for ``workers`` (-1: the cores this process may run on)."""
    if workers > 0:
        return workers
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def refinement_sites(
    grid: Grid, parents: np.ndarray, *, priority: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The fine sites of the 3x3x3 blocks around coarse sites, without duplicates.

    Parameters
    ----------
    grid : Grid
    parents : (p,) int64
        Flat ids of coarse sites (all indices even).
    priority : (p,) float, optional
        Where blocks overlap, a site is given to the parent with the highest
        priority (the largest curvature, so it gets the smallest radius); ties
        and ``None`` go to the first parent.

    Returns
    -------
    sites : (s,) int64
        Sorted flat ids of the new sites (the parents themselves excluded; the
        26 others of a block all have an odd index, so none is a coarse site).
    parent : (s,) int64
        For each site, the row in ``parents`` it belongs to.
    """
    parents = np.asarray(parents, dtype=np.int64)
    if len(parents) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pijk = grid.ijk(parents)
    if (pijk % 2).any():
        raise ValueError("refinement parents must be coarse sites (all indices even)")
    offs = np.array([o for o in product((-1, 0, 1), repeat=3) if any(o)], dtype=np.int64)
    cijk = (pijk[:, None, :] + offs[None, :, :]).reshape(-1, 3)
    owner = np.repeat(np.arange(len(parents)), len(offs))
    inside = ((cijk >= 0) & (cijk < grid.n)).all(axis=1)
    cijk, owner = cijk[inside], owner[inside]
    flat = grid.flat(cijk)
    pri = np.zeros(len(parents)) if priority is None else np.asarray(priority, dtype=np.float64)
    # sort by site, then by descending priority, then by parent order: first of each wins
    order = np.lexsort((owner, -pri[owner], flat))
    flat, owner = flat[order], owner[order]
    first = np.ones(len(flat), dtype=bool)
    first[1:] = flat[1:] != flat[:-1]
    return flat[first], owner[first]
