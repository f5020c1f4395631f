"""Peer reconstruction methods a user would otherwise pick: Open3D Poisson and ball pivoting.

Open3D is an optional dependency (the ``peers`` extra) and is imported inside
the functions, so the service never needs it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

#: Neighbours for normal estimation and consistent orientation.
NORMAL_KNN = 30
#: Poisson octree depth (2^9 = 512 cells across the unit cube, finer than our 256 grid).
POISSON_DEPTH = 9
#: Vertices whose Poisson density is below this quantile are removed: they are
#: the extrapolated membrane Poisson spans over holes and open boundaries.
POISSON_DENSITY_QUANTILE = 0.1
#: Ball radii, as multiples of the mean nearest-neighbour spacing of the input.
BPA_RADIUS_FACTORS = (1.0, 2.0, 4.0)


@dataclass
class PeerResult:
    """A peer's mesh and its timings (seconds per step)."""

    vertices: np.ndarray  # (v, 3) float64
    faces: np.ndarray  # (f, 3) int64
    timings: dict[str, float] = field(default_factory=dict)
    info: dict = field(default_factory=dict)


def mean_spacing(points: np.ndarray) -> float:
    """Mean distance from each point to its nearest other point."""
    d, _ = cKDTree(points).query(points, k=2, workers=-1)
    return float(d[:, 1].mean())


_NORMALS_CACHE: dict = {}


def _cloud_with_normals(points: np.ndarray):
    """An Open3D cloud with estimated, consistently oriented normals, and the seconds it took.

    Orientation (an MST over the k-NN graph) is the slow part and identical for
    both peers, so the last result is kept (one entry) and both peers report
    the seconds it took when it was computed.
    """
    import open3d as o3d

    pts = np.ascontiguousarray(points, dtype=np.float64)
    key = (pts.shape, hash(pts.tobytes()))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if key in _NORMALS_CACHE:
        normals, seconds = _NORMALS_CACHE[key]
        pcd.normals = o3d.utility.Vector3dVector(normals)
        return pcd, seconds
    t0 = time.perf_counter()
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=NORMAL_KNN))
    pcd.orient_normals_consistent_tangent_plane(NORMAL_KNN)
    seconds = time.perf_counter() - t0
    _NORMALS_CACHE.clear()
    _NORMALS_CACHE[key] = (np.asarray(pcd.normals).copy(), seconds)
    return pcd, seconds


def poisson(
    points: np.ndarray,
    *,
    depth: int = POISSON_DEPTH,
    density_quantile: float = POISSON_DENSITY_QUANTILE,
) -> PeerResult:
    """Screened Poisson reconstruction (Open3D) from unoriented points.

    Normals are estimated by PCA over the 30 nearest neighbours and oriented
    consistently by Open3D's tangent-plane MST propagation; vertices with a
    density below ``density_quantile`` are then trimmed.

    Parameters
    ----------
    points : (n, 3) float
    depth : int
        Octree depth.
    density_quantile : float
        Fraction of the lowest-density vertices removed (0 keeps all).

    References
    ----------
    .. [1] Kazhdan, M. and Hoppe, H. "Screened Poisson surface reconstruction",
       ACM TOG 32(3), 2013. :doi:`10.1145/2487228.2487237`
    """
    import open3d as o3d

    pcd, t_normals = _cloud_with_normals(points)
    t1 = time.perf_counter()
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth)
    dens = np.asarray(dens)
    if density_quantile > 0 and len(dens):
        mesh.remove_vertices_by_mask(dens < np.quantile(dens, density_quantile))
    t2 = time.perf_counter()
    return PeerResult(
        np.asarray(mesh.vertices, dtype=np.float64),
        np.asarray(mesh.triangles, dtype=np.int64),
        {"normals": t_normals, "surface": t2 - t1, "total": t_normals + t2 - t1},
        {"depth": depth, "density_quantile": density_quantile, "normal_knn": NORMAL_KNN},
    )


def ball_pivoting(
    points: np.ndarray, *, radius_factors: tuple[float, ...] = BPA_RADIUS_FACTORS
) -> PeerResult:
    """Ball-pivoting reconstruction (Open3D) with radii from the mean point spacing.

    Parameters
    ----------
    points : (n, 3) float
    radius_factors : tuple of float
        Ball radii as multiples of :func:`mean_spacing`.

    References
    ----------
    .. [1] Bernardini, F. et al. "The ball-pivoting algorithm for surface
       reconstruction", IEEE TVCG 5(4), 1999. :doi:`10.1109/2945.817351`
    """
    import open3d as o3d

    pcd, t_normals = _cloud_with_normals(points)
    t0 = time.perf_counter()
    spacing = mean_spacing(np.asarray(pcd.points))
    radii = [f * spacing for f in radius_factors]
    mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(
        pcd, o3d.utility.DoubleVector(radii)
    )
    t2 = time.perf_counter()
    return PeerResult(
        np.asarray(mesh.vertices, dtype=np.float64),
        np.asarray(mesh.triangles, dtype=np.int64),
        {"normals": t_normals, "surface": t2 - t0, "total": t_normals + t2 - t0},
        {"radii": radii, "spacing": spacing, "normal_knn": NORMAL_KNN},
    )


#: Peer methods by the name used in the tables.
PEERS = {"poisson": poisson, "bpa": ball_pivoting}
