"""Peer reconstruction methods a user would otherwise pick: Open3D Poisson and ball pivoting.

Open3D is an optional dependency (the ``peers`` extra) and is imported inside
the functions, so the service never needs it.
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Callable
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
#: The scan suite's peer settings (issue 13), as a LiDAR user would run them:
#: Poisson trimmed only by its 2 % lowest-density vertices (real scans have few
#: holes to bridge), ball radii 1.5, 3 and 6 x the mean spacing (LiDAR density
#: varies 10-100x inside one scan, so the largest ball must span the thin part).
SCAN_PEER_OPTIONS: dict[str, dict] = {
    "poisson": {"depth": POISSON_DEPTH, "density_quantile": 0.02},
    "bpa": {"radius_factors": (1.5, 3.0, 6.0)},
}
#: Seconds a peer step (normal orientation, then the surface) may take before
#: its process is killed and the run counted as failed. Open3D's orientation
#: once ran 12 min on a clean CAD plate with no way to interrupt it in-process.
PEER_TIMEOUT_S = 300.0
#: Jitter (fraction of the bounding-box diagonal) applied, for the orientation
#: only, to clouds Qhull rejects as cospherical (an exactly planar sheet).
JOGGLE = 1e-6


class PeerTimeout(RuntimeError):
    """A peer step ran past its time limit and its process was killed."""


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


def estimate_normals(points: np.ndarray) -> tuple[np.ndarray, float, dict]:
    """Normals by PCA over the 30 nearest neighbours, oriented consistently (Open3D MST).

    Open3D builds the orientation graph from a Qhull Delaunay triangulation,
    which rejects an exactly planar cloud ("cospherical"); such a cloud is
    retried with the points jittered by :data:`JOGGLE` of the diagonal, for the
    orientation only (what Qhull's own 'QJ' option does), and ``info`` says so.

    Returns
    -------
    normals : (n, 3) float64
    seconds : float
    info : dict
    """
    import open3d as o3d

    pts = np.ascontiguousarray(points, dtype=np.float64)
    t0 = time.perf_counter()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=NORMAL_KNN))
    info = {"normal_knn": NORMAL_KNN, "orientation_joggled": False}
    try:
        pcd.orient_normals_consistent_tangent_plane(NORMAL_KNN)
    except RuntimeError as exc:
        if "Qhull" not in str(exc):
            raise
        diag = float(np.linalg.norm(np.ptp(pts, axis=0)))
        rng = np.random.default_rng(0)
        jittered = o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(pts + rng.normal(scale=JOGGLE * diag, size=pts.shape))
        )
        jittered.normals = pcd.normals
        jittered.orient_normals_consistent_tangent_plane(NORMAL_KNN)
        pcd.normals = jittered.normals
        info["orientation_joggled"] = True
    return np.asarray(pcd.normals).copy(), time.perf_counter() - t0, info


def _cloud(points: np.ndarray, normals: np.ndarray | None):
    """An Open3D cloud with normals (estimated here when not given) and the normals' seconds."""
    import open3d as o3d

    if normals is None:
        normals, seconds, info = estimate_normals(points)
    else:
        seconds, info = 0.0, {}
    pcd = o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
    )
    pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    return pcd, seconds, info


