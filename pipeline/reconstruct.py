"""Point-cloud file -> mesh: the adaptive LoSF-UDF pipeline and its uniform baseline.

:func:`reconstruct` is the sequence of stages; each lives in its own module:

====================  ==========================================================
read                  :mod:`pipeline.io` (formats sniffed from bytes)
normalise, outliers   :mod:`pipeline.normalise`, :mod:`pipeline.outliers`
plan                  :mod:`pipeline.planning` (queries, sigma, radius, refinement)
patches               :mod:`pipeline.patches`
UDF                   :mod:`pipeline.udf` (the network, batched)
fill                  :mod:`pipeline.fill` (adaptive: unevaluated fine sites)
extract               :mod:`pipeline.extract` (DCUDF)
report                :mod:`pipeline.report`
====================  ==========================================================

Timings are split as the paper does: **patch** = read (timed apart), normalise,
planning and patch resampling; **udf** = inference + fill; **extract** = DCUDF.
Every knob is a field of :class:`pipeline.config.ReconstructConfig`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

from .config import AUTO, FineSupport, Mode, OutlierMode, ReconstructConfig
from .errors import ReconstructionError
from .fill import fill_grid, scatter_values
from .io import MIN_POINTS, PointCloud, PointCloudError, read_points
from .jsonutil import jsonable
from .meshio import save_mesh
from .normalise import UnitCube, fit_unit_cube
from .outliers import find_outliers
from .patches import grouped_sets
from .planning import QueryPlan, near_zero_plan, plan_queries, site_keys
from .queries import Grid
from .report import build_report
from .report import counts as report_counts
from .scale import DataScale, estimate_scale, is_noisy, is_sparse, surface_detail
from .selfcheck import SelfCheck, check_tolerance, self_check
from .smooth import smooth_field, smoothing_sigma
from .snap import snap_to_points
from .trim import trim_unsupported

__all__ = [
    "ProgressCallback",
    "ReconstructConfig",
    "ReconstructionResult",
    "ReconstructionError",
    "reconstruct",
    "save_mesh",
]

ProgressCallback = Callable[[str, float], None]
#: UDF written at fine sites that were neither evaluated nor filled (LoSF uses 10);
#: the extractor treats values this large as "far from the surface".
FAR = 10.0
#: Field values (voxels) past which :func:`_field_at` has no opinion: a trilinear
#: blend that touched a FAR site (no extracted vertex lies this far off otherwise).
MAX_FIELD_VOXELS = 8.0

# share of the progress bar per stage (read, patch, udf, extract)
_SPAN = {"read": (0.0, 0.05), "patch": (0.05, 0.2), "udf": (0.2, 0.6), "extract": (0.6, 1.0)}


@dataclass
class ReconstructionResult:
    """A mesh in the input's coordinates and the JSON-ready report.

    Attributes
    ----------
    vertices : (v, 3) float64
    faces : (f, 3) int64
    report : dict
        ``timings`` {read, patch, udf, extract, total} (s), ``counts``, ``options``,
        ``model``, ``stages`` (details), and ``metrics`` when a GT was given.
    """

    vertices: np.ndarray
    faces: np.ndarray
    report: dict = field(default_factory=dict)

    def save(self, path: str | Path) -> None:
        """Write the mesh (format by suffix, see :func:`save_mesh`)."""
        save_mesh(self.vertices, self.faces, path)


@lru_cache(maxsize=4)
def _load_predictor(weights: str | None, device: str) -> Any:
    """The UDF network, cached: a service calls reconstruct() many times."""
    from .udf.infer import load_predictor

    return load_predictor(weights, device=device)


def _extract(
    udf: np.ndarray,
    bounds: np.ndarray,
    *,
    whole_imbalance: float | None = None,
    layer_choice: str = "data",
    **kwargs: Any,
) -> Any:
    """Indirection to the extractor (imported lazily: it pulls in torch code)."""
    from .extract import CutSettings, extract_mesh

    cut = CutSettings(whole_imbalance=whole_imbalance, layer_choice=str(layer_choice))
    return extract_mesh(udf, bounds, cut_settings=cut, **kwargs)


class _Progress:
    """Maps stage-local fractions onto the overall bar; lets the callback raise."""

    def __init__(self, callback: ProgressCallback | None) -> None:
        self.callback = callback
        self.last = 0.0

    def __call__(self, stage: str, fraction: float) -> None:
        if self.callback is None:
            return
        lo, hi = _SPAN[stage]
        overall = float(lo + (hi - lo) * min(max(fraction, 0.0), 1.0))
        self.last = max(self.last, overall)  # monotone: a coarser retry holds the bar
        self.callback(stage, self.last)

    def stage(self, stage: str) -> Callable[[float], None]:
        return lambda f: self(stage, f)


@dataclass
class _Normalised:
    """The cloud in the unit cube, after the outlier step."""

    points: np.ndarray
    unit: UnitCube
    n_outliers: int
    outliers: dict[str, Any]
    #: The one search tree over ``points``: planning, the data's scale, snap,
    #: trim and the self-check all query it (and a coarser retry reuses it).
    tree: cKDTree


def _read(source: str | Path | PointCloud) -> PointCloud:
    pc = source if isinstance(source, PointCloud) else read_points(source)
    if len(pc.points) < MIN_POINTS:
        raise PointCloudError(
            f"{pc.source}: {len(pc.points)} usable points; at least {MIN_POINTS} are needed"
        )
    return pc


def _normalise(pc: PointCloud, cfg: ReconstructConfig, unit: UnitCube | None) -> _Normalised:
    """Points in the unit cube (a given ``unit`` is kept: tiles share a lattice);
    stray points dropped when ``outliers`` is auto, the cube refit to the rest."""
    fixed = unit is not None
    unit = unit if fixed else fit_unit_cube(pc.points)
    pts = unit.forward(pc.points)
    n_out, stats = 0, {"mode": cfg.sampling.outliers.value}
    if cfg.sampling.outliers is not OutlierMode.OFF:  # stray points make blobs
        t = time.perf_counter()
        found = find_outliers(pts, plane_ratio=cfg.sampling.outliers.plane_ratio)
        if found.n_dropped and found.keep.sum() >= MIN_POINTS:
            n_out = found.n_dropped
            if not fixed:
                unit = fit_unit_cube(pc.points[found.keep])
            pts = unit.forward(pc.points[found.keep])
        stats.update(found.summary(), seconds=time.perf_counter() - t)
    return _Normalised(pts, unit, n_out, stats, cKDTree(pts))


@dataclass
class _Evaluated:
    sites: np.ndarray
    values: np.ndarray
    patch_seconds: float
    udf_seconds: float
    #: point slots the network's per-point MLP ran on (its FLOPs follow them)
    point_slots: int = 0


def _evaluate(
    plan: QueryPlan,
    norm: _Normalised,
    pc: PointCloud,
    grid: Grid,
    cfg: ReconstructConfig,
    predictor: Any,
    prog: _Progress,
) -> _Evaluated:
    """Patches and network values of every planned query, chunk by chunk (the
    plan streams; patch and inference time are summed apart)."""
    k = int(predictor.k)

    def frac(done: float) -> float:
        # baseline streams its queries: the total is unknown, so approach 1 smoothly
        return done / plan.total if plan.total else 1.0 - 1.0 / (1.0 + done / 1e5)

    all_sites: list[np.ndarray] = []
    all_values: list[np.ndarray] = []
    patch_time = udf_time = 0.0
    n_done = n_slots = 0
    it = plan.chunks()
    while True:
        t = time.perf_counter()
        item = next(it, None)
        if item is None:
            patch_time += time.perf_counter() - t
            break
        sites, nb, radius, duplicate = item
        # patches grouped by size, each group's sets as wide as its widest; sites with
        # no point in reach are left out (the fill covers them)
        for rows, patches, weights in grouped_sets(
            norm.points,
            nb,
            radius,
            k=k,
            duplicate=duplicate,
            min_points=cfg.sampling.min_neighbours + 1,
            site_keys=site_keys(grid, norm.unit, pc.offset, sites, cfg.sampling.seed),
        ):
            group = sites[rows]
            queries = grid.xyz(group).astype(np.float32)
            patch_time += time.perf_counter() - t
            t = time.perf_counter()
            pred = predictor.predict(
                queries,
                patches,
                weights=weights,
                progress=lambda f, a=n_done, b=len(group): prog("udf", frac(a + f * b)),
            )
            n_slots += int(getattr(predictor, "last_call", {}).get("point_slots", 0))
            all_sites.append(group)
            all_values.append(np.asarray(pred, dtype=np.float32))
            n_done += len(group)
            udf_time += time.perf_counter() - t
            prog("udf", frac(n_done))
            t = time.perf_counter()
        patch_time += time.perf_counter() - t
    sites = np.concatenate(all_sites) if all_sites else np.zeros(0, np.int64)
    values = np.concatenate(all_values) if all_values else np.zeros(0, np.float32)
    if len(sites) == 0:
        raise ReconstructionError(f"{pc.source}: no query could be evaluated")
    return _Evaluated(sites, values, patch_time, udf_time, n_slots)


def _evaluate_near_zero(
    udf: np.ndarray,
    ev: _Evaluated,
    plan: QueryPlan,
    tree: cKDTree,
    grid: Grid,
    cfg: ReconstructConfig,
    evaluate: Callable[[QueryPlan], _Evaluated],
) -> tuple[_Evaluated, int]:
    """Evaluate, in place in ``udf``, the filled sites below ``refine_near`` voxels
    (:func:`pipeline.planning.near_zero_plan`); the evaluations of both passes and
    how many filled values were replaced."""
    flat = udf.reshape(-1)
    evaluated = np.zeros(flat.size, dtype=bool)
    evaluated[ev.sites] = True
    near_mask = (flat < cfg.sampling.refine_near * grid.h) & ~evaluated
    edges_only = cfg.sampling.near_pass_sites == "edges"
    if edges_only:  # the edge midpoints only; faces and cells re-filled from them
        odd = _odd_count(udf.shape).reshape(-1)
        near_mask &= odd == 1
    near = np.flatnonzero(near_mask)
    if len(near) == 0:
        return ev, 0
    second = evaluate(near_zero_plan(tree, grid, cfg, plan, near))
    flat[second.sites] = second.values
    if edges_only:
        evaluated[second.sites] = True
        # the face and cell centres that were filled are filled again from the
        # edges' new values (the coarse sites and the filled edges keep theirs)
        known = evaluated | ((odd <= 1) & (flat < FAR))
        fill_grid(udf, known.reshape(udf.shape), rule=cfg.fill.fill.value, spacing=grid.h)
    both = _Evaluated(
        np.concatenate([ev.sites, second.sites]),
        np.concatenate([ev.values, second.values]),
        ev.patch_seconds + second.patch_seconds,
        ev.udf_seconds + second.udf_seconds,
        ev.point_slots + second.point_slots,
    )
    return both, int(len(second.sites))


#: The fine sites below this many voxels are asked the support rule
#: (``fine_support``): the extractor's highest iso-value is 2 voxels, so a site
#: above 3 never holds the surface whatever its neighbours.
SUPPORT_BAND_VOXELS = 3.0


def _stops_at_support(cfg: ReconstructConfig, data: DataScale) -> bool:
    """Whether this run's adaptive field stops at unsupported fine sites."""
    rule = cfg.sampling.fine_support
    if cfg.mode is not Mode.ADAPTIVE or rule is FineSupport.OFF:
        return False
    return rule is FineSupport.ALWAYS or data.strays


