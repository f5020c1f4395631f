"""Per-vertex confidence: how far each mesh vertex lies from the nearest input point.

Where the mesh is far from every measured point it was interpolated, not
measured; the distance (in the scan's units) goes into the PLY as a ``distance``
vertex property and into the GLB as vertex colours
(:func:`pipeline.meshio.save_mesh` ``vertex_values``), and its summary into the
report's ``quality.vertex_distance``. :func:`preview_points` writes the small
point sample the dashboard overlays on the mesh.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

#: Points in the dashboard's overlay (``preview/points.ply``), at most.
PREVIEW_POINTS = 100_000


def vertex_distances(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """(v,) distance of each vertex to its nearest point (both in one frame;
    the cloud's offset frame keeps float64 precision on UTM coordinates)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0 or len(p) == 0:
        return np.full(len(v), np.inf if len(p) == 0 else 0.0)
    d, _ = cKDTree(p).query(v, k=1, workers=-1)
    return d.astype(np.float64)


def summarise(d: np.ndarray) -> dict:
    """p50/p95/max/mean of vertex distances (scan units); empty mesh: n = 0 only."""
    d = np.asarray(d, dtype=np.float64)
    if len(d) == 0:
        return {"n": 0}
    return {
        "n": int(len(d)),
        "mean": float(d.mean()),
        "p50": float(np.percentile(d, 50)),
        "p95": float(np.percentile(d, 95)),
        "max": float(d.max()),
        "units": "input",
    }


def preview_points(
    points: np.ndarray, path: Path, *, n: int = PREVIEW_POINTS, seed: int = 0
) -> Path:
    """A seeded sample of at most ``n`` points as a binary PLY (float64 x, y, z,
    input coordinates) for the dashboard's overlay."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) > n:
        p = p[np.sort(np.random.default_rng(seed).choice(len(p), n, replace=False))]
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment geola input preview\n"
        f"element vertex {len(p)}\nproperty double x\nproperty double y\nproperty double z\n"
        "end_header\n"
    ).encode("ascii")
    path.write_bytes(header + p.astype("<f8").tobytes())
    return path
