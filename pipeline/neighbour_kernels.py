"""Fixed-radius nearest-neighbour lists on a cell grid, as one compiled loop.

The patch stage asks for the same thing a few hundred thousand times per run:
the (up to) ``k`` nearest points within a radius ``r`` of a grid site, sorted.
cKDTree answers it with a bounded heap walk of the tree per query; here the
points are binned once into cubic cells of side about ``r / 2`` (sorted by
cell, one start offset per cell) and each query scans the ``(2W + 1)^3`` cells
around its own, keeps the points within ``r`` and sorts those. On the EVAL
noisy chair's 60k queries (r = 0.03, k = 256) that is ~1.8x faster than
cKDTree with both cores (measured in session 11); the lists are the same (same
points, same float64 distances cast to float32; ties between equal distances
may come in another order).

Serial and ``nogil`` for the reasons of :mod:`pipeline.extract.shrink_kernels`;
:func:`pipeline.queries.gather_neighbours` runs it on both cores by splitting
the queries between Python threads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

#: The most cells a dense cell table may hold (int32 offsets: 32 MB); beyond it
#: the caller falls back to the tree.
MAX_CELLS = 8_000_000
#: The most points a query may expect to scan (see :meth:`CellIndex.crowded`).
MAX_SCAN = 4096


@dataclass(frozen=True)
class CellIndex:
    """Points sorted by cubic cell: ``order[start[c]:start[c + 1]]`` are the ids
    of the points in cell ``c = (ix * n + iy) * n + iz``."""

    points: np.ndarray  # (p, 3) float64, the tree's points
    order: np.ndarray  # (p,) int32
    start: np.ndarray  # (n^3 + 1,) int32
    lo: float
    cell: float
    n: int
    occupied: int  # cells holding at least one point

    @staticmethod
    def cell_for(radius: float) -> float:
        """Side of the cells for a search radius: r/2 rounded up to a quarter
        power of two (so within [r/2, 0.6 r], and a scan of two cells each side
        reaches r; 5 x 5 x 5 cells of r/2 scanned the fewest candidates in
        session 11's trials against 3^3 of r and 7^3 of r/3), shared by radii
        within 19 % of each other (the cache in
        :func:`pipeline.queries.gather_neighbours`)."""
        return 2.0 ** (math.ceil(4.0 * math.log2(radius / 2.0)) / 4.0)

    @classmethod
    def build(cls, points: np.ndarray, cell: float) -> CellIndex | None:
        """The index, or None when its table would exceed :data:`MAX_CELLS`."""
        pts = np.ascontiguousarray(points, dtype=np.float64)
        lo = float(pts.min()) - cell  # one empty cell of margin on the low side
        n = int((float(pts.max()) - lo) // cell) + 2
        if n**3 > MAX_CELLS or len(pts) >= 2**31:
            return None
        c = ((pts - lo) // cell).astype(np.int64)
        key = (c[:, 0] * n + c[:, 1]) * n + c[:, 2]
        order = np.argsort(key, kind="stable")
        start = np.searchsorted(key[order], np.arange(n**3 + 1)).astype(np.int32)
        occupied = int(np.count_nonzero(np.diff(start)))
        return cls(pts, order.astype(np.int32), start, lo, cell, n, occupied)

    def reach(self, radius: float) -> int:
        """Cells to scan on each side of a query's own cell for ``radius``."""
        return int(math.ceil(radius / self.cell))

    def crowded(self, radius: float) -> bool:
        """Whether a query would scan more than :data:`MAX_SCAN` points: a
        surface crosses about (2 reach + 1)^2 of the scanned cells. There the
        tree, which stops at the k nearest, is the faster search."""
        side = 2 * self.reach(radius) + 1
        return len(self.points) / max(self.occupied, 1) * side * side > MAX_SCAN


@numba.njit(cache=True, nogil=True)
def gather_sorted(
    pts: np.ndarray,
    order: np.ndarray,
    start: np.ndarray,
    lo: float,
    cell: float,
    n: int,
    reach: int,
    q: np.ndarray,
    radius: float,
    k: int,
    sentinel: int,
    index: np.ndarray,
    dist: np.ndarray,
    count: np.ndarray,
) -> None:
    """For each query row ``a`` of ``q``: the ``k`` nearest points within
    ``radius`` into ``index[a]`` / ``dist[a]`` (nearest first; ``sentinel`` /
    inf past the last) and the number within ``radius`` into ``count[a]``
    (which may exceed ``k``). Outputs are preallocated by the caller."""
    r2 = radius * radius
    cap = 256
    buf_i = np.empty(cap, np.int64)
    buf_d = np.empty(cap, np.float64)
    for a in range(q.shape[0]):
        qx, qy, qz = q[a, 0], q[a, 1], q[a, 2]
        cx = int((qx - lo) // cell)
        cy = int((qy - lo) // cell)
        cz = int((qz - lo) // cell)
        z0 = max(cz - reach, 0)
        z1 = min(cz + reach + 1, n)
        m = 0
        if z0 < z1:
            for ix in range(max(cx - reach, 0), min(cx + reach + 1, n)):
                for iy in range(max(cy - reach, 0), min(cy + reach + 1, n)):
                    base = (ix * n + iy) * n
                    for t in range(start[base + z0], start[base + z1]):
                        p = order[t]
                        dx = pts[p, 0] - qx
                        dy = pts[p, 1] - qy
                        dz = pts[p, 2] - qz
                        d2 = dx * dx + dy * dy + dz * dz
                        if d2 <= r2:
                            if m == cap:  # grow the scratch buffers
                                cap *= 2
                                ni = np.empty(cap, np.int64)
                                nd = np.empty(cap, np.float64)
                                ni[:m] = buf_i[:m]
                                nd[:m] = buf_d[:m]
                                buf_i, buf_d = ni, nd
                            buf_i[m] = p
                            buf_d[m] = d2
                            m += 1
        count[a] = m
        if m > 4 * k:  # a crowded ball: keep the k nearest before sorting
            kth = np.partition(buf_d[:m], k - 1)[k - 1]
            w = 0
            for t in range(m):
                if buf_d[t] <= kth:
                    buf_i[w] = buf_i[t]
                    buf_d[w] = buf_d[t]
                    w += 1
            m_sorted = w
        else:
            m_sorted = m
        if m_sorted > 0:
            s = np.argsort(buf_d[:m_sorted], kind="mergesort")
            for j in range(min(m_sorted, k)):
                index[a, j] = buf_i[s[j]]
                dist[a, j] = math.sqrt(buf_d[s[j]])
        for j in range(min(m_sorted, k), k):
            index[a, j] = sentinel
            dist[a, j] = np.inf
