"""Surface variation sigma = l0 / (l0 + l1 + l2) from neighbourhood PCA, batched.

sigma is 0 on a plane and grows with curvature (1/3 for an isotropic blob); it is
the curvature proxy of Pauly et al. [1]_ used by the adaptive radius.

References
----------
.. [1] M. Pauly, M. Gross, L. P. Kobbelt, "Efficient simplification of
   point-sampled surfaces", IEEE Visualization 2002. doi:10.1109/VISSYM.2002.1183771
"""

from __future__ import annotations

import numpy as np

from .queries import Neighbours

__all__ = ["surface_variation", "neighbourhood_variation", "tangential_offset"]

_CHUNK = 32768


def surface_variation(patches: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """sigma of each neighbourhood from the eigenvalues of its covariance.

    Parameters
    ----------
    patches : (m, g, 3) float
        Points of each neighbourhood (any values where ``mask`` is False).
    mask : (m, g) bool, optional
        Which points count; all when None.

    Returns
    -------
    (m,) float64
        l0 / (l0 + l1 + l2), eigenvalues ascending; 0 where a neighbourhood has
        fewer than 3 points or no spread.
    """
    p = np.asarray(patches, dtype=np.float64)
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"patches must be (m, g, 3), got {p.shape}")
    w = np.ones(p.shape[:2]) if mask is None else np.asarray(mask, dtype=np.float64)
    if w.shape != p.shape[:2]:
        raise ValueError(f"mask must be {p.shape[:2]}, got {w.shape}")
    cnt = w.sum(axis=1)
    safe = np.maximum(cnt, 1.0)
    mean = np.einsum("mg,mgi->mi", w, p) / safe[:, None]
    c = (p - mean[:, None, :]) * w[:, :, None]
    cov = np.matmul(c.transpose(0, 2, 1), c) / safe[:, None, None]
    return _variation(cov, cnt)


def neighbourhood_variation(
    points: np.ndarray,
    neighbours: Neighbours,
    *,
    radius: float | np.ndarray,
    robust: bool = False,
    noise: float | tuple[float, ...] = 0.0,
) -> np.ndarray:
    """sigma of each query's points within ``radius`` (chunked to bound memory).

    Parameters
    ----------
    points : (p, 3) float64
    neighbours : Neighbours
        Sorted lists of m queries.
    radius : float or (m,) float
    robust : bool
        Refit without the points farther than ``REJECT`` x sqrt(l0) from the first
        fit's plane. A few stray points (residual outliers beside a surface) make
        the plain PCA's l0 large, so sigma reads "curved" where the surface is flat
        and the adaptive radius shrinks exactly where strays need a wide patch to be
        outvoted; the refit measures the surface. Gaussian noise along the normal
        stays (2.5 standard deviations keep 98.8 % of it). False: the paper's plain PCA.
    noise : float
        Standard deviation of the points' noise (:class:`pipeline.scale.DataScale`).
        Isotropic noise adds ``noise**2`` to every eigenvalue of a neighbourhood's
        covariance, so it is subtracted before sigma is formed: sigma then measures
        the surface's variation, not the noise's (on a noisy plane the paper's
        sigma is noise^2 / (noise^2 + r^2 / 2), which at EVAL ``noisy`` ranks flat
        queries as curved). 0: the paper's sigma. A tuple gives one sigma per
        value from the same covariances.

    Returns
    -------
    (m,) float64, or (len(noise), m) for a tuple of noises
    """
    pts = np.asarray(points, dtype=np.float64)
    m = len(neighbours)
    r = np.broadcast_to(np.asarray(radius, dtype=np.float32), (m,))
    noises = tuple(noise) if isinstance(noise, tuple) else (noise,)
    out = np.zeros((len(noises), m))
    for s in range(0, m, _CHUNK):
        sl = slice(s, min(s + _CHUNK, m))
        row, ids, cnt = _pairs_within(neighbours, r, sl)
        if cnt.max(initial=0) < 3:
            continue
        # centre on each query's nearest point: small numbers, no cancellation below
        ref = pts[neighbours.index[sl][:, 0].clip(max=len(pts) - 1)]
        p = np.take(pts, ids, axis=0) - np.take(ref, row, axis=0)
        n = len(cnt)
        mean, cov = _moments(p, row, n, np.ones(len(row)))
        keep = np.ones(len(row), dtype=bool)
        for _ in range(ROBUST_PASSES if robust else 0):  # a second pass: strays in pairs
            lam, vec = np.linalg.eigh(cov)
            normal = vec[:, :, 0]  # (n, 3): eigenvector of the smallest eigenvalue
            resid = np.abs(np.einsum("ki,ki->k", p - mean[row], normal[row]))
            keep &= resid <= REJECT * np.sqrt(np.clip(lam[:, 0], 0.0, None))[row] + 1e-12
            cnt = np.bincount(row, keep, minlength=n)
            mean, cov = _moments(p, row, n, keep.astype(np.float64))
        lam = np.linalg.eigvalsh(cov)  # once for every noise asked for
        for j, eps in enumerate(noises):
            out[j, sl] = _sigma(lam, cnt, eps)
    return out if isinstance(noise, tuple) else out[0]