def _stop_unsupported(udf: np.ndarray, plan: QueryPlan, grid: Grid) -> int:
    """Set far, in place, the near-zero fine sites that the coarse sites' selection
    rule rejects (:attr:`QueryPlan.site_supported`); how many.

    Why: the baseline evaluates only the fine sites with enough points around
    them and its field stops (FAR) at every other; the adaptive grid refines and
    fills between its selected coarse sites whatever lies there. Where strays
    remain near a surface (EVAL outliers: clamped to planes 0.02 off a CAD
    part's faces, 25-75 % of them kept by the outlier step) the fill joins them
    into blobs the cut keeps (the wallhole: 1.6 % of the mesh farther than 0.01
    from the GT, 0.7 % with this step, the baseline 0.4 %)."""
    flat = udf.reshape(-1)
    near = np.flatnonzero(flat < SUPPORT_BAND_VOXELS * grid.h)
    if len(near) == 0 or plan.site_supported is None:
        return 0
    drop = near[~plan.site_supported(near)]
    flat[drop] = FAR
    return int(len(drop))


def _voxels(n: float | None, h: float) -> float | None:
    """``n`` voxels in unit-cube units (None stays None)."""
    return None if n is None else float(n) * h


def _odd_count(shape: tuple[int, int, int]) -> np.ndarray:
    """How many of each site's indices are odd (0: coarse, 1: edge, 2: face, 3: cell)."""
    i, j, k = (np.arange(n, dtype=np.uint8) & 1 for n in shape)
    return i[:, None, None] + j[None, :, None] + k[None, None, :]


