"""Sub-voxel refinement: bring the extracted vertices onto the surface the points define.

DCUDF's vertices sit on the learned field's zero set, which on clean data is
within a fraction of a voxel of the surface but not on it; ball pivoting
interpolates the points and so sits at the sampling floor (issue 14). This
step moves each vertex along the normal of a robust local plane fit of its
nearest input points, onto that plane:

    v' = v + clip(n . (c - v), -max_shift, max_shift) n

with c the Gaussian-weighted centroid and n the normal (smallest principal
axis) of the ``k`` nearest points. Where that neighbourhood is not a plane (a
crease, a corner, two close sheets: surface variation above ``max_variation``)
the vertex is left where the field put it, so features are not rounded off;
on noisy input the plane is a local average of the noise, so the step smooths
rather than roughens. Vectorised: one kNN query and a batch of 3x3 problems.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .eig3 import eigh3

__all__ = ["snap_to_points"]

#: Points per local plane fit.
SNAP_K = 12
#: Above this surface variation l0 / (l0 + l1 + l2) the neighbourhood is not a plane.
MAX_VARIATION = 0.03
_CHUNK = 65536


def snap_to_points(
    vertices: np.ndarray,
    points: np.ndarray,
    *,
    max_shift: float,
    k: int = SNAP_K,
    max_variation: float = MAX_VARIATION,
    tree: cKDTree | None = None,
) -> tuple[np.ndarray, dict]:
    """Vertices moved onto the local planes of ``points`` (same frame).

    Parameters
    ----------
    vertices : (v, 3) float
    points : (p, 3) float
    max_shift : float
        Largest move (e.g. one voxel): the field already put the vertex within
        about that of the surface, so a larger move means a wrong neighbourhood.
    k, max_variation
        See the module docstring.

    Returns
    -------
    vertices : (v, 3) float64
    info : dict
        ``moved`` (vertices moved), ``mean_shift``, ``k``, ``max_variation``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    k = int(min(k, len(pts)))
    if len(v) == 0 or k < 3:
        return v.copy(), {"moved": 0, "mean_shift": 0.0, "k": k, "max_variation": max_variation}
    tree = tree if tree is not None else cKDTree(pts)
    out = v.copy()
    moved = 0
    total = 0.0
    for s in range(0, len(v), _CHUNK):
        q = v[s : s + _CHUNK]
        d, idx = tree.query(q, k=k, workers=-1)
        nb = pts[idx]  # (m, k, 3)
        sigma = np.maximum(d[:, -1:], 1e-12) / 2.0
        w = np.exp(-((d / sigma) ** 2) / 2.0)
        w /= w.sum(axis=1, keepdims=True)
        c = np.einsum("mk,mki->mi", w, nb)
        r = nb - c[:, None, :]
        cov = np.einsum("mk,mki,mkj->mij", w, r, r)
        lam, vec = eigh3(np.ascontiguousarray(cov))  # compiled: LAPACK paid a call per vertex
        n = vec[:, :, 0]
        variation = lam[:, 0] / np.maximum(lam.sum(axis=1), 1e-300)
        shift = np.einsum("mi,mi->m", c - q, n)
        ok = (variation <= max_variation) & (np.abs(shift) <= max_shift)
        out[s : s + _CHUNK][ok] = q[ok] + shift[ok, None] * n[ok]
        moved += int(ok.sum())
        total += float(np.abs(shift[ok]).sum())
    info = {
        "moved": moved,
        "mean_shift": total / max(moved, 1),
        "k": k,
        "max_variation": max_variation,
    }
    return out, info
