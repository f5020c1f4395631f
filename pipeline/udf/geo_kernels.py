"""The network's geometric features (:func:`pipeline.udf.model.geometric_features`)
as one compiled loop over the patches, for CPU inference.

In torch the features are ~30 batched ops over (b, slots, 3) tensors plus two
batched LAPACK ``eigh`` of 3x3 matrices and a batched 6x6 solve: a third of
the UDF stage on a CPU (fandisk clean, one core: 2.0 of 6.3 s, ``eigh`` alone
0.8 s; issue 15). Per patch they are a few thousand flops, so one loop that
keeps a patch's sums in registers does them in a fraction of that. The 3x3
eigenproblems are solved by cyclic Jacobi rotations and the 6x6 system by
Cholesky, in float64; the torch code computes in float32, so values agree to
float32 rounding except where an eigenvalue is degenerate (then any normal of
the degenerate plane is as right as LAPACK's). The torch code stays the
reference (``tests/pipeline/udf/test_geo_kernels.py`` compares both) and runs
wherever gradients or another device are involved.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from pipeline.eig3 import solve_spd6 as _solve_spd6
from pipeline.eig3 import sorted_eig as _sorted_eig


@numba.njit(cache=True, inline="always")
def _weighted_cov(
    p: np.ndarray, w: np.ndarray, ns: int, c0: float, c1: float, c2: float, total: float, cov
) -> None:
    """cov = sum_i w_i (p_i - c)(p_i - c)^T / total over the first ``ns`` slots."""
    for i in range(3):
        for j in range(3):
            cov[i, j] = 0.0
    for i in range(ns):
        wi = float(w[i])
        x0, x1, x2 = p[i, 0] - c0, p[i, 1] - c1, p[i, 2] - c2
        cov[0, 0] += wi * x0 * x0
        cov[0, 1] += wi * x0 * x1
        cov[0, 2] += wi * x0 * x2
        cov[1, 1] += wi * x1 * x1
        cov[1, 2] += wi * x1 * x2
        cov[2, 2] += wi * x2 * x2
    cov[1, 0], cov[2, 0], cov[2, 1] = cov[0, 1], cov[0, 2], cov[1, 2]
    for i in range(3):
        for j in range(3):
            cov[i, j] /= total


@numba.njit(cache=True, nogil=True)
def geometric_features(
    qn: np.ndarray, pn: np.ndarray, m: np.ndarray, k_total: float, local_sigma: float
) -> np.ndarray:
    """(b, 12) float32 features of patches ``pn`` (b, s, 3) around ``qn`` (b, 3)
    with slot weights ``m`` (b, s); ``k_total`` is the K the weights sum to."""
    b, ns = pn.shape[0], pn.shape[1]
    out = np.zeros((b, 12), dtype=np.float32)
    eps = 1e-12
    inv2s2 = 1.0 / (2.0 * local_sigma * local_sigma)
    cov = np.empty((3, 3))
    vec = np.empty((3, 3))
    lam = np.empty(3)
    order = np.empty(3, dtype=np.int64)
    ata = np.empty((6, 6))
    rhs = np.empty(6)
    a6 = np.empty(6)
    coef = np.empty(6)
    gw = np.empty(ns)  # the Gaussian weights of one patch
    hvu = np.empty((ns, 3))  # its points in the PCA frame (height, v, u)
    for r in range(b):
        q0, q1, q2 = float(qn[r, 0]), float(qn[r, 1]), float(qn[r, 2])
        # centroid and covariance (weights count the copies)
        c0 = c1 = c2 = 0.0
        for i in range(ns):
            w = float(m[r, i])
            c0 += w * pn[r, i, 0]
            c1 += w * pn[r, i, 1]
            c2 += w * pn[r, i, 2]
        c0 /= k_total
        c1 /= k_total
        c2 /= k_total
        _weighted_cov(pn[r], m[r], ns, c0, c1, c2, k_total, cov)
        _sorted_eig(cov, vec, lam, order)
        n0, n1, n2 = vec[0, order[0]], vec[1, order[0]], vec[2, order[0]]
        e10, e11, e12 = vec[0, order[1]], vec[1, order[1]], vec[2, order[1]]
        e20, e21, e22 = vec[0, order[2]], vec[1, order[2]], vec[2, order[2]]
        d0, d1, d2 = q0 - c0, q1 - c1, q2 - c2
        hq = d0 * n0 + d1 * n1 + d2 * n2
        t0, t1, t2 = d0 - hq * n0, d1 - hq * n1, d2 - hq * n2
        tang = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        l0, l1, l2 = max(lam[0], 0.0), max(lam[1], 0.0), max(lam[2], 0.0)
        ls = l0 + l1 + l2 + eps
        # Gaussian-weighted PCA around q
        ws = 0.0
        cw0 = cw1 = cw2 = 0.0
        for i in range(ns):
            e0, e1, e2 = pn[r, i, 0] - q0, pn[r, i, 1] - q1, pn[r, i, 2] - q2
            w = math.exp(-(e0 * e0 + e1 * e1 + e2 * e2) * inv2s2) * m[r, i]
            gw[i] = w
            ws += w
            cw0 += w * pn[r, i, 0]
            cw1 += w * pn[r, i, 1]
            cw2 += w * pn[r, i, 2]
        ws += eps
        cw0 /= ws
        cw1 /= ws
        cw2 /= ws
        _weighted_cov(pn[r], gw, ns, cw0, cw1, cw2, ws, cov)
        # the first frame was copied out above: vec is free for the weighted one
        _sorted_eig(cov, vec, lam, order)
        nw0, nw1, nw2 = vec[0, order[0]], vec[1, order[0]], vec[2, order[0]]
        planew = abs((q0 - cw0) * nw0 + (q1 - cw1) * nw1 + (q2 - cw2) * nw2)
        w0, w1, w2 = max(lam[0], 0.0), max(lam[1], 0.0), max(lam[2], 0.0)
        wsum = w0 + w1 + w2 + eps
        # least-squares quadric height field h(u, v) in the first PCA frame
        for i in range(6):
            rhs[i] = 0.0
            for j in range(6):
                ata[i, j] = 1e-5 if i == j else 0.0
        for i in range(ns):
            w = float(m[r, i])
            x0, x1, x2 = pn[r, i, 0] - c0, pn[r, i, 1] - c1, pn[r, i, 2] - c2
            h = x0 * n0 + x1 * n1 + x2 * n2
            v = x0 * e10 + x1 * e11 + x2 * e12
            u = x0 * e20 + x1 * e21 + x2 * e22
            hvu[i, 0], hvu[i, 1], hvu[i, 2] = h, v, u  # the residual loop reuses them
            a6[0], a6[1], a6[2], a6[3], a6[4], a6[5] = u * u, u * v, v * v, u, v, 1.0
            for j in range(6):
                wa = w * a6[j]
                rhs[j] += wa * h
                for kk in range(j, 6):
                    ata[j, kk] += wa * a6[kk]
        for j in range(6):
            for kk in range(j):
                ata[j, kk] = ata[kk, j]
        # Cholesky solve (ata is SPD: a Gram matrix + 1e-5 I); zero where it is not
        for i in range(6):
            coef[i] = rhs[i]
        if not _solve_spd6(ata, coef):
            for i in range(6):
                coef[i] = 0.0
        resid = 0.0
        for i in range(ns):
            w = float(m[r, i])
            h, v, u = hvu[i, 0], hvu[i, 1], hvu[i, 2]
            fit = coef[0] * u * u + coef[1] * u * v + coef[2] * v * v
            fit += coef[3] * u + coef[4] * v + coef[5]
            resid += abs(fit - h) * w
        resid /= k_total
        hq_l = hq
        vq = d0 * e10 + d1 * e11 + d2 * e12
        uq = d0 * e20 + d1 * e21 + d2 * e22
        ca, cb, cc, cd, ce, cf = coef[0], coef[1], coef[2], coef[3], coef[4], coef[5]
        f = ca * uq * uq + cb * uq * vq + cc * vq * vq + cd * uq + ce * vq + cf
        fu = 2 * ca * uq + cb * vq + cd
        fv = cb * uq + 2 * cc * vq + ce
        quad = abs(hq_l - f) / math.sqrt(1 + fu * fu + fv * fv)
        vals = (
            abs(hq), tang, l0 / ls, l1 / ls, l2 / ls, planew,
            w0 / wsum, w1 / wsum, w2 / wsum, quad, resid, ws / k_total,
        )  # fmt: skip
        for j in range(12):
            x = vals[j]
            if math.isnan(x):
                x = 0.0
            elif math.isinf(x):
                x = 10.0 if x > 0 else 0.0
            out[r, j] = x
    return out
