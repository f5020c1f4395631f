"""The fill of :func:`pipeline.fill.fill_grid` as one compiled loop per site class.

The numpy rule in :mod:`pipeline.fill` works on whole strided slices of the
fine grid: about 40 float64 temporaries of n^3/8 sites per class, 2.2 s of a
clean 50k-point run's UDF stage at 255^3 on one core (issue 15), though only
the sites next to evaluated ones change. This visits each site of a class
once, skips known ones at the cost of a byte read, and computes the same
float64 arithmetic in the same order, so the values are identical (the numpy
code stays as the reference: ``tests/pipeline/test_fill.py`` compares both).
Serial, for the reasons of :mod:`pipeline.extract.shrink_kernels`.
"""

from __future__ import annotations

import numba
import numpy as np

#: the site classes in fill order: parities with 1, then 2, then 3 odd indices
#: (``np.ndindex(2, 2, 2)`` order within each), as ``fill_grid`` walks them
CLASSES = np.array(
    [p for n in (1, 2, 3) for p in np.ndindex(2, 2, 2) if sum(p) == n], dtype=np.int64
)


@numba.njit(cache=True, inline="always")
def _at(grid, i, j, k, axis, d):
    if axis == 0:
        return grid[i + d, j, k]
    if axis == 1:
        return grid[i, j + d, k]
    return grid[i, j, k + d]


@numba.njit(cache=True, nogil=True)
def fill_classes(
    grid: np.ndarray,
    known: np.ndarray,
    classes: np.ndarray,
    kink: bool,
    h: float,
    gate: float,
    partial: bool,
) -> int:
    """Fill ``grid`` in place class by class (see :func:`pipeline.fill.fill_grid`)."""
    n = grid.shape[0]
    filled = 0
    for c in range(classes.shape[0]):
        p0, p1, p2 = classes[c, 0], classes[c, 1], classes[c, 2]
        axes = np.empty(3, np.int64)
        na = 0
        for a in range(3):
            if classes[c, a] == 1:
                axes[na] = a
                na += 1
        # the main rule: every odd axis has both ends known
        for i in range(p0, n, 2):
            for j in range(p1, n, 2):
                for k in range(p2, n, 2):
                    if known[i, j, k]:
                        continue
                    acc = 0.0
                    ok = True
                    for q in range(na):
                        a = axes[q]
                        pos = i if a == 0 else (j if a == 1 else k)
                        if pos + 1 >= n:  # the strided slices stop at the last odd site
                            ok = False
                            break
                        if not (_at(known, i, j, k, a, -1) and _at(known, i, j, k, a, 1)):
                            ok = False
                            break
                        lo = np.float64(_at(grid, i, j, k, a, -1))
                        hi = np.float64(_at(grid, i, j, k, a, 1))
                        est = 0.5 * (lo + hi)
                        if kink and pos - 3 >= 0 and pos + 3 < n:
                            if _at(known, i, j, k, a, -3) and _at(known, i, j, k, a, 3):
                                if lo + hi < gate * 2.0 * h:
                                    lo3 = np.float64(_at(grid, i, j, k, a, -3))
                                    hi3 = np.float64(_at(grid, i, j, k, a, 3))
                                    ext = max(lo + 0.5 * (lo - lo3), hi + 0.5 * (hi - hi3))
                                    lower = max(max(lo, hi) - h, 0.0)
                                    upper = min(lo, hi) + h
                                    if lower <= upper:
                                        est = min(max(ext, lower), upper)
                        acc += est
                    if ok:
                        grid[i, j, k] = acc / na
                        known[i, j, k] = True
                        filled += 1
                        continue
                    if not partial:
                        continue
                    # else the mean of its known stencil neighbours (numpy's second
                    # pass over the class: the same value, as no site of a class
                    # reads another of its class)
                    total = 0.0
                    count = 0
                    for q in range(na):
                        a = axes[q]
                        for d in (-1, 1):
                            if _at(known, i, j, k, a, d):
                                total += np.float64(_at(grid, i, j, k, a, d))
                                count += 1
                    if count > 0:
                        grid[i, j, k] = total / count
                        known[i, j, k] = True
                        filled += 1
    return filled
