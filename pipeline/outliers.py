"""Statistical outlier removal for point clouds, scale-free and density-aware.

Why: stray points (LiDAR multipath, dust, the EVAL.md ``outliers`` variant) put
a few points within r0 of grid sites far from the surface; the network then
predicts small distances there and the extractor grows blobs. A global
"mean k-NN distance > median + c MAD" test (PCL, Open3D) removes them, but it
also removes the far side of a LiDAR scan, whose spacing is many times the
median. So a point is dropped only when it is sparse against the cloud's own
spacing (scale-free, in log-distance so that a wide spread of densities widens
the threshold) **and** it does not look like part of a surface there: either it
is much sparser than its own neighbourhood (a stray point beside a surface), or
its neighbourhood is not flat (a stray point in a 3D haze of strays). Sparse
but locally consistent, flat neighbourhoods (the far side of a scan, a thin
sheet, a boundary) are kept.

References
----------
.. [1] R. B. Rusu, Z. C. Marton, N. Blodow, M. Dolha, M. Beetz, "Towards 3D point
   cloud based object maps for household environments", Robotics and Autonomous
   Systems 56(11), 2008. doi:10.1016/j.robot.2008.08.005
.. [2] M. M. Breunig, H.-P. Kriegel, R. T. Ng, J. Sander, "LOF: identifying
   density-based local outliers", SIGMOD 2000. doi:10.1145/342009.335388
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from .curvature import surface_variation
from .eig3 import eigh3

__all__ = ["OutlierResult", "find_outliers"]

_CHUNK = 65536


@dataclass
class OutlierResult:
    """Which points are outliers, and the statistics that decided it.

    Attributes
    ----------
    keep : (n,) bool
        True for points kept.
    spacing : (n,) float64
        Mean distance of each point to its ``k`` nearest neighbours.
    threshold : float
        Global spacing above which a point is a candidate.
    n_candidates : int
        Points sparser than ``threshold`` (only these can be dropped).
    n_dropped : int
    """

    keep: np.ndarray
    spacing: np.ndarray
    threshold: float
    n_candidates: int
    n_dropped: int

    def summary(self) -> dict:
        """JSON-ready statistics (no per-point arrays)."""
        d = asdict(self)
        del d["keep"], d["spacing"]
        d["median_spacing"] = float(np.median(self.spacing)) if len(self.spacing) else 0.0
        return d


def find_outliers(
    points: np.ndarray,
    *,
    k: int = 8,
    context: int = 32,
    mad_factor: float = 3.0,
    min_ratio: float = 3.0,
    local_ratio: float = 2.0,
    max_variation: float = 0.1,
    plane_ratio: float | None = None,
    min_planarity: float = 10.0,
    tree: cKDTree | None = None,
) -> OutlierResult:
    """Flag stray points of a cloud (any units: every test is relative).

    A point is dropped when all of these hold:

    1. its spacing (mean distance to its ``k`` nearest neighbours) exceeds the
       cloud's: ``log s > median(log s) + mad_factor * 1.4826 * MAD(log s)`` and
       ``s > min_ratio * median(s)`` (the floor keeps a very uniform cloud, whose
       MAD is tiny, from losing its ordinary spread: vegetation, edges);
    2. and either its spacing exceeds ``local_ratio`` times the median spacing of
       its ``context`` nearest neighbours (a stray beside denser points), or the
       surface variation of those neighbours exceeds ``max_variation`` (the
       neighbourhood is a 3D haze, not a surface: 0 on a plane, 1/3 isotropic).

    With ``plane_ratio``, a point is also dropped, whatever its spacing, when
    it lies off the plane of its ``context`` nearest neighbours by more than
    ``plane_ratio`` times that plane's RMS residual (sqrt of the smallest
    eigenvalue of their covariance), where the neighbours are clearly a plane
    (middle eigenvalue >= ``min_planarity`` x the smallest: a scan line's
    collinear neighbours or an edge's two faces are not tested). Why: a stray
    that lands within a few spacings of a surface (EVAL.md ``outliers``: 7-75 %
    of the moved points end 0.01-0.03 from the GT, on the cube without bottom
    mostly on the clamp planes 0.02 off its faces) is as dense as the surface
    around it, so test 1 never makes it a candidate; the network then sees a
    point 4-8 voxels off the surface in every patch around it.

    Parameters
    ----------
    points : (n, 3) float
    k : int
        Neighbours of the spacing estimate.
    context : int
        Neighbours of the local comparison and of the flatness test (>= k).
    mad_factor : float
        Robust z-score (log spacing) a candidate must exceed.
    min_ratio : float
        Spacing relative to the cloud's median a candidate must exceed.
    local_ratio : float
        Spacing relative to the neighbourhood's median that marks a stray.
    max_variation : float
        Surface variation above which a sparse neighbourhood is not a surface.
    plane_ratio : float, optional
        Residual / plane RMS above which a point is off its neighbours' plane
        (None: the test is off).
    min_planarity : float
        Eigenvalue ratio (middle / smallest) that makes a neighbourhood a plane.
    tree : cKDTree, optional
        A tree over ``points`` (reused when the caller has one).

    Returns
    -------
    OutlierResult
    """
    p = np.asanyarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {p.shape}")
    if not 1 <= k <= context:
        raise ValueError(f"need 1 <= k <= context, got k={k}, context={context}")
    if mad_factor < 0 or min_ratio < 1 or local_ratio < 1 or not 0 < max_variation <= 1 / 3:
        raise ValueError(
            "need mad_factor >= 0, min_ratio >= 1, local_ratio >= 1, 0 < max_variation <= 1/3;"
            f" got {mad_factor}, {min_ratio}, {local_ratio}, {max_variation}"
        )
    n = len(p)
    if n <= context:  # too few points for statistics: keep everything
        keep = np.ones(n, dtype=bool)
        return OutlierResult(keep, np.zeros(n), float("inf"), 0, 0)
    tree = tree if tree is not None else cKDTree(p)
    dist, idx = tree.query(p, k=context + 1, workers=-1)
    dist, idx = dist[:, 1:], idx[:, 1:]  # drop the point itself
    spacing = dist[:, :k].mean(axis=1)
    log_s = np.log(np.maximum(spacing, np.finfo(float).tiny))
    med = float(np.median(log_s))
    mad = 1.4826 * float(np.median(np.abs(log_s - med)))
    threshold = float(max(np.exp(med + mad_factor * mad), min_ratio * np.exp(med)))
    cand = np.flatnonzero(spacing > threshold)
    drop = np.zeros(n, dtype=bool)
    for s in range(0, len(cand), _CHUNK):
        c = cand[s : s + _CHUNK]
        local = np.median(spacing[idx[c]], axis=1)
        stray = spacing[c] > local_ratio * local
        haze = surface_variation(p[idx[c]]) > max_variation
        drop[c] = stray | haze
    if plane_ratio is not None:
        drop |= _off_plane(p, idx, plane_ratio, min_planarity)
    keep = ~drop
    return OutlierResult(keep, spacing, threshold, int(len(cand)), int(drop.sum()))


def _off_plane(p: np.ndarray, idx: np.ndarray, ratio: float, planarity: float) -> np.ndarray:
    """Points farther than ``ratio`` RMS residuals from the plane of their
    neighbours ``idx`` (the point itself excluded), where those form a plane."""
    out = np.zeros(len(p), dtype=bool)
    for s in range(0, len(p), _CHUNK):
        q = p[idx[s : s + _CHUNK]]
        c = q.mean(axis=1)
        x = q - c[:, None]
        w, v = eigh3(np.einsum("nki,nkj->nij", x, x) / q.shape[1])
        w = np.maximum(w, 0.0)
        res = np.abs(np.einsum("ni,ni->n", p[s : s + _CHUNK] - c, v[:, :, 0]))
        plane = w[:, 1] >= planarity * w[:, 0]
        out[s : s + _CHUNK] = plane & (res > ratio * np.sqrt(w[:, 0]))
    return out
