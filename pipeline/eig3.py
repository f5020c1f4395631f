"""Symmetric 3x3 eigenproblems and the 6x6 SPD solve of a quadric fit, compiled:
one owner for the kernels that need them.

LAPACK's batched ``eigh`` on (m, 3, 3) arrays pays a call per matrix; a few
cyclic Jacobi sweeps in registers solve a 3x3 to float64 precision in a
fraction of that. Used by the network's geometric features
(:mod:`pipeline.udf.geo_kernels`) and the sub-voxel snap (:mod:`pipeline.snap`,
:mod:`pipeline.snap_kernels`), both of which also fit a height quadric by
:func:`solve_spd6`.
Eigenvectors are defined up to sign (every caller uses them sign-free).
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def jacobi3(a: np.ndarray, vec: np.ndarray) -> None:
    """Eigen-decompose the symmetric 3x3 ``a`` in place: eigenvalues on its
    diagonal, eigenvectors in the columns of ``vec`` (unsorted)."""
    for i in range(3):
        for j in range(3):
            vec[i, j] = 1.0 if i == j else 0.0
    for _sweep in range(12):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        diag = a[0, 0] * a[0, 0] + a[1, 1] * a[1, 1] + a[2, 2] * a[2, 2]
        if off <= 1e-30 * diag or off == 0.0:
            return
        for p in range(2):
            for q in range(p + 1, 3):
                apq = a[p, q]
                if apq == 0.0:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * apq)
                t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(3):  # A <- A J (columns p, q)
                    akp, akq = a[k, p], a[k, q]
                    a[k, p] = c * akp - s * akq
                    a[k, q] = s * akp + c * akq
                for k in range(3):  # A <- J^T A (rows p, q)
                    apk, aqk = a[p, k], a[q, k]
                    a[p, k] = c * apk - s * aqk
                    a[q, k] = s * apk + c * aqk
                for k in range(3):
                    vkp, vkq = vec[k, p], vec[k, q]
                    vec[k, p] = c * vkp - s * vkq
                    vec[k, q] = s * vkp + c * vkq


@numba.njit(cache=True, inline="always")
def solve_spd6(m: np.ndarray, b: np.ndarray) -> bool:
    """Solve the symmetric positive definite 6x6 ``m x = b`` in place by Cholesky
    (``m`` becomes its factor, ``b`` the solution); False, with ``b`` untouched,
    when ``m`` is not positive definite."""
    for j in range(6):
        s = m[j, j]
        for p in range(j):
            s -= m[j, p] * m[j, p]
        if s <= 0.0:
            return False
        m[j, j] = math.sqrt(s)
        for i in range(j + 1, 6):
            s = m[i, j]
            for p in range(j):
                s -= m[i, p] * m[j, p]
            m[i, j] = s / m[j, j]
    for i in range(6):  # forward: L y = b
        s = b[i]
        for p in range(i):
            s -= m[i, p] * b[p]
        b[i] = s / m[i, i]
    for i in range(5, -1, -1):  # back: L^T x = y
        s = b[i]
        for p in range(i + 1, 6):
            s -= m[p, i] * b[p]
        b[i] = s / m[i, i]
    return True


@numba.njit(cache=True, inline="always")
def sorted_eig(a: np.ndarray, vec: np.ndarray, lam: np.ndarray, order: np.ndarray) -> None:
    """Eigenvalues of ``a`` ascending into ``lam`` and their column order into ``order``."""
    jacobi3(a, vec)
    d0, d1, d2 = a[0, 0], a[1, 1], a[2, 2]
    o0, o1, o2 = 0, 1, 2
    if d0 > d1:
        d0, d1, o0, o1 = d1, d0, o1, o0
    if d1 > d2:
        d1, d2, o1, o2 = d2, d1, o2, o1
    if d0 > d1:
        d0, d1, o0, o1 = d1, d0, o1, o0
    lam[0], lam[1], lam[2] = d0, d1, d2
    order[0], order[1], order[2] = o0, o1, o2


@numba.njit(cache=True, nogil=True)
def eigh3(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched ``np.linalg.eigh`` of (m, 3, 3) symmetric float64 matrices:
    eigenvalues ascending (m, 3), eigenvectors as columns (m, 3, 3)."""
    m = cov.shape[0]
    w = np.empty((m, 3))
    v = np.empty((m, 3, 3))
    a = np.empty((3, 3))
    vec = np.empty((3, 3))
    lam = np.empty(3)
    order = np.empty(3, dtype=np.int64)
    for r in range(m):
        for i in range(3):
            for j in range(3):
                a[i, j] = cov[r, i, j]
        sorted_eig(a, vec, lam, order)
        for c in range(3):
            w[r, c] = lam[c]
            for i in range(3):
                v[r, i, c] = vec[i, order[c]]
    return w, v