@dataclass
class _GridRun:
    """One attempt: plan, evaluate, fill and extract on one grid, and its check."""

    config: ReconstructConfig
    grid: Grid
    plan: QueryPlan
    ext: Any
    n_evaluated: int
    n_filled: int
    timings: dict[str, float]
    check: SelfCheck
    n_point_slots: int = 0

    def summary(self, unit: UnitCube) -> dict[str, Any]:
        return {
            "resolution": self.config.resolution,
            "faces": int(len(self.ext.faces)),
            "queries_evaluated": self.n_evaluated,
            "self_check": _check_in_input_units(self.check, unit).as_dict(),
            "seconds": {k: round(v, 4) for k, v in self.timings.items()},
        }


def _mesh_on_grid(
    cfg: ReconstructConfig,
    norm: _Normalised,
    pc: PointCloud,
    predictor: Any,
    prog: _Progress,
    data: DataScale,
) -> _GridRun:
    """Plan, evaluate, fill and extract on ``cfg``'s grid; self-check the mesh."""
    t = time.perf_counter()
    grid = Grid.for_resolution(cfg.resolution)
    plan = plan_queries(
        norm.points,
        norm.tree,
        grid,
        cfg,
        noise=data.noise,
        strays=data.strays,
        spacing=data.spacing,
    )
    plan_time = time.perf_counter() - t
    prog("patch", 1.0)
    ev = _evaluate(plan, norm, pc, grid, cfg, predictor, prog)

    t = time.perf_counter()
    udf, known = scatter_values(grid.shape, ev.sites, ev.values, far=FAR)
    n_filled = 0
    if cfg.mode is Mode.ADAPTIVE:
        n_filled = fill_grid(udf, known, rule=cfg.fill.fill.value, spacing=grid.h)
    fill_time = time.perf_counter() - t
    # on noisy data, and on data as sparse as its grid (pipeline.scale.is_noisy,
    # is_sparse): there the fill spans a point spacing or the noise of the coarse
    # values (EVAL sparse chair CD x100 0.326 -> 0.258, spot 0.251 -> 0.245; clean
    # oded, whose spacing sets its grid, 0.369 -> 0.355). On a dense clean cloud
    # capped at 256 the kink fill is near-exact by the zero set and the pass bought
    # nothing (chair 0.207 -> 0.207 for 1.8x the evaluations, truck 0.295 -> 0.294)
    near_pass = (
        cfg.sampling.refine_near_always
        or is_noisy(data.noise, grid.h)
        or is_sparse(data.spacing, grid.h)
    )
    if cfg.mode is Mode.ADAPTIVE and cfg.sampling.refine_near > 0 and near_pass:
        ev, n_near = _evaluate_near_zero(
            udf,
            ev,
            plan,
            norm.tree,
            grid,
            cfg,
            lambda p: _evaluate(p, norm, pc, grid, cfg, predictor, prog),
        )
        n_filled -= n_near
        plan.stages["near_zero_sites"] = n_near  # filled sites the pass evaluated
    t = time.perf_counter()
    if _stops_at_support(cfg, data):
        t_support = time.perf_counter()
        plan.stages["unsupported_sites"] = _stop_unsupported(udf, plan, grid)
        plan.seconds["support"] = time.perf_counter() - t_support
    blur = smoothing_sigma(cfg.extract.smooth, data.noise, grid.h)
    udf = smooth_field(udf, blur, grid.h)
    udf_time = ev.udf_seconds + fill_time + time.perf_counter() - t
    prog("udf", 1.0)

    t = time.perf_counter()
    try:
        ext = _extract(
            udf,
            grid.bounds,
            iso=cfg.extract.iso,
            cut=cfg.extract.cut,
            whole_imbalance=cfg.extract.whole_imbalance,
            layer_choice=cfg.extract.layer_choice,
            device=cfg.runtime.device,
            progress=prog.stage("extract"),
            support=norm.points,  # parts the data holds are kept (thin poles, wires)
            support_tolerance=check_tolerance(data.spacing, grid.h),
            restore_tolerance=_voxels(cfg.extract.restore_tolerance, grid.h),
        )
    except RuntimeError as exc:  # the extractor's "no surface below the iso-value"
        raise ReconstructionError(f"{pc.source}: mesh extraction failed ({exc})") from exc
    if len(ext.faces) == 0:
        raise ReconstructionError(f"{pc.source}: the extractor found no surface")
    ext.info["smooth_sigma_voxels"] = round(blur, 4)
    if cfg.extract.snap:  # sub-voxel: onto the surface the points define
        ext.vertices, ext.info["snap"] = snap_to_points(
            ext.vertices,
            norm.points,
            max_shift=grid.h,
            fit=cfg.extract.snap_fit,
            tree=norm.tree,
            # the field is the second opinion only a reach past one voxel asks for
            field=_field_at(udf, grid, ext.vertices) if cfg.extract.snap_reach > 1 else None,
            reach=cfg.extract.snap_reach,
        )
    if cfg.extract.trim is not None:  # open the gaps no point supports
        ext.vertices, ext.faces, ext.info["trim"] = trim_unsupported(
            ext.vertices,
            ext.faces,
            norm.points,
            distance=cfg.extract.trim * max(data.spacing, grid.h),
            tree=norm.tree,
        )
        if len(ext.faces) == 0:
            raise ReconstructionError(f"{pc.source}: no surface lies near the points")
    check = self_check(
        norm.points, ext.vertices, ext.faces, voxel=grid.h, spacing=data.spacing, tree=norm.tree
    )
    if not ext.info.get("cut_ok", True):
        kept = ", ".join(f"{a['kept_fraction']:.1%} at {a['iso']} h" for a in ext.info["iso_tried"])
        reason = f"the min-cut could not separate the double cover's layers (kept {kept})"
        check = dataclasses.replace(check, status="degraded", reasons=(*check.reasons, reason))
    extract_time = time.perf_counter() - t
    timings = {"patch": plan_time + ev.patch_seconds, "udf": udf_time, "extract": extract_time}
    return _GridRun(cfg, grid, plan, ext, len(ev.sites), n_filled, timings, check, ev.point_slots)


