"""Self-check of a reconstruction without a ground truth: does the mesh cover the scan?

A reconstruction that returns a sliver of its input as success is the worst thing
the service can do (a noisy field whose cut keeps 0.2 % of the cover, a sparse
cloud meshed as shards). Every report therefore carries two numbers computable
from the input alone:

``coverage``
    Fraction of the input points (after the outlier step) within ``tolerance``
    of the mesh. Measured to the nearest mesh *vertex*, an upper bound of the
    distance to the surface, so the figure can only understate the coverage.
``precision``
    Fraction of the mesh's area (vertex area weights) within ``tolerance`` of
    an input point: a mesh that closes large gaps or keeps a second layer far
    from the data scores low.

``tolerance`` = 2 x max(spacing, voxel), spacing being the median distance from
a point to its 4th nearest neighbour (robust to the near-duplicate pairs that
overlapping strips leave), so the check adapts to each scan's density and to
the grid it was meshed on. Below :data:`MIN_COVERAGE` the result is
``degraded``: the CLI warns and the service marks the job so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .scale import point_spacing

__all__ = ["MIN_COVERAGE", "MIN_PRECISION", "SelfCheck", "check_tolerance", "self_check"]

#: Below this coverage a mesh is degraded (EVAL: a failure includes coverage < 0.9).
MIN_COVERAGE = 0.9
#: Below this precision a mesh is degraded (much of it lies away from the data).
MIN_PRECISION = 0.5
#: Tolerance in units of max(spacing, voxel).
TOLERANCE_FACTOR = 2.0
#: Points sampled for the check (a uniform subset beyond this: the fraction
#: is then estimated to about +-0.3 %).
MAX_POINTS = 100_000


@dataclass(frozen=True)
class SelfCheck:
    """What :func:`self_check` found; ``as_dict()`` goes into the report."""

    coverage: float
    precision: float
    tolerance: float
    spacing: float
    points_checked: int
    status: str  # "ok" or "degraded"
    reasons: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def as_dict(self) -> dict:
        return {
            "coverage": round(self.coverage, 4),
            "precision": round(self.precision, 4),
            "tolerance": self.tolerance,
            "spacing": self.spacing,
            "points_checked": self.points_checked,
            "status": self.status,
            "reasons": list(self.reasons),
        }


def _vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """A third of the area of each face around a vertex (sums to the mesh area)."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    out = np.zeros(len(vertices))
    np.add.at(out, faces.ravel(), np.repeat(area / 3.0, 3))
    return out


def check_tolerance(spacing: float, voxel: float) -> float:
    """How near a point must be to count as on the mesh: TOLERANCE_FACTOR x
    max(spacing, voxel) (the extractor keeps parts by the same distance)."""
    return TOLERANCE_FACTOR * max(float(spacing), float(voxel))


def self_check(
    points: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    voxel: float,
    spacing: float | None = None,
    seed: int = 0,
    tree: cKDTree | None = None,
) -> SelfCheck:
    """Coverage and precision of a mesh against its own input (same frame).

    Parameters
    ----------
    points : (n, 3) float
        The input the mesh was made from (after outlier removal).
    vertices, faces
        The mesh.
    voxel : float
        The grid spacing the mesh was extracted on (same units as the points).
    spacing : float, optional
        The scan's spacing if already known (:func:`pipeline.scale.point_spacing`).
    tree : cKDTree, optional
        A search tree over ``points`` the caller already has.
    """
    pts = np.asarray(points, dtype=np.float64)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    s = point_spacing(pts, seed=seed) if spacing is None else float(spacing)
    tol = check_tolerance(s, voxel)
    if len(v) == 0 or len(f) == 0 or len(pts) == 0:
        return SelfCheck(0.0, 0.0, tol, s, len(pts), "degraded", ("empty mesh",))
    used, f = np.unique(f.ravel(), return_inverse=True)  # vertices no face uses count not
    v, f = v[used], f.reshape(-1, 3)
    rng = np.random.default_rng(seed)
    q = pts if len(pts) <= MAX_POINTS else pts[rng.choice(len(pts), MAX_POINTS, replace=False)]
    d_in, _ = cKDTree(v).query(q, k=1, distance_upper_bound=tol * 1.0001, workers=-1)
    coverage = float(np.mean(d_in <= tol))
    tree = tree if tree is not None else cKDTree(pts)
    d_out, _ = tree.query(v, k=1, distance_upper_bound=tol * 1.0001, workers=-1)
    w = _vertex_areas(v, f)
    precision = float(w[d_out <= tol].sum() / max(w.sum(), 1e-300))
    reasons = []
    if coverage < MIN_COVERAGE:
        reasons.append(
            f"only {100 * coverage:.1f} % of the input points lie within {tol:.4g} of the mesh "
            f"(need {100 * MIN_COVERAGE:.0f} %)"
        )
    if precision < MIN_PRECISION:
        reasons.append(
            f"only {100 * precision:.1f} % of the mesh area lies within {tol:.4g} of an input "
            f"point (need {100 * MIN_PRECISION:.0f} %)"
        )
    status = "degraded" if reasons else "ok"
    return SelfCheck(coverage, precision, tol, s, len(q), status, tuple(reasons))