def tangential_offset(
    points: np.ndarray, neighbours: Neighbours, queries: np.ndarray, *, radius: np.ndarray
) -> np.ndarray:
    """How far, along the surface, the centroid of each query's points within
    ``radius`` lies from the query, in units of that radius.

    Why: a query inside a sampled surface has its points all around it, so the
    centroid sits over it (up to sampling, ~0.1 r at 30 points) whatever the
    surface's curvature; a query at or past the edge of a scan has them on one
    side (a half disc: 0.42 r). The offset along the normal is the query's
    distance to the surface, which is not one-sidedness, so it is projected out
    (normal: the covariance's smallest eigenvector). 0 under 3 points.

    Parameters
    ----------
    points : (p, 3) float
    neighbours : Neighbours
        Sorted lists of the m ``queries``.
    queries : (m, 3) float
    radius : (m,) float

    Returns
    -------
    (m,) float64
    """
    pts = np.asarray(points, dtype=np.float64)
    q = np.asarray(queries, dtype=np.float64)
    m = len(neighbours)
    r = np.broadcast_to(np.asarray(radius, dtype=np.float32), (m,))
    out = np.zeros(m)
    for s in range(0, m, _CHUNK):
        sl = slice(s, min(s + _CHUNK, m))
        row, ids, cnt = _pairs_within(neighbours, r, sl)
        if len(row) == 0:
            continue
        p = np.take(pts, ids, axis=0) - np.take(q[sl], row, axis=0)  # query at the origin
        mean, cov = _moments(p, row, len(cnt), np.ones(len(row)))
        normal = np.linalg.eigh(cov)[1][:, :, 0]
        along = mean - np.einsum("ki,ki->k", mean, normal)[:, None] * normal
        ok = cnt >= 3
        out[sl] = np.where(ok, np.linalg.norm(along, axis=1) / np.maximum(r[sl], 1e-12), 0.0)
    return out


def _pairs_within(
    neighbours: Neighbours, r: np.ndarray, sl: slice
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (query row, point id) pairs of the queries ``sl`` whose points lie
    within their radius ``r``, and each query's count: only those pairs, no
    padding to the longest list."""
    within = neighbours.dist[sl] <= r[sl, None]
    row, col = np.nonzero(within)
    return row, neighbours.index[sl][row, col], within.sum(axis=1)


#: ``neighbourhood_variation(robust=True)`` drops points beyond this many sqrt(l0),
#: in this many refits.
REJECT = 2.5
ROBUST_PASSES = 2


def _moments(
    p: np.ndarray, row: np.ndarray, n: int, w: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean (n, 3) and covariance (n, 3, 3) of the pairs ``p`` grouped by ``row``."""
    cnt = np.maximum(np.bincount(row, w, minlength=n), 1.0)[:, None]
    s1 = np.stack([np.bincount(row, w * p[:, i], minlength=n) for i in range(3)], axis=1)
    s2 = np.empty((n, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            s2[:, i, j] = s2[:, j, i] = np.bincount(row, w * p[:, i] * p[:, j], minlength=n)
    mean = s1 / cnt
    return mean, s2 / cnt[:, :, None] - mean[:, :, None] * mean[:, None, :]


def _variation(cov: np.ndarray, cnt: np.ndarray) -> np.ndarray:
    """l0 / (l0 + l1 + l2) of (m, 3, 3) covariances; 0 under 3 points or no spread."""
    return _sigma(np.linalg.eigvalsh(cov), cnt, 0.0)


def _sigma(eigenvalues: np.ndarray, cnt: np.ndarray, noise: float) -> np.ndarray:
    """l0 / (l0 + l1 + l2) of (m, 3) ascending covariance eigenvalues less
    ``noise**2`` on each; 0 under 3 points or no spread."""
    lam = np.clip(eigenvalues - float(noise) ** 2, 0.0, None)
    tot = lam.sum(axis=1)
    ok = (cnt >= 3) & (tot > 0)
    return np.where(ok, lam[:, 0] / np.where(ok, tot, 1.0), 0.0)