def _field_at(udf: np.ndarray, grid: Grid, xyz: np.ndarray) -> np.ndarray:
    """The field the extractor moved through, trilinear at ``xyz`` (grid frame,
    world units): the snap's second opinion on how far a vertex lies off."""
    idx = (np.asarray(xyz, dtype=np.float64) - grid.lo) / grid.h
    value = map_coordinates(udf, idx.T, order=1, mode="nearest")
    # next to a site the field stopped at (FAR: unsupported, never evaluated) the
    # value says nothing about the distance: no opinion there
    value[value >= grid.h * MAX_FIELD_VOXELS] = np.nan
    return value


def _with_detail(data: DataScale, norm: _Normalised, cfg: ReconstructConfig) -> DataScale:
    """``data`` with its surface detail measured where it picks the grid: an
    "auto" grid set by the noise of a cloud without strays
    (:data:`pipeline.scale.SMOOTH_NOISE_RATIO`), over r0 on the grid the finer
    noise voxel gives."""
    if not cfg.auto_resolution or data.strays or not data.noise_sets_grid():
        return data
    res, _ = data.resolution(cfg.sampling.max_resolution)
    detail = surface_detail(norm.points, norm.tree, noise=data.noise, radius=cfg.radius.r0_at(res))
    return dataclasses.replace(data, detail=detail)


