"""The local fits of :func:`pipeline.snap.snap_to_points` as one compiled loop.

Per vertex: Gaussian weights over its ``k`` nearest points, their weighted
centroid and covariance, the 3x3 eigenproblem (normal = smallest axis), and
either the plane's offset or a weighted least-squares height quadric
``z = a x^2 + b xy + c y^2 + d x + e y + f`` in that frame, evaluated under
the vertex. In numpy the quadric is a batch of 6x6 solves plus a dozen
(m, k, 6) temporaries (4.4 s for 172k vertices on a loaded core against 2.7 s
for the plane); here it is a few hundred flops per vertex in registers.
Serial, for the reasons of :mod:`pipeline.extract.shrink_kernels`.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .eig3 import solve_spd6, sorted_eig


@numba.njit(cache=True, nogil=True)
def local_fits(
    q: np.ndarray, nb: np.ndarray, d: np.ndarray, quadric: bool, ridge: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Signed move along the normal onto each vertex's local fit, and how well it fits.

    Parameters
    ----------
    q : (m, 3) float64
        Vertices.
    nb : (m, k, 3) float64
        Their ``k`` nearest input points, nearest first.
    d : (m, k) float64
        The distances to them.
    quadric : bool
        Fit a height quadric (True) or the plane through the weighted centroid.
    ridge : float
        Tikhonov weight on the quadric's curvature terms, in coordinates scaled
        by the k-th neighbour distance (keeps a fit over points along one scan
        line, or a handful of points, from bending arbitrarily).

    Returns
    -------
    shift : (m,) float64
        ``v' = v + shift * normal`` lies on the fit (0 where a quadric fit failed).
    normal : (m, 3) float64
    variation : (m,) float64
        Surface variation l0 / (l0 + l1 + l2) of the weighted neighbourhood.
    residual : (m,) float64
        Weighted RMS distance of the points from the fit, along the normal (the
        plane's is sqrt(l0)); NaN where a quadric fit failed.
    """
    m, k = d.shape
    shift = np.zeros(m)
    normal = np.zeros((m, 3))
    variation = np.zeros(m)
    residual = np.full(m, np.nan)
    w = np.empty(k)
    zs = np.empty(k)
    xs = np.empty(k)
    ys = np.empty(k)
    a = np.empty((3, 3))
    vec = np.empty((3, 3))
    lam = np.empty(3)
    order = np.empty(3, dtype=np.int64)
    mat = np.empty((6, 6))
    rhs = np.empty(6)
    row = np.empty(6)
    c = np.empty(3)
    for r in range(m):
        scale = max(d[r, k - 1], 1e-12)
        inv_s2 = 4.0 / (scale * scale)  # sigma = scale / 2
        tot = 0.0
        for i in range(k):
            w[i] = math.exp(-0.5 * d[r, i] * d[r, i] * inv_s2)
            tot += w[i]
        for i in range(k):
            w[i] /= tot
        for j in range(3):
            s = 0.0
            for i in range(k):
                s += w[i] * nb[r, i, j]
            c[j] = s
        for j in range(3):
            for jj in range(j, 3):
                s = 0.0
                for i in range(k):
                    s += w[i] * (nb[r, i, j] - c[j]) * (nb[r, i, jj] - c[jj])
                a[j, jj] = s
                a[jj, j] = s
        sorted_eig(a, vec, lam, order)
        n0, t1, t2 = order[0], order[1], order[2]
        variation[r] = lam[0] / max(lam[0] + lam[1] + lam[2], 1e-300)
        for j in range(3):
            normal[r, j] = vec[j, n0]
        # the vertex in the fit's frame
        zv = 0.0
        xv = 0.0
        yv = 0.0
        for j in range(3):
            dq = q[r, j] - c[j]
            zv += dq * vec[j, n0]
            xv += dq * vec[j, t1]
            yv += dq * vec[j, t2]
        if not quadric:
            shift[r] = -zv
            residual[r] = math.sqrt(max(lam[0], 0.0))
            continue
        xv /= scale
        yv /= scale
        for i in range(6):
            rhs[i] = 0.0
            for j in range(6):
                mat[i, j] = 0.0
        for i in range(k):
            x = 0.0
            y = 0.0
            z = 0.0
            for j in range(3):
                dp = nb[r, i, j] - c[j]
                z += dp * vec[j, n0]
                x += dp * vec[j, t1]
                y += dp * vec[j, t2]
            x /= scale
            y /= scale
            xs[i], ys[i], zs[i] = x, y, z
            row[0], row[1], row[2], row[3], row[4], row[5] = x * x, x * y, y * y, x, y, 1.0
            for p in range(6):
                rhs[p] += w[i] * row[p] * z
                for qq in range(p, 6):
                    mat[p, qq] += w[i] * row[p] * row[qq]
        for p in range(6):
            for qq in range(p):
                mat[p, qq] = mat[qq, p]
            mat[p, p] += 1e-12
        for p in range(3):
            mat[p, p] += ridge
        if not solve_spd6(mat, rhs):
            continue
        shift[r] = (
            rhs[0] * xv * xv
            + rhs[1] * xv * yv
            + rhs[2] * yv * yv
            + rhs[3] * xv
            + rhs[4] * yv
            + rhs[5]
        ) - zv
        ss = 0.0
        for i in range(k):
            x, y = xs[i], ys[i]
            e = zs[i] - (
                rhs[0] * x * x + rhs[1] * x * y + rhs[2] * y * y + rhs[3] * x + rhs[4] * y + rhs[5]
            )
            ss += w[i] * e * e
        residual[r] = math.sqrt(ss)
    return shift, normal, variation, residual