def poisson(
    points: np.ndarray,
    *,
    depth: int = POISSON_DEPTH,
    density_quantile: float = POISSON_DENSITY_QUANTILE,
    normals: np.ndarray | None = None,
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
    normals : (n, 3) float, optional
        Oriented normals from :func:`estimate_normals` (estimated here if None).

    References
    ----------
    .. [1] Kazhdan, M. and Hoppe, H. "Screened Poisson surface reconstruction",
       ACM TOG 32(3), 2013. :doi:`10.1145/2487228.2487237`
    """
    import open3d as o3d

    pcd, t_normals, n_info = _cloud(points, normals)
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
        {"depth": depth, "density_quantile": density_quantile, **n_info},
    )


def ball_pivoting(
    points: np.ndarray,
    *,
    radius_factors: tuple[float, ...] = BPA_RADIUS_FACTORS,
    normals: np.ndarray | None = None,
) -> PeerResult:
    """Ball-pivoting reconstruction (Open3D) with radii from the mean point spacing.

    Parameters
    ----------
    points : (n, 3) float
    radius_factors : tuple of float
        Ball radii as multiples of :func:`mean_spacing`.
    normals : (n, 3) float, optional
        Oriented normals from :func:`estimate_normals` (estimated here if None).

    References
    ----------
    .. [1] Bernardini, F. et al. "The ball-pivoting algorithm for surface
       reconstruction", IEEE TVCG 5(4), 1999. :doi:`10.1109/2945.817351`
    """
    import open3d as o3d

    pcd, t_normals, n_info = _cloud(points, normals)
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
        {"radii": radii, "spacing": spacing, **n_info},
    )


#: Peer methods by the name used in the tables.
PEERS = {"poisson": poisson, "bpa": ball_pivoting}

#: The last cloud's normals (or why they failed), shared by both peers: the
#: orientation is the slow step and identical for them. One entry.
_NORMALS_CACHE: dict = {}


def run_peer(
    name: str,
    points: np.ndarray,
    *,
    timeout_s: float = PEER_TIMEOUT_S,
    options: dict | None = None,
) -> PeerResult:
    """Run a peer in child processes that are killed after ``timeout_s`` each.

    ``options`` are keyword arguments of the peer function (e.g. ``depth``,
    ``density_quantile`` or ``radius_factors``; the defaults otherwise).

    Two steps, each in its own process: the normals (cached here for the next
    peer on the same cloud, failures included, so a stalled orientation costs
    its time limit once) and the surface. Open3D's C++ loops cannot be
    interrupted from Python, so a process is the only way to bound them.

    Raises
    ------
    PeerTimeout
        A step ran past ``timeout_s``.
    RuntimeError
        The step raised (message and traceback of the child) or its process died.
    """
    if name not in PEERS:
        raise ValueError(f"unknown peer {name!r}; choose from {', '.join(PEERS)}")
    pts = np.ascontiguousarray(points, dtype=np.float64)
    key = (pts.shape, hash(pts.tobytes()))
    if key not in _NORMALS_CACHE:
        _NORMALS_CACHE.clear()
        try:
            _NORMALS_CACHE[key] = in_child(estimate_normals, (pts,), {}, timeout_s, "normals")
        except RuntimeError as exc:
            _NORMALS_CACHE[key] = exc
    cached = _NORMALS_CACHE[key]
    if isinstance(cached, Exception):
        raise type(cached)(f"{name}: {cached}")
    normals, seconds, info = cached
    kwargs = {**(options or {}), "normals": normals}
    result = in_child(PEERS[name], (pts,), kwargs, timeout_s, name)
    result.timings["normals"] = seconds
    result.timings["total"] = result.timings.get("total", 0.0) + seconds
    result.info.update(info)
    return result


def in_child(func: Callable, args: tuple, kwargs: dict, timeout_s: float, what: str):
    """``func(*args, **kwargs)`` in a spawned process, killed after ``timeout_s``.

    ``func`` must be a module-level function (it is pickled by name). Raises
    :class:`PeerTimeout` past the limit, RuntimeError when the call raised (its
    message and traceback) or the process died.
    """
    ctx = multiprocessing.get_context("spawn")
    receive, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child_main, args=(func, args, kwargs, send), daemon=True)
    proc.start()
    send.close()
    try:
        if not receive.poll(timeout_s):
            raise PeerTimeout(f"{what} did not finish in {timeout_s:.0f} s (process killed)")
        try:
            status, payload = receive.recv()
        except EOFError:
            proc.join(5)
            raise RuntimeError(f"{what}: process died (exit code {proc.exitcode})") from None
        proc.join(10)
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join()
        receive.close()
    if status == "error":
        raise RuntimeError(payload)
    return payload


def _child_main(func: Callable, args: tuple, kwargs: dict, send) -> None:
    import traceback

    try:
        send.send(("ok", func(*args, **kwargs)))
    except Exception as exc:  # sent to the parent, which records it as the peer's failure
        send.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=4)}"))
    finally:
        send.close()