def _choose_grid(cfg: ReconstructConfig, data: DataScale) -> tuple[ReconstructConfig, dict]:
    """The run's config with a concrete resolution: the given one, or with
    "auto" the grid the data supports (:mod:`pipeline.scale`), and why."""
    if not cfg.auto_resolution:
        return cfg, {"resolution": cfg.resolution, "reason": "given"}
    res, why = data.resolution(cfg.sampling.max_resolution)
    return cfg.replace(resolution=res), {"resolution": res, "reason": why}


def _choose_tiling(
    cfg: ReconstructConfig, data: DataScale, norm: _Normalised, pc: PointCloud
) -> tuple[Any, np.ndarray] | None:
    """With "auto", tiles instead of one grid when the data supports a voxel
    well past ``max_resolution`` (:mod:`pipeline.tiling.auto`): the choice and
    the points the tiles get (input units, outliers dropped), or None. A tile
    (a given ``unit``) never tiles again: its resolution is always given."""
    if not cfg.auto_resolution or cfg.sampling.max_auto_tiles < 1 or data.spacing <= 0:
        return None
    from .tiling.auto import choose_tiling

    h, _ = data.voxel()
    scale = norm.unit.scale
    points = norm.unit.inverse(norm.points, offset=pc.offset)
    tiling = choose_tiling(
        points,
        data_voxel=h / scale,
        grid_voxel=Grid.for_resolution(cfg.sampling.max_resolution).h / scale,
        config=cfg,
    )
    return None if tiling is None else (tiling, points)


