"""The report of one reconstruction: the JSON document beside every mesh.

One builder, so the CLI, the worker and the tiles (each tile's report is one of
these) write the same keys. docs/pipeline.md lists them.
"""

from __future__ import annotations

from typing import Any

from .config import ReconstructConfig
from .io import PointCloud
from .jsonutil import jsonable
from .normalise import UnitCube
from .planning import QueryPlan
from .queries import Grid
from .selfcheck import SelfCheck

__all__ = ["build_report", "counts"]


def counts(
    pc: PointCloud,
    n_outliers: int,
    n_evaluated: int,
    n_filled: int,
    n_vertices: int,
    n_faces: int,
    *,
    n_point_slots: int = 0,
) -> dict[str, int]:
    """The report's ``counts``: the same keys for one grid and for automatic tiles.
    ``udf_point_slots``: the point slots the network's per-point MLP ran on (a
    weighted-set patch costs its distinct points; the UDF stage's FLOPs are
    ``pipeline.udf.flops_per_query(config, slots / queries)`` per query)."""
    return {
        "points_read": int(pc.n_read),
        "points_dropped_nonfinite": int(pc.n_nonfinite),
        "points_dropped_duplicate": int(pc.n_duplicates),
        "points_dropped_outliers": int(n_outliers),
        "queries_evaluated": int(n_evaluated),
        "queries_filled": int(n_filled),
        "udf_point_slots": int(n_point_slots),
        "vertices": int(n_vertices),
        "faces": int(n_faces),
    }


def build_report(
    pc: PointCloud,
    config: ReconstructConfig,
    *,
    timings: dict[str, float],
    unit: UnitCube,
    grid: Grid,
    plan: QueryPlan,
    outliers: dict[str, Any],
    n_outliers: int,
    n_evaluated: int,
    n_filled: int,
    n_vertices: int,
    n_faces: int,
    model: dict[str, Any],
    n_point_slots: int = 0,
    extract: Any,
    check: SelfCheck,
    grid_choice: dict[str, Any],
    attempts: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """JSON-ready ``source``, ``format``, ``timings`` (s, 4 decimals), ``counts``,
    ``options`` (the flat config), ``model`` and ``stages`` (planning details,
    outlier step, grid, frame, extractor timings and info), ``self_check``
    (:mod:`pipeline.selfcheck`: coverage, precision, status ok/degraded with the
    reasons), ``grid`` (the resolution asked for and used, the voxel in the
    scan's units, the data's spacing and noise, and why) and, when the check failed and a coarser grid was tried,
    ``attempts`` (one summary per grid, the kept one named by ``resolution``)."""
    out = {
        "source": pc.source,
        "format": pc.format,
        "timings": {k: round(float(v), 4) for k, v in timings.items()},
        "counts": counts(
            pc, n_outliers, n_evaluated, n_filled, n_vertices, n_faces, n_point_slots=n_point_slots
        ),
        "options": config.to_flat(),
        "model": jsonable(model),
        "stages": jsonable(
            {
                **plan.stages,
                "outliers": outliers,
                "seconds": plan.seconds,
                "grid": {"n": grid.n, "lo": grid.lo, "hi": grid.hi, "h": grid.h},
                "offset": pc.offset.tolist(),
                "unit_cube": {"centre": unit.centre.tolist(), "scale": unit.scale},
                "extract": {"timings": extract.timings, "info": extract.info},
            }
        ),
        "self_check": jsonable(check.as_dict()),
        "grid": jsonable(grid_choice),
    }
    if attempts is not None:
        out["attempts"] = jsonable(attempts)
    return out
