"""Geometric UDF estimators from a patch alone (plane and quadric fits), the network's yardstick."""

from __future__ import annotations

import numpy as np


def _frames(patches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (m, 3) and PCA frame (m, 3, 3) of each patch, normal in the last column."""
    c = patches.mean(axis=1)
    x = patches - c[:, None, :]
    cov = np.einsum("mki,mkj->mij", x, x) / patches.shape[1]
    _, vec = np.linalg.eigh(cov)  # ascending eigenvalues
    return c, vec[:, :, ::-1]  # (tangent1, tangent2, normal)


def plane_udf(queries: np.ndarray, patches: np.ndarray) -> np.ndarray:
    """Distance from each query to the least-squares plane of its patch.

    Parameters
    ----------
    queries : (m, 3) float
    patches : (m, k, 3) float

    Returns
    -------
    (m,) float
    """
    q, p = _check(queries, patches)
    c, frame = _frames(p)
    return np.abs(np.einsum("mi,mi->m", q - c, frame[:, :, 2]))


def quadric_udf(queries: np.ndarray, patches: np.ndarray, *, grid: int = 48) -> np.ndarray:
    """Distance from each query to the least-squares quadric height field of its patch.

    In the patch's PCA frame, ``h = a x^2 + b xy + c y^2 + d x + e y + f`` is fitted
    to the points (ridge 1e-9 for degenerate patches); the distance is the minimum
    over a ``grid x grid`` sampling of the fitted surface over the patch's
    extent plus the query's own footprint (sampling error below 1 % of r).

    Parameters
    ----------
    queries : (m, 3) float
    patches : (m, k, 3) float

    Returns
    -------
    (m,) float
    """
    q, p = _check(queries, patches)
    c, frame = _frames(p)
    loc = np.einsum("mki,mij->mkj", p - c[:, None, :], frame)
    ql = np.einsum("mi,mij->mj", q - c, frame)
    x, y, h = loc[..., 0], loc[..., 1], loc[..., 2]
    a = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=-1)  # (m, k, 6)
    ata = np.einsum("mki,mkj->mij", a, a) + 1e-9 * np.eye(6)
    atb = np.einsum("mki,mk->mi", a, h)
    coef = np.linalg.solve(ata, atb[..., None])[..., 0]
    ext = np.maximum(np.abs(loc[..., :2]).max(axis=1), np.abs(ql[:, :2])).max(axis=1)  # (m,)
    t = np.linspace(-1.0, 1.0, grid)
    gx, gy = (g.ravel() for g in np.meshgrid(t, t, indexing="ij"))
    out = np.empty(len(q))
    for s in range(0, len(q), 1024):  # bounded memory; vectorised within each block
        e = ext[s : s + 1024, None]
        sx, sy = gx[None] * e, gy[None] * e
        cf = coef[s : s + 1024]
        sz = (
            cf[:, 0:1] * sx * sx
            + cf[:, 1:2] * sx * sy
            + cf[:, 2:3] * sy * sy
            + cf[:, 3:4] * sx
            + cf[:, 4:5] * sy
            + cf[:, 5:6]
        )
        qq = ql[s : s + 1024]
        d2 = (sx - qq[:, 0:1]) ** 2 + (sy - qq[:, 1:2]) ** 2 + (sz - qq[:, 2:3]) ** 2
        out[s : s + 1024] = np.sqrt(d2.min(axis=1))
    return out


def _check(queries: np.ndarray, patches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q = np.asarray(queries, dtype=np.float64)
    p = np.asarray(patches, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"queries must be (m, 3), got {q.shape}")
    if p.ndim != 3 or p.shape[2] != 3 or p.shape[0] != q.shape[0]:
        raise ValueError(f"patches must be (m, k, 3) with m = {q.shape[0]}, got {p.shape}")
    return q, p