def _reconstruct_tiled(
    pc: PointCloud,
    cfg: ReconstructConfig,
    norm: _Normalised,
    data: DataScale,
    tiling: Any,
    points: np.ndarray,
    prog: _Progress,
    timings: dict[str, float],
    t_start: float,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """The tiled run an auto grid chose: tiles of ``max_resolution`` on the
    lattice of ``tiling.voxel``, merged; the report has the single-grid run's
    keys (timings, counts, self_check, grid, ...) plus ``tiling`` (the tiled
    run's own report: plan, per-tile reports, merge). Raises TileError."""
    from .tiling.run import reconstruct_tiled
    from .tiling.sources import ScanSource

    spans = {"tile": ("patch", 0.0, 0.1), "reconstruct": ("udf", 0.1, 0.85)}

    def on_progress(stage: str, f: float) -> None:
        name, lo, width = spans.get(stage, ("extract", 0.95, 0.05))
        prog(name, (f - lo) / width)

    source = ScanSource.from_array(points, name=str(pc.source), format=pc.format)
    res = reconstruct_tiled(
        source, voxel=tiling.voxel, config=tiling.config, workers=1, progress=on_progress
    )
    tiled = res.report
    vertices = np.asarray(res.vertices, dtype=np.float64)
    faces = np.asarray(res.faces, dtype=np.int64)
    if len(faces) == 0:
        raise ReconstructionError(f"{pc.source}: no tile produced a surface")
    reports = [t.get("report") or {} for t in tiled["tiles"]]
    summed: dict[str, float] = {}
    counted: dict[str, int] = {}
    for r in reports:
        for k, v in (r.get("timings") or {}).items():
            summed[k] = summed.get(k, 0.0) + float(v)
        for k in ("queries_evaluated", "queries_filled", "udf_point_slots"):
            counted[k] = counted.get(k, 0) + int((r.get("counts") or {}).get(k, 0))
    t = tiled["timings"]
    out_timings = {
        "read": timings["read"],
        # the tiler and the scan-wide schedule are the tiled run's patch stage
        "patch": timings["normalise"] + float(t["tile"]) + summed.get("patch", 0.0),
        "udf": summed.get("udf", 0.0),
        "extract": summed.get("extract", 0.0) + float(t["merge"]),
        "tile": float(t["tile"]),
        "reconstruct": float(t["reconstruct"]),
        "merge": float(t["merge"]),
        "total": time.perf_counter() - t_start,
    }
    unit = norm.unit
    h = tiling.voxel * unit.scale
    v_unit = unit.forward(vertices - pc.offset)
    trim_info = None
    if cfg.extract.trim is not None:
        # each tile trimmed at its own spacing (the far tiles of a sweep: up to 3x
        # the scan's); the scan's spacing is the rule of one grid (KITTI: precision@2
        # 0.66 after the tiles' trims, 0.90 after this one, coverage@2 0.967 -> 0.966)
        v_unit, faces, trim_info = trim_unsupported(
            v_unit,
            faces,
            norm.points,
            distance=cfg.extract.trim * max(data.spacing, h),
            tree=norm.tree,
        )
        if len(faces) == 0:
            raise ReconstructionError(f"{pc.source}: no surface lies near the points")
        vertices = unit.inverse(v_unit, offset=pc.offset)
    check = self_check(norm.points, v_unit, faces, voxel=h, spacing=data.spacing, tree=norm.tree)
    model = next((r["model"] for r in reports if r.get("model")), {})
    report = {
        "source": pc.source,
        "format": pc.format,
        "timings": {k: round(float(v), 4) for k, v in out_timings.items()},
        "counts": {
            **report_counts(
                pc,
                norm.n_outliers,
                counted.get("queries_evaluated", 0),
                counted.get("queries_filled", 0),
                len(vertices),
                len(faces),
                n_point_slots=counted.get("udf_point_slots", 0),
            ),
            "tiles": int(tiled["counts"]["tiles"]),
        },
        "options": cfg.to_flat(),
        "model": model,
        "stages": {
            "outliers": norm.outliers,
            "offset": pc.offset.tolist(),
            "unit_cube": {"centre": unit.centre.tolist(), "scale": unit.scale},
            "trim": trim_info,
        },
        "self_check": _check_in_input_units(check, unit).as_dict(),
        "grid": {
            "resolution": AUTO,
            "resolution_used": tiling.resolution,
            "tiled": True,
            **tiling.as_dict(),
            "spacing": data.spacing / unit.scale,
            "noise": data.noise / unit.scale,
            "reason": tiling.reason,
        },
        "tiling": tiled,
    }
    return vertices, faces, jsonable(report)


#: The coarsest grid a failed check falls back to.
MIN_RETRY_RESOLUTION = 64


def _coarser(cfg: ReconstructConfig) -> ReconstructConfig | None:
    """The config one grid level coarser (half the resolution, even), or None
    when already at :data:`MIN_RETRY_RESOLUTION`. A grid finer than the data's
    noise or spacing is the usual cause of a failed cut (docs/pipeline.md)."""
    res = (cfg.resolution // 2) // 2 * 2
    if res < MIN_RETRY_RESOLUTION:
        return None
    return cfg.replace(resolution=res)


def _better(b: _GridRun, a: _GridRun) -> bool:
    """Is attempt ``b`` better than ``a``? A passing check beats a failing one;
    between equals, the larger coverage x precision."""
    if b.check.ok != a.check.ok:
        return b.check.ok
    if a.check.ok:  # both fine: keep the finer grid
        return False
    return b.check.coverage * b.check.precision > a.check.coverage * a.check.precision


def _check_in_input_units(check: SelfCheck, unit: UnitCube) -> SelfCheck:
    """The check with its distances in the scan's own units."""
    return dataclasses.replace(
        check, tolerance=check.tolerance / unit.scale, spacing=check.spacing / unit.scale
    )


def reconstruct(
    source: str | Path | PointCloud,
    config: ReconstructConfig | None = None,
    *,
    progress: ProgressCallback | None = None,
    gt: str | Path | None = None,
    unit: UnitCube | None = None,
) -> ReconstructionResult:
    """Reconstruct a mesh from a point cloud.

    Parameters
    ----------
    source : path or PointCloud
        A file :func:`pipeline.io.read_points` reads, or a cloud already read.
    config : ReconstructConfig, optional
        Defaults: adaptive, resolution 256, device auto, shipped weights.
    progress : callable(stage, overall_fraction), optional
        Called as stages advance (stage in read, patch, udf, extract, done); may
        raise to abort the run: the exception propagates and nothing is written.
    gt : path, optional
        A GT mesh in the input's frame: adds ``metrics`` (EVAL.md) to the report.
    unit : UnitCube, optional
        A fixed normalisation instead of the one fitted to the points: a tile of
        a large scan needs its grid to be exactly its lattice-aligned box so that
        neighbouring tiles sample the same sites (``pipeline.tiling``).

    Returns
    -------
    ReconstructionResult
        Mesh in the input's coordinates (offset included) and the report.

    Raises
    ------
    PointCloudError
        The file cannot be read (names the file and why) or holds too few points.
    ReconstructionError
        No query is near enough to the points (a cloud too sparse), or the
        extractor found no surface.
    ValueError
        A bad GT file or device.
    """
    cfg = config or ReconstructConfig()
    if not isinstance(cfg, ReconstructConfig):
        raise TypeError(f"config must be a ReconstructConfig, got {type(cfg).__name__}")
    gt_frame = None
    if gt is not None:  # fail before the work, not after
        from .metrics import load_gt_frame

        gt_frame = load_gt_frame(gt)
    prog = _Progress(progress)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}

    prog("read", 0.0)
    t = time.perf_counter()
    pc = _read(source)
    timings["read"] = time.perf_counter() - t
    prog("read", 1.0)

    t = time.perf_counter()
    norm = _normalise(pc, cfg, unit)
    # the scan's own spacing and noise (unit-cube units), and whether it had strays
    data = _with_detail(
        dataclasses.replace(
            estimate_scale(norm.points, tree=norm.tree), strays=norm.n_outliers > 0
        ),
        norm,
        cfg,
    )
    run_cfg, grid_choice = _choose_grid(cfg, data)
    tiled = None if unit is not None else _choose_tiling(cfg, data, norm, pc)
    timings["normalise"] = time.perf_counter() - t
    if tiled is not None:
        from .tiling.run import TileError

        try:
            vertices, faces, report = _reconstruct_tiled(
                pc, cfg, norm, data, *tiled, prog, timings, t_start
            )
        except (TileError, ReconstructionError) as exc:  # one grid after all, and why
            grid_choice["tiled_failed"] = f"{tiled[0].reason}; failed: {exc}"
        else:
            return _finish(vertices, faces, report, gt_frame, prog, progress)
    prog("patch", 0.2)  # each step ends at a callback: a cancel waits for one step at most
    t = time.perf_counter()
    predictor = _load_predictor(cfg.runtime.weights, cfg.runtime.device)
    load_seconds = time.perf_counter() - t  # cached after the first call
    prog("patch", 0.4)
    run = _mesh_on_grid(run_cfg, norm, pc, predictor, prog, data)
    run.plan.seconds["load_model"] = load_seconds
    attempts = [run]
    retry = _coarser(run_cfg) if not run.check.ok and cfg.extract.retry_coarser else None
    if retry is not None:  # a failed check: the same points on a grid half as fine
        try:
            again = _mesh_on_grid(retry, norm, pc, predictor, prog, data)
        except ReconstructionError:
            again = None
        if again is not None:
            attempts.append(again)
            if _better(again, run):
                run = again
    for k in ("patch", "udf", "extract"):  # a retry's time is part of the stage's time
        timings[k] = sum(a.timings[k] for a in attempts)
    timings["patch"] += timings.pop("normalise")
    timings = {k: timings[k] for k in ("read", "patch", "udf", "extract")}
    vertices = norm.unit.inverse(run.ext.vertices, offset=pc.offset)
    faces = np.asarray(run.ext.faces, dtype=np.int64)
    timings["total"] = time.perf_counter() - t_start

    report = build_report(
        pc,
        cfg,
        timings=timings,
        unit=norm.unit,
        grid=run.grid,
        plan=run.plan,
        outliers=norm.outliers,
        n_outliers=norm.n_outliers,
        n_evaluated=run.n_evaluated,
        n_filled=run.n_filled,
        n_point_slots=run.n_point_slots,
        n_vertices=len(vertices),
        n_faces=len(faces),
        model=getattr(predictor, "info", {}),
        extract=run.ext,
        check=_check_in_input_units(run.check, norm.unit),
        attempts=[a.summary(norm.unit) for a in attempts] if len(attempts) > 1 else None,
        grid_choice={
            **grid_choice,
            "resolution_used": run.config.resolution,
            "voxel": run.grid.h / norm.unit.scale,  # in the scan's units
            "spacing": data.spacing / norm.unit.scale,
            "noise": data.noise / norm.unit.scale,
            "detail": data.detail,  # measured only where the noise sets the grid
        },
    )
    return _finish(vertices, faces, report, gt_frame, prog, progress)


def _finish(
    vertices: np.ndarray,
    faces: np.ndarray,
    report: dict,
    gt_frame: Any,
    prog: _Progress,
    progress: ProgressCallback | None,
) -> ReconstructionResult:
    """GT metrics when asked for, the last progress calls, the result."""
    if gt_frame is not None:
        from .metrics import gt_metrics

        report["metrics"] = gt_metrics(vertices, faces, *gt_frame)
    prog("extract", 1.0)
    if progress is not None:
        progress("done", 1.0)
    return ReconstructionResult(vertices=vertices, faces=faces, report=report)
