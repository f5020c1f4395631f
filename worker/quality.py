"""Quality figures for a finished mesh: distance from the input, mesh statistics, GT scores."""

from __future__ import annotations

import numpy as np
import trimesh


def mesh_stats(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Size and shape facts a client can sanity-check a mesh with (no GT needed)."""
    if len(faces) == 0:
        return {"vertices": int(len(vertices)), "faces": 0, "area": 0.0, "watertight": False}
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    return {
        "vertices": int(len(vertices)),
        "faces": int(len(faces)),
        "area": float(mesh.area),
        "watertight": bool(mesh.is_watertight),
        "euler_number": int(mesh.euler_number),
        "bounds": [lo.tolist(), hi.tolist()],
    }


def input_distance(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, *, max_points: int, seed: int = 0
) -> dict:
    """One-sided distance input points -> mesh, on at most ``max_points`` points (seeded).

    ``points`` and ``vertices`` must be in the same frame (the cloud's offset
    frame keeps float64 precision on UTM coordinates).
    """
    from pipeline.metrics import points_to_mesh_distance

    p = np.asarray(points, dtype=np.float64)
    if len(p) > max_points:
        p = p[np.random.default_rng(seed).choice(len(p), max_points, replace=False)]
    d = points_to_mesh_distance(p, trimesh.Trimesh(vertices, faces, process=False))
    return {k: (float(v) if k != "n" else int(v)) for k, v in d.items()}


def gt_scores(vertices: np.ndarray, faces: np.ndarray, gt_path: str, *, n_samples: int) -> dict:
    """CD/F1/NC against an uploaded GT mesh, in the normalised GT frame (EVAL.md)."""
    from pipeline.metrics import load_gt, mesh_metrics, normalise_gt

    gt, transform = normalise_gt(load_gt(gt_path))
    v = np.asarray(vertices, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]
    recon = trimesh.Trimesh(v, faces, process=False) if len(faces) else None
    out = mesh_metrics(recon, gt, n_samples=n_samples)
    return {k: (bool(v) if k == "failed" else float(v)) for k, v in out.items()}
