"""One call per method under evaluation: ours (adaptive, baseline) and the peers, timed."""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass, field

import numpy as np

_MODEL_KEYS = ("name", "sha256", "params", "trained", "weights")
_CHECK_KEYS = ("coverage", "precision", "status", "reasons")


@dataclass
class MethodRun:
    """What one method returned on one input, or why it failed.

    ``timings`` holds seconds per stage (ours: read, patch, udf, extract, total;
    peers: normals, surface, total); ``counts`` ours' UDF evaluation counts.
    """

    method: str
    vertices: np.ndarray | None
    faces: np.ndarray | None
    timings: dict[str, float] = field(default_factory=dict)
    counts: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    error: str | None = None


def run_ours(
    points: np.ndarray, *, mode: str, resolution: int, device: str = "auto", **options
) -> MethodRun:
    """Reconstruct with ``pipeline.reconstruct`` (mode "adaptive" or "baseline")."""
    from pipeline.config import ReconstructConfig
    from pipeline.io import PointCloud
    from pipeline.reconstruct import reconstruct

    cloud = PointCloud.from_array(points, source="eval-input")
    opts = ReconstructConfig.from_flat(mode=mode, resolution=resolution, device=device, **options)
    t0 = time.perf_counter()
    res = reconstruct(cloud, opts)
    wall = time.perf_counter() - t0
    report = res.report or {}
    timings = {k: float(v) for k, v in (report.get("timings") or {}).items()}
    timings.setdefault("total", wall)
    timings["wall"] = wall
    return MethodRun(
        f"ours_{mode}",
        np.asarray(res.vertices, dtype=np.float64),
        np.asarray(res.faces, dtype=np.int64),
        timings,
        dict(report.get("counts") or {}),
        {
            "model": {k: v for k, v in (report.get("model") or {}).items() if k in _MODEL_KEYS},
            # issue 14 counts a self-check coverage below 0.9 as a failure
            "self_check": {
                k: v for k, v in (report.get("self_check") or {}).items() if k in _CHECK_KEYS
            },
        },
    )


def run_method(
    method: str,
    points: np.ndarray,
    *,
    resolution: int = 256,
    device: str = "auto",
    peer_timeout_s: float | None = None,
    weights: str | None = None,
    options: dict | None = None,
) -> MethodRun:
    """Run one named method; any exception is caught and recorded as a failure.

    Parameters
    ----------
    method : {"ours_adaptive", "ours_baseline", "poisson", "bpa"}
    points : (n, 3) float
        The input cloud (normalised GT frame).
    resolution : int
        Ours' grid resolution (the baseline's uniform grid too).
    peer_timeout_s : float, optional
        Limit per peer step (normals, surface), each run in a child process
        (default :data:`pipeline.evaluation.peers.PEER_TIMEOUT_S`).
    weights : str, optional
        Ours' UDF weights file (default: the shipped one); candidate weights are
        judged on the suites with everything else at the defaults.
    options : dict, optional
        Ours' flat reconstruction options over the defaults, other than ``mode``,
        ``resolution`` and ``device`` (the method and the arguments above); the
        peers ignore them.
    """
    from pipeline.evaluation.peers import PEER_TIMEOUT_S, PEERS, run_peer

    t0 = time.perf_counter()
    try:
        if method in ("ours_adaptive", "ours_baseline"):
            return run_ours(
                points,
                mode=method.removeprefix("ours_"),
                resolution=resolution,
                device=device,
                weights=weights,
                **(options or {}),
            )
        if method in PEERS:
            r = run_peer(method, points, timeout_s=peer_timeout_s or PEER_TIMEOUT_S)
            return MethodRun(method, r.vertices, r.faces, r.timings, {}, r.info)
        raise ValueError(f"unknown method {method!r}; choose from ours_*, {', '.join(PEERS)}")
    except Exception as exc:  # a failure is a result: counted, never dropped
        return MethodRun(
            method,
            None,
            None,
            {"total": time.perf_counter() - t0},
            error=f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=4)}",
        )
