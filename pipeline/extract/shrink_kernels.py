"""Compiled CPU kernels of the shrinking stage's first phase (trilinear field).

On a CPU the first phase of :func:`pipeline.extract.optimise.shrink_cover` (60
iterations of: trilinear |d| and gradient at every vertex, the uniform
Laplacian twice, one VectorAdam step) was about 20 element-wise torch passes
over the cover per iteration, each reading and writing a (v, 3) array: ~95 ms
an iteration for a 315k-vertex cover, half of the extraction's time on a
clean 50k-point cloud (issue 15). The same arithmetic, fused into two loops
over the vertices that keep each vertex's values in registers, is one read of
the stencils and the neighbour lists per iteration.

The kernels are serial on purpose: numba's parallel threading layers are not
safe under every way this library is run (forked tiling workers, threads of a
service), and one core already takes the phase from seconds to a fraction of
a second. The torch path (any device, any schedule) stays the reference:
``tests/pipeline/extract/test_shrink_kernels.py`` checks both agree.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def _neighbour_mean(a: np.ndarray, v: int, indptr, indices, nweights) -> tuple:
    """Row ``v`` of N a, N the neighbour-mean CSR matrix (float32 sums)."""
    s0 = s1 = s2 = np.float32(0.0)
    for e in range(indptr[v], indptr[v + 1]):
        u = indices[e]
        w = nweights[e]
        s0 += w * a[u, 0]
        s1 += w * a[u, 1]
        s2 += w * a[u, 2]
    return s0, s1, s2


@numba.njit(cache=True, fastmath=False, nogil=True)
def gradient_pass(
    x: np.ndarray,
    table: np.ndarray,
    origin: np.ndarray,
    pad: float,
    indptr: np.ndarray,
    indices: np.ndarray,
    nweights: np.ndarray,
    lap_w: np.ndarray,
    g: np.ndarray,
    y: np.ndarray,
    key: np.ndarray,
    corners: np.ndarray,
) -> None:
    """Trilinear gradient of ``table`` at each vertex into ``g``; y = w (x - N x).

    ``table`` is the padded |d| block (grid-index units), ``origin`` the full-grid
    index of its unpadded site (0, 0, 0); points are clamped to [pad, shape-1-pad]
    as :meth:`GridField.linear` clamps them. ``indptr/indices/nweights`` is the
    neighbour-mean CSR matrix N, ``lap_w`` the per-vertex Laplacian weights.
    ``key`` (v,) int64 and ``corners`` (v, 8) float32 keep each vertex's cell
    and its eight values between calls (start ``key`` at -1): a vertex rarely
    changes cell once the cover has moved in, so the random reads of the grid
    happen once per cell change, not per iteration.
    """
    nx, ny, nz = table.shape
    hi0, hi1, hi2 = nx - 1.0 - pad, ny - 1.0 - pad, nz - 1.0 - pad
    for v in range(x.shape[0]):
        p0 = min(max(x[v, 0] - origin[0] + pad, pad), hi0)
        p1 = min(max(x[v, 1] - origin[1] + pad, pad), hi1)
        p2 = min(max(x[v, 2] - origin[2] + pad, pad), hi2)
        f0, f1, f2 = math.floor(p0), math.floor(p1), math.floor(p2)
        tx, ty, tz = p0 - f0, p1 - f1, p2 - f2
        i, j, k = int(f0), int(f1), int(f2)
        cell = (i * ny + j) * nz + k
        c = corners[v]
        if key[v] != cell:
            key[v] = cell
            c[0], c[1] = table[i, j, k], table[i, j, k + 1]
            c[2], c[3] = table[i, j + 1, k], table[i, j + 1, k + 1]
            c[4], c[5] = table[i + 1, j, k], table[i + 1, j, k + 1]
            c[6], c[7] = table[i + 1, j + 1, k], table[i + 1, j + 1, k + 1]
        # the four (x, y) edges along z: value lerped in z and d/dz
        c000, c001, c010, c011 = c[0], c[1], c[2], c[3]
        c100, c101, c110, c111 = c[4], c[5], c[6], c[7]
        z00 = c000 + tz * (c001 - c000)
        z01 = c010 + tz * (c011 - c010)
        z10 = c100 + tz * (c101 - c100)
        z11 = c110 + tz * (c111 - c110)
        a0 = z00 + ty * (z01 - z00)
        a1 = z10 + ty * (z11 - z10)
        d00, d01, d10, d11 = c001 - c000, c011 - c010, c101 - c100, c111 - c110
        az0 = d00 + ty * (d01 - d00)
        az1 = d10 + ty * (d11 - d10)
        ay0, ay1 = z01 - z00, z11 - z10
        g[v, 0] = a1 - a0
        g[v, 1] = ay0 + tx * (ay1 - ay0)
        g[v, 2] = az0 + tx * (az1 - az0)
        m0, m1, m2 = _neighbour_mean(x, v, indptr, indices, nweights)
        w = lap_w[v]
        y[v, 0] = w * (x[v, 0] - m0)
        y[v, 1] = w * (x[v, 1] - m1)
        y[v, 2] = w * (x[v, 2] - m2)


@numba.njit(cache=True, fastmath=False, nogil=True)
def adam_pass(
    x: np.ndarray,
    g: np.ndarray,
    y: np.ndarray,
    indptr: np.ndarray,
    indices: np.ndarray,
    nweights: np.ndarray,
    lap2: float,
    m1: np.ndarray,
    m2: np.ndarray,
    beta1: float,
    beta2: float,
    scale: float,
    tolerance: float,
) -> int:
    """G = g + lap2 (y - N y); one VectorAdam step of ``x`` in place.

    Returns how many vertices' steps exceed ``tolerance`` (index units; the
    convergence check of :class:`ShrinkSchedule`), or 0 when ``tolerance`` < 0.
    """
    b1 = np.float32(1.0 - beta1)
    b2 = np.float32(1.0 - beta2)
    sc = np.float32(scale)
    l2 = np.float32(lap2)
    far = 0
    for v in range(x.shape[0]):
        n0, n1, n2 = _neighbour_mean(y, v, indptr, indices, nweights)
        G0 = g[v, 0] + l2 * (y[v, 0] - n0)
        G1 = g[v, 1] + l2 * (y[v, 1] - n1)
        G2 = g[v, 2] + l2 * (y[v, 2] - n2)
        q0 = m1[v, 0] + b1 * (G0 - m1[v, 0])
        q1 = m1[v, 1] + b1 * (G1 - m1[v, 1])
        q2 = m1[v, 2] + b1 * (G2 - m1[v, 2])
        m1[v, 0], m1[v, 1], m1[v, 2] = q0, q1, q2
        s = m2[v, 0] + b2 * ((G0 * G0 + G1 * G1 + G2 * G2) - m2[v, 0])
        m2[v, 0] = s
        den = math.sqrt(s) + np.float32(1e-12)
        x[v, 0] -= sc * q0 / den
        x[v, 1] -= sc * q1 / den
        x[v, 2] -= sc * q2 / den
        if tolerance >= 0.0 and math.sqrt(q0 * q0 + q1 * q1 + q2 * q2) > (tolerance / scale) * den:
            far += 1
    return far


@numba.njit(cache=True, inline="always")
def _catmull_rom(t: float) -> tuple:
    """Catmull-Rom weights and derivatives at t in [0, 1) (as ``interpolate``'s)."""
    t2 = t * t
    t3 = t2 * t
    w = (
        (-t3 + 2 * t2 - t) / 2,
        (3 * t3 - 5 * t2 + 2) / 2,
        (-3 * t3 + 4 * t2 + t) / 2,
        (t3 - t2) / 2,
    )
    dw = (
        (-3 * t2 + 4 * t - 1) / 2,
        (9 * t2 - 10 * t) / 2,
        (-9 * t2 + 8 * t + 1) / 2,
        (3 * t2 - 2 * t) / 2,
    )
    return w, dw


@numba.njit(cache=True, fastmath=False, nogil=True)
def project(
    x: np.ndarray, table_sq: np.ndarray, origin: np.ndarray, pad: float, passes: int
) -> None:
    """``passes`` Newton steps x -= g u / max(|g|^2, 1/4) of each vertex onto the
    zero set of sqrt(Catmull-Rom(d^2)), in place (what :meth:`GridField.cubic`
    and the projection loop of ``shrink_cover`` compute, one vertex at a time)."""
    nx, ny, nz = table_sq.shape
    hi0, hi1, hi2 = nx - 1.0 - pad, ny - 1.0 - pad, nz - 1.0 - pad
    for v in range(x.shape[0]):
        for _ in range(passes):
            p0 = min(max(x[v, 0] - origin[0] + pad, pad), hi0)
            p1 = min(max(x[v, 1] - origin[1] + pad, pad), hi1)
            p2 = min(max(x[v, 2] - origin[2] + pad, pad), hi2)
            f0, f1, f2 = math.floor(p0), math.floor(p1), math.floor(p2)
            wx, dwx = _catmull_rom(p0 - f0)
            wy, dwy = _catmull_rom(p1 - f1)
            wz, dwz = _catmull_rom(p2 - f2)
            i0, j0, k0 = int(f0) - 1, int(f1) - 1, int(f2) - 1
            s = gx = gy = gz = 0.0
            for a in range(4):
                sa = say = saz = 0.0
                for b in range(4):
                    cz = dcz = 0.0
                    for c in range(4):
                        val = table_sq[i0 + a, j0 + b, k0 + c]
                        cz += val * wz[c]
                        dcz += val * dwz[c]
                    sa += cz * wy[b]
                    say += cz * dwy[b]
                    saz += dcz * wy[b]
                s += sa * wx[a]
                gx += sa * dwx[a]
                gy += say * wx[a]
                gz += saz * wx[a]
            u = math.sqrt(max(s, 0.0) + 1e-6)
            gx, gy, gz = gx / (2 * u), gy / (2 * u), gz / (2 * u)
            step = u / max(gx * gx + gy * gy + gz * gz, 0.25)
            x[v, 0] -= gx * step
            x[v, 1] -= gy * step
            x[v, 2] -= gz * step
