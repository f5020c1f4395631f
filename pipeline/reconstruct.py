"""Point-cloud file -> mesh: the adaptive LoSF-UDF pipeline and its uniform baseline.

Stages (timings as the paper splits them): **patch** = read (timed apart),
normalise, query placement, curvature, radius, refinement, patch resampling;
**udf** = network inference + filling of the unevaluated fine sites; **extract**
= DCUDF mesh extraction (mapped back to the input frame).

Modes
-----
``adaptive``
    Queries on the coarse (resolution/2)^3 lattice with more than 5 points within
    r0; surface variation sigma of each; radius r0 s(sigma) from the percentiles of
    sigma; queries with sigma > ``refine_threshold`` add the 26 fine sites of their
    3x3x3 block (these inherit the parent's sigma and radius); all of those are
    evaluated; the other fine sites are filled (edges, faces, cells).
``baseline``
    Plain LoSF: every fine site with more than 5 points within r0 evaluated, fixed
    radius r0, centroid padding, no fill.

Scale with resolution: ``r0`` is given for resolution 256 (0.018, LoSF) and used
as ``r0 * 256 / resolution``, so the radius is the same number of voxels (4.4 h)
at every resolution: the near-surface band the extractor needs stays covered and a
low-resolution test run is the same computation, coarser.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from .curvature import neighbourhood_variation
from .fill import FILL_RULES, fill_grid, scatter_values
from .io import PointCloud, PointCloudError, read_points
from .meshio import save_mesh
from .normalise import UnitCube, fit_unit_cube
from .outliers import MODES as OUTLIER_MODES
from .outliers import find_outliers
from .patches import build_patches, lattice_keys
from .queries import (
    Grid,
    Neighbours,
    gather_neighbours,
    near_surface_neighbours,
    refinement_sites,
)
from .radius import RadiusSchedule, fit_schedule

__all__ = [
    "ProgressCallback",
    "ReconstructOptions",
    "ReconstructionResult",
    "ReconstructionError",
    "coarse_sigma",
    "reconstruct",
    "save_mesh",
    "MODES",
]

ProgressCallback = Callable[[str, float], None]
MODES = ("adaptive", "baseline")
#: UDF written at fine sites that were neither evaluated nor filled (LoSF uses 10);
#: the extractor treats values this large as "far from the surface".
FAR = 10.0
#: Queries per patch/inference chunk: bounds memory ((chunk, K, 3) float32 = 48 MB).
CHUNK = 32768
#: Fewest points a cloud may have (the patch needs > 5 neighbours somewhere).
MIN_POINTS = 10
# share of the progress bar per stage (read, patch, udf, extract)
_SPAN = {"read": (0.0, 0.05), "patch": (0.05, 0.2), "udf": (0.2, 0.6), "extract": (0.6, 1.0)}


class ReconstructionError(RuntimeError):
    """The cloud was read but no surface could be reconstructed from it."""


@dataclass
class ReconstructOptions:
    """Knobs of :func:`reconstruct` (all recorded in the report).

    Attributes
    ----------
    mode : {"adaptive", "baseline"}
    resolution : int
        Nominal fine-grid resolution (even); the grid has resolution - 1 sites per
        axis (see :mod:`pipeline.queries`). Tests use 64-96 to stay fast.
    device : str
        "auto" (CUDA when present), "cpu" or "cuda[:i]"; network and extractor.
    weights : str, optional
        Network weights; None = the shipped checkpoint.
    r0 : float
        Base patch radius at resolution 256, unit-cube units (scaled by
        256 / resolution).
    refine_threshold : float, optional
        Coarse queries with sigma above this get their 3x3x3 fine block evaluated;
        None disables refinement. The default was chosen with
        ``benchmarks/bench_pipeline.py`` (docs/pipeline.md).
    min_neighbours : int
        Queries need more than this many points within r0 (LoSF: 5).
    gather_k : int
        Nearest points gathered per query; a patch with more within its radius
        is a random subset of K of these.
    s_max, s_min, alpha, beta : float
        Shape of the radius schedule s(sigma).
    iso : float, optional
        Extraction iso-value in fine-grid spacings (the extractor's convention);
        None = the extractor's default.
    cut : bool
        Run the extractor's min-cut to one layer (open surfaces).
    seed : int
        Seed of the random patch subsampling.
    outliers : {"auto", "off"}
        "auto" drops stray points after normalisation (:mod:`pipeline.outliers`,
        docs/outliers.md) and refits the unit cube to the rest; "off" keeps all.
    fill : {"kink", "paper"}
        Rule filling the unevaluated fine sites (:mod:`pipeline.fill`): the
        kink-aware estimate near the zero set (default: it closes most of the gap
        to the baseline, docs/adaptive.md) or the paper's means.
    sigma_percentiles : (p10, p40, p60, p90), optional
        Fixed percentiles of the radius schedule instead of this cloud's own: the
        tiles of one scan share the scan's (:mod:`pipeline.tiling.schedule`), so a
        site in two tiles' overlap gets the same radius in both.
    """

    mode: str = "adaptive"
    resolution: int = 256
    device: str = "auto"
    weights: str | None = None
    r0: float = 0.018
    refine_threshold: float | None = 0.05
    min_neighbours: int = 5
    gather_k: int = 256
    s_max: float = 1.35
    s_min: float = 2.0 / 3.0
    alpha: float = 0.5
    beta: float = 1.5
    iso: float | None = None
    cut: bool = True
    seed: int = 0
    outliers: str = "auto"
    fill: str = "kink"
    sigma_percentiles: tuple[float, float, float, float] | None = None

    def validate(self) -> None:
        """Raise ValueError naming the first bad option."""
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        Grid.for_resolution(self.resolution)
        if not self.r0 > 0:
            raise ValueError(f"r0 must be > 0, got {self.r0}")
        if self.refine_threshold is not None and not 0 <= self.refine_threshold:
            raise ValueError(f"refine_threshold must be >= 0 or None, got {self.refine_threshold}")
        if self.min_neighbours < 0:
            raise ValueError(f"min_neighbours must be >= 0, got {self.min_neighbours}")
        if self.gather_k < self.min_neighbours + 1:
            raise ValueError(f"gather_k must be > min_neighbours, got {self.gather_k}")
        if not 0 < self.s_min <= 1 <= self.s_max:
            raise ValueError(f"need 0 < s_min <= 1 <= s_max, got {self.s_min}, {self.s_max}")
        if self.fill not in FILL_RULES:
            raise ValueError(f"fill must be one of {', '.join(FILL_RULES)}, got {self.fill!r}")
        if self.outliers not in OUTLIER_MODES:
            raise ValueError(
                f"outliers must be one of {', '.join(OUTLIER_MODES)}, got {self.outliers!r}"
            )
        if self.iso is not None and not self.iso > 0:
            raise ValueError(f"iso must be > 0 or None, got {self.iso}")
        if self.sigma_percentiles is not None:
            p = tuple(float(v) for v in self.sigma_percentiles)
            if len(p) != 4 or not 0 <= p[0] <= p[1] <= p[2] <= p[3] <= 1 / 3:
                raise ValueError(
                    "sigma_percentiles must be 4 ascending values in [0, 1/3], "
                    f"got {self.sigma_percentiles}"
                )

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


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


def _extract(udf: np.ndarray, bounds: np.ndarray, **kwargs: Any) -> Any:
    """Indirection to the extractor (imported lazily: it pulls in torch code)."""
    from .extract import extract_mesh

    return extract_mesh(udf, bounds, **kwargs)


class _Progress:
    """Maps stage-local fractions onto the overall bar; lets the callback raise."""

    def __init__(self, callback: ProgressCallback | None) -> None:
        self.callback = callback

    def __call__(self, stage: str, fraction: float) -> None:
        if self.callback is None:
            return
        lo, hi = _SPAN[stage]
        self.callback(stage, float(lo + (hi - lo) * min(max(fraction, 0.0), 1.0)))

    def stage(self, stage: str) -> Callable[[float], None]:
        return lambda f: self(stage, f)


@dataclass
class _Queries:
    """The queries of a run, produced chunk by chunk for patching and inference.

    ``chunks()`` yields ``(sites, neighbours, radius, duplicate)`` per chunk: flat
    ids, sorted neighbour lists, patch radius and the padding rule of each query.
    """

    chunks: Callable[[], Iterator[tuple[np.ndarray, Neighbours, np.ndarray, np.ndarray]]]
    stages: dict[str, Any]
    seconds: dict[str, float]
    total: int | None = None  # queries to evaluate, when known up front


def _site_keys(
    grid: Grid, unit: UnitCube, offset: np.ndarray, sites: np.ndarray, seed: int
) -> np.ndarray:
    """A stable integer identity of each site: its position on the world lattice
    of spacing h (input frame, offset included), mixed with the seed. Tiles of a
    large scan share that lattice, so the same site gets the same patch subset in
    every tile that evaluates it (:func:`pipeline.patches.build_patches`)."""
    h_world = grid.h / unit.scale
    w = np.rint(unit.inverse(grid.xyz(sites), offset=offset) / h_world).astype(np.int64)
    return lattice_keys(w, seed)


def _coarse_sigma(
    pts: np.ndarray, tree: cKDTree, grid: Grid, o: ReconstructOptions
) -> tuple[np.ndarray, Neighbours, np.ndarray, dict[str, float]]:
    """Near-surface coarse sites, their neighbour lists (gathered to the largest
    radius) and their surface variation sigma."""
    r0 = o.r0 * 256.0 / o.resolution
    t = time.perf_counter()
    found = list(
        near_surface_neighbours(
            pts,
            tree,
            grid,
            step=2,
            radius=r0,
            gather_radius=r0 * max(o.s_max, 1.0),
            k=o.gather_k,
            min_neighbours=o.min_neighbours,
        )
    )
    if not found:
        raise ReconstructionError(
            f"no query has more than {o.min_neighbours} points within r0 = {r0:.4g} "
            "(cloud too sparse for this resolution)"
        )
    coarse = np.concatenate([f[0] for f in found])
    nb = Neighbours.concat([f[1] for f in found], sentinel=len(pts))
    del found
    t_select = time.perf_counter() - t
    t = time.perf_counter()
    sigma = neighbourhood_variation(pts, nb, radius=r0)
    return coarse, nb, sigma, {"select_gather": t_select, "curvature": time.perf_counter() - t}


def coarse_sigma(points: np.ndarray, options: ReconstructOptions) -> np.ndarray:
    """Sigma of the coarse queries of a cloud already in the unit cube (the
    numbers whose percentiles set the radius schedule); empty when no query has
    enough points."""
    grid = Grid.for_resolution(options.resolution)
    try:
        return _coarse_sigma(points, cKDTree(points), grid, options)[2]
    except ReconstructionError:
        return np.zeros(0)


def _adaptive_queries(
    pts: np.ndarray, tree: cKDTree, grid: Grid, o: ReconstructOptions
) -> _Queries:
    r0 = o.r0 * 256.0 / o.resolution
    coarse, nb, sigma, seconds = _coarse_sigma(pts, tree, grid, o)
    t = time.perf_counter()
    knobs = {"s_max": o.s_max, "s_min": o.s_min, "alpha": o.alpha, "beta": o.beta}
    if o.sigma_percentiles is None:
        sched = fit_schedule(sigma, **knobs)
    else:
        sched = RadiusSchedule(*(float(v) for v in o.sigma_percentiles), **knobs)
    radius = r0 * sched.scale(sigma)
    duplicate = sigma > sched.p60
    thr = np.inf if o.refine_threshold is None else o.refine_threshold
    parents = np.flatnonzero(sigma > thr)
    children, owner = refinement_sites(grid, coarse[parents], priority=sigma[parents])
    prow = parents[owner]  # coarse row of each child's parent
    t_refine = time.perf_counter() - t
    n_coarse = len(coarse)
    child_radius, child_dup = radius[prow], duplicate[prow]
    r_child = float(child_radius.max()) if len(prow) else r0

    def chunks() -> Iterator[tuple[np.ndarray, Neighbours, np.ndarray, np.ndarray]]:
        for s in range(0, n_coarse, CHUNK):
            sl = slice(s, min(s + CHUNK, n_coarse))
            yield coarse[sl], nb.take(sl), radius[sl], duplicate[sl]
        for s in range(0, len(children), CHUNK):
            sl = slice(s, min(s + CHUNK, len(children)))
            # children are searched in the tree (not from the parent's list): their
            # radius is the parent's, so the search finds few points and is cheap
            cnb = gather_neighbours(tree, grid.xyz(children[sl]), radius=r_child, k=o.gather_k)
            yield children[sl], cnb, child_radius[sl], child_dup[sl]

    stages = {
        "r0": r0,
        "coarse_queries": int(n_coarse),
        "refined_parents": int(len(parents)),
        "refinement_sites": int(len(children)),
        "sigma_percentiles": sched.as_dict(),
        "neighbour_lists_truncated": int(nb.truncated.sum()),
    }
    seconds["radius_refine"] = t_refine
    return _Queries(chunks, stages, seconds, total=n_coarse + len(children))


def _baseline_queries(
    pts: np.ndarray, tree: cKDTree, grid: Grid, o: ReconstructOptions
) -> _Queries:
    r0 = o.r0 * 256.0 / o.resolution
    stages: dict[str, Any] = {"r0": r0}

    def chunks() -> Iterator[tuple[np.ndarray, Neighbours, np.ndarray, np.ndarray]]:
        # streaming: ~10^6 fine lists at 256 are gathered as the network consumes them
        n = 0
        for sites, nb in near_surface_neighbours(
            pts, tree, grid, step=1, radius=r0, k=o.gather_k, min_neighbours=o.min_neighbours
        ):
            n += len(sites)
            yield sites, nb, np.full(len(sites), r0), np.zeros(len(sites), dtype=bool)
        stages["fine_queries"] = n

    return _Queries(chunks, stages, {})


def reconstruct(
    source: str | Path | PointCloud,
    options: ReconstructOptions | None = None,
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
    options : ReconstructOptions, optional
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
        A bad option.
    """
    o = options or ReconstructOptions()
    o.validate()
    gt_frame = _load_gt(gt) if gt is not None else None  # fail before the work, not after
    prog = _Progress(progress)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}

    prog("read", 0.0)
    t = time.perf_counter()
    pc = source if isinstance(source, PointCloud) else read_points(source)
    timings["read"] = time.perf_counter() - t
    if len(pc.points) < MIN_POINTS:
        raise PointCloudError(
            f"{pc.source}: {len(pc.points)} usable points; at least {MIN_POINTS} are needed"
        )
    prog("read", 1.0)

    t_patch = time.perf_counter()
    fixed_unit = unit is not None
    unit = unit if fixed_unit else fit_unit_cube(pc.points)
    pts = unit.forward(pc.points)
    n_outliers, outlier_stats = 0, {"mode": o.outliers}
    if o.outliers == "auto":  # stray points make blobs; the cube is refit without them
        t = time.perf_counter()
        found_out = find_outliers(pts)
        if found_out.n_dropped and found_out.keep.sum() >= MIN_POINTS:
            n_outliers = found_out.n_dropped
            if not fixed_unit:
                unit = fit_unit_cube(pc.points[found_out.keep])
            pts = unit.forward(pc.points[found_out.keep])
        outlier_stats.update(found_out.summary(), seconds=time.perf_counter() - t)
    grid = Grid.for_resolution(o.resolution)
    tree = cKDTree(pts)
    build = _adaptive_queries if o.mode == "adaptive" else _baseline_queries
    q = build(pts, tree, grid, o)
    patch_time = time.perf_counter() - t_patch
    prog("patch", 1.0)

    t = time.perf_counter()
    predictor = _load_predictor(o.weights, o.device)
    q.seconds["load_model"] = time.perf_counter() - t  # cached after the first call
    k = int(predictor.k)

    def _frac(done: float) -> float:
        # baseline streams its queries: the total is unknown, so approach 1 smoothly
        return done / q.total if q.total else 1.0 - 1.0 / (1.0 + done / 1e5)

    all_sites: list[np.ndarray] = []
    all_values: list[np.ndarray] = []
    udf_time = 0.0
    n_done = 0
    it = q.chunks()
    while True:
        t = time.perf_counter()
        item = next(it, None)
        if item is None:
            patch_time += time.perf_counter() - t
            break
        sites, nb, radius, duplicate = item
        patches, counts = build_patches(
            pts,
            nb,
            radius,
            k=k,
            duplicate=duplicate,
            min_points=o.min_neighbours + 1,
            site_keys=_site_keys(grid, unit, pc.offset, sites, o.seed),
        )
        ok = counts > 0
        if not ok.all():  # sites with no point in reach are left to the fill
            sites, patches = sites[ok], patches[ok]
        queries = grid.xyz(sites).astype(np.float32)
        patch_time += time.perf_counter() - t
        t = time.perf_counter()
        pred = predictor.predict(
            queries,
            patches,
            progress=lambda f, a=n_done, b=len(sites): prog("udf", _frac(a + f * b)),
        )
        all_sites.append(sites)
        all_values.append(np.asarray(pred, dtype=np.float32))
        n_done += len(sites)
        udf_time += time.perf_counter() - t
        prog("udf", _frac(n_done))

    t = time.perf_counter()
    sites = np.concatenate(all_sites) if all_sites else np.zeros(0, np.int64)
    values = np.concatenate(all_values) if all_values else np.zeros(0, np.float32)
    if len(sites) == 0:
        raise ReconstructionError(f"{pc.source}: no query could be evaluated")
    udf, known = scatter_values(grid.shape, sites, values, far=FAR)
    n_filled = fill_grid(udf, known, rule=o.fill, spacing=grid.h) if o.mode == "adaptive" else 0
    udf_time += time.perf_counter() - t
    timings["patch"] = patch_time
    timings["udf"] = udf_time
    prog("udf", 1.0)

    t = time.perf_counter()
    try:
        ext = _extract(
            udf, grid.bounds, iso=o.iso, cut=o.cut, device=o.device, progress=prog.stage("extract")
        )
    except RuntimeError as exc:  # the extractor's "no surface below the iso-value"
        raise ReconstructionError(f"{pc.source}: mesh extraction failed ({exc})") from exc
    timings["extract"] = time.perf_counter() - t
    if len(ext.faces) == 0:
        raise ReconstructionError(f"{pc.source}: the extractor found no surface")
    vertices = unit.inverse(ext.vertices, offset=pc.offset)
    faces = np.asarray(ext.faces, dtype=np.int64)
    timings["total"] = time.perf_counter() - t_start

    report: dict[str, Any] = {
        "source": pc.source,
        "format": pc.format,
        "timings": {k_: round(float(v), 4) for k_, v in timings.items()},
        "counts": {
            "points_read": int(pc.n_read),
            "points_dropped_nonfinite": int(pc.n_nonfinite),
            "points_dropped_duplicate": int(pc.n_duplicates),
            "points_dropped_outliers": int(n_outliers),
            "queries_evaluated": int(len(sites)),
            "queries_filled": int(n_filled),
            "vertices": int(len(vertices)),
            "faces": int(len(faces)),
        },
        "options": o.as_dict(),
        "model": _jsonable(getattr(predictor, "info", {})),
        "stages": _jsonable(
            {
                **q.stages,
                "outliers": outlier_stats,
                "seconds": q.seconds,
                "grid": {"n": grid.n, "lo": grid.lo, "hi": grid.hi, "h": grid.h},
                "offset": pc.offset.tolist(),
                "unit_cube": {"centre": unit.centre.tolist(), "scale": unit.scale},
                "extract": {"timings": ext.timings, "info": ext.info},
            }
        ),
    }
    if gt_frame is not None:
        report["metrics"] = gt_metrics(vertices, faces, *gt_frame)
    prog("extract", 1.0)
    if progress is not None:
        progress("done", 1.0)
    return ReconstructionResult(vertices=vertices, faces=faces, report=report)


def _load_gt(gt: str | Path) -> tuple[Any, np.ndarray]:
    """The GT normalised as EVAL.md says, with the input-frame -> GT-frame transform."""
    from .metrics import load_gt, normalise_gt

    try:
        return normalise_gt(load_gt(gt))
    except Exception as exc:  # any loader failure: a bad GT file, reported as an option error
        raise ValueError(f"{Path(gt).name}: cannot read the GT mesh ({exc})") from exc


def gt_metrics(
    vertices: np.ndarray, faces: np.ndarray, gt_mesh: Any, transform: np.ndarray
) -> dict[str, Any]:
    """CD/F1/NC (EVAL.md) of a mesh in the GT's input frame.

    Parameters
    ----------
    vertices : (v, 3) float
        The reconstruction, in the input (= GT file) frame.
    faces : (f, 3) int
    gt_mesh : trimesh.Trimesh
        The normalised GT (:func:`pipeline.metrics.normalise_gt`).
    transform : (4, 4) float
        Its input-frame -> normalised-frame transform, applied to ``vertices``.
    """
    import trimesh

    from .metrics import mesh_metrics

    v = np.asarray(vertices, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]
    recon = trimesh.Trimesh(v, faces, process=False)
    return _jsonable(mesh_metrics(recon, gt_mesh))


def _jsonable(obj: Any) -> Any:
    """Numpy scalars/arrays and paths -> plain JSON types (recursively)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and not np.isfinite(obj):
        return None if np.isnan(obj) else ("inf" if obj > 0 else "-inf")
    return obj
