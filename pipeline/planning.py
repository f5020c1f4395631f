"""Query planning: which grid sites the network evaluates, with which radius.

Modes (:class:`pipeline.config.Mode`)
-------------------------------------
``adaptive``
    Queries on the coarse (resolution/2)^3 lattice with more than
    ``min_neighbours`` points within r0; surface variation sigma of each; radius
    r0 s(sigma) from the percentiles of sigma; queries with sigma above
    ``refine_threshold`` add the 26 fine sites of their 3x3x3 block (these
    inherit the parent's sigma and radius); the other fine sites are filled later.
``baseline``
    Plain LoSF: every fine site with more than ``min_neighbours`` points within
    r0 evaluated, fixed radius r0, centroid padding, no fill.

r0 is stated at resolution 256 and scaled with the grid
(:meth:`pipeline.config.RadiusConfig.r0_at`), so the radius is the same number
of voxels at every resolution. :func:`plan_queries` returns a :class:`QueryPlan`
that produces the queries chunk by chunk, so the baseline's ~10^6 fine
neighbour lists at 256 are never all in memory.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from .config import Mode, NoisyPadding, ReconstructConfig
from .curvature import neighbourhood_variation, tangential_offset
from .errors import ReconstructionError
from .normalise import UnitCube
from .patches import lattice_keys
from .queries import (
    Grid,
    Neighbours,
    gather_neighbours,
    near_surface_neighbours,
    point_scales,
    refinement_sites,
    supported_sites,
)
from .radius import RadiusSchedule, fit_schedule
from .scale import is_noisy, is_sparse

__all__ = [
    "CHUNK",
    "QueryChunk",
    "QueryPlan",
    "coarse_sigma",
    "near_zero_plan",
    "padding_rule",
    "plan_queries",
    "site_keys",
]

#: Queries per patch/inference chunk: bounds memory ((chunk, K, 3) float32 = 48 MB).
CHUNK = 32768

#: One chunk of queries: flat site ids, sorted neighbour lists, patch radius and
#: the padding rule (duplicate instead of centroid padding) of each query.
QueryChunk = tuple[np.ndarray, Neighbours, np.ndarray, np.ndarray]


@dataclass
class QueryPlan:
    """The queries of a run, produced chunk by chunk for patching and inference.

    Attributes
    ----------
    chunks : callable
        ``chunks()`` yields :data:`QueryChunk` tuples.
    stages : dict
        What the planning found (r0, query counts, sigma percentiles), for the report.
    seconds : dict
        Time per planning step.
    total : int, optional
        Queries to evaluate when known up front (adaptive); None when streamed.
    """

    chunks: Callable[[], Iterator[QueryChunk]]
    stages: dict[str, Any]
    seconds: dict[str, float]
    total: int | None = None
    #: Adaptive: the patch radius and padding rule a fine site inherits from its
    #: coarse cell (the :func:`near_zero_plan` of the same run reads it).
    site_radius: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None
    #: Adaptive: whether fine sites pass the selection rule the coarse sites were
    #: chosen by (:func:`pipeline.queries.supported_sites`), for ``fine_support``.
    site_supported: Callable[[np.ndarray], np.ndarray] | None = None


def site_keys(
    grid: Grid, unit: UnitCube, offset: np.ndarray, sites: np.ndarray, seed: int
) -> np.ndarray:
    """A stable integer identity of each site: its position on the world lattice
    of spacing h (input frame, offset included), mixed with the seed. Tiles of a
    large scan share that lattice, so the same site gets the same patch subset in
    every tile that evaluates it (:func:`pipeline.patches.build_patches`)."""
    h_world = grid.h / unit.scale
    w = np.rint(unit.inverse(grid.xyz(sites), offset=offset) / h_world).astype(np.int64)
    return lattice_keys(w, seed)


def _point_scale(pts: np.ndarray, tree: cKDTree, cfg: ReconstructConfig) -> np.ndarray | None:
    """Per-point data scale (:func:`pipeline.queries.point_scales`), None when off."""
    s = cfg.sampling
    if not s.scale_k:
        return None
    return point_scales(pts, tree, k=s.scale_k, factor=s.scale_c, cap=s.scale_cap * cfg.r0)


def _sigma_noises(cfg: ReconstructConfig, noise: float) -> tuple[float, float]:
    """The noise taken off sigma's eigenvalues for the radius schedule and for
    the refinement test, by ``cfg``'s sigma rule."""
    rule = cfg.radius.sigma_rule
    return (noise if rule.radius_denoised else 0.0, noise if rule.refine_denoised else 0.0)


def _coarse_sigma(
    pts: np.ndarray,
    tree: cKDTree,
    grid: Grid,
    cfg: ReconstructConfig,
    noise: float = 0.0,
    point_scale: np.ndarray | None = None,
) -> tuple[np.ndarray, Neighbours, np.ndarray, np.ndarray, np.ndarray, dict[str, float]]:
    """Near-surface coarse sites, their neighbour lists (gathered to the largest
    radius), their data scale, and their surface variation sigma for the radius
    schedule and for the refinement test (over the same scale as the selection:
    max(r0, data scale); ``noise`` taken off by ``cfg``'s sigma rule, see
    :func:`pipeline.curvature.neighbourhood_variation`); ``point_scale``: the
    points' :func:`_point_scale` when already known."""
    s = cfg.sampling
    t = time.perf_counter()
    if point_scale is None:
        point_scale = _point_scale(pts, tree, cfg)
    found = list(
        near_surface_neighbours(
            pts,
            tree,
            grid,
            step=2,
            radius=cfg.r0,
            gather_radius=cfg.r0 * cfg.radius.max_factor,
            k=s.gather_k,
            min_neighbours=s.min_neighbours,
            point_scale=point_scale,
        )
    )
    if not found:
        raise ReconstructionError(
            f"no query has more than {s.min_neighbours} points within r0 = {cfg.r0:.4g} "
            "(cloud too sparse for this resolution)"
        )
    coarse = np.concatenate([f[0] for f in found])
    nb = Neighbours.concat([f[1] for f in found], sentinel=len(pts))
    scale = np.concatenate([f[2] for f in found])
    del found
    t_select = time.perf_counter() - t
    t = time.perf_counter()
    sigma = neighbourhood_variation(
        pts,
        nb,
        radius=np.maximum(scale, cfg.r0),
        robust=cfg.radius.robust_sigma,
        noise=_sigma_noises(cfg, noise),
    )
    return (
        coarse,
        nb,
        scale,
        sigma[0],
        sigma[1],
        {"select_gather": t_select, "curvature": time.perf_counter() - t},
    )


def coarse_sigma(points: np.ndarray, config: ReconstructConfig, noise: float = 0.0) -> np.ndarray:
    """Sigma of the coarse queries of a cloud already in the unit cube (the
    numbers whose percentiles set the radius schedule), ``noise`` its
    :class:`pipeline.scale.DataScale` noise; empty when no query has enough points."""
    grid = Grid.for_resolution(config.resolution)
    try:
        return _coarse_sigma(points, cKDTree(points), grid, config, noise)[3]
    except ReconstructionError:
        return np.zeros(0)


def _schedule(sigma: np.ndarray, cfg: ReconstructConfig) -> RadiusSchedule:
    r = cfg.radius
    knobs = {"s_max": r.s_max, "s_min": r.s_min, "alpha": r.alpha, "beta": r.beta}
    if r.sigma_percentiles is None:
        return fit_schedule(sigma, **knobs)
    return RadiusSchedule(*r.sigma_percentiles, **knobs)


def _noise_floor(cfg: ReconstructConfig, noise: float) -> float:
    """The smallest patch radius for this noise, within the gathered lists' reach."""
    return min(cfg.radius.noise_floor(noise), cfg.r0 * cfg.radius.max_factor)


def _adaptive(
    pts: np.ndarray,
    tree: cKDTree,
    grid: Grid,
    cfg: ReconstructConfig,
    noise: float,
    strays: bool,
    spacing: float,
) -> QueryPlan:
    r0, k = cfg.r0, cfg.sampling.gather_k
    point_scale = _point_scale(pts, tree, cfg)
    coarse, nb, scale, sigma, sigma_refine, seconds = _coarse_sigma(
        pts, tree, grid, cfg, noise, point_scale
    )
    t = time.perf_counter()
    sched = _schedule(sigma, cfg)
    noisy = is_noisy(noise, grid.h)
    uniform = cfg.radius.uniform_when_noisy and noisy
    sparse = is_sparse(spacing, grid.h)
    no_shrink = not uniform and cfg.radius.shrink_only_sparse and not sparse
    if uniform:  # sigma ranks the noise here (pipeline.scale.is_noisy): s = 1
        sched = dataclasses.replace(sched, s_max=1.0, s_min=1.0)
    s_of = sched.scale(sigma)
    edge = np.zeros(len(coarse), dtype=bool)
    if no_shrink:  # a dense cloud: curved patches keep r0 (docs/adaptive.md, session 11)
        edge = _edge_queries(pts, nb, grid.xyz(coarse), r0 * s_of, s_of < 1.0, cfg)
        s_of = np.where(edge, s_of, np.maximum(s_of, 1.0))
    # the paper's r0 s(sigma), never below what the local data needs (issue 13) nor
    # below the radius that still averages the data's noise (issue 14)
    floor = _noise_floor(cfg, noise)
    radius = np.maximum(np.maximum(r0 * s_of, scale), floor)
    thr = cfg.sampling.refine_threshold
    padding = padding_rule(cfg, noisy, strays)
    duplicate = _duplicate(sigma, sigma_refine, sched, cfg, padding)
    parents = np.flatnonzero(sigma_refine > (np.inf if thr is None else thr))
    children, owner = refinement_sites(grid, coarse[parents], priority=sigma_refine[parents])
    prow = parents[owner]  # coarse row of each child's parent
    # children in order of their radius, and each chunk gathers only as far as its
    # own largest: the widest patch of the cloud (a stray's, thin data's) no longer
    # widens every child's search (the EVAL outliers truck: patch stage 45 s -> 19 s,
    # docs/adaptive.md session 13). A child with fewer than min_neighbours + 1 points
    # within its radius takes its nearest ones from the widest reach, as before
    # (patches._selection; _short_lists_reach)
    by_radius = np.argsort(radius[prow], kind="stable")
    children, prow = children[by_radius], prow[by_radius]
    seconds["radius_refine"] = time.perf_counter() - t
    n_coarse = len(coarse)
    child_radius, child_dup = radius[prow], duplicate[prow]
    reach = float(child_radius.max()) if len(prow) else r0
    need = cfg.sampling.min_neighbours + 1

    def chunks() -> Iterator[QueryChunk]:
        for s in range(0, n_coarse, CHUNK):
            sl = slice(s, min(s + CHUNK, n_coarse))
            yield coarse[sl], nb.take(sl), radius[sl], duplicate[sl]
        for s in range(0, len(children), CHUNK):
            sl = slice(s, min(s + CHUNK, len(children)))
            # children are searched in the tree (not from the parent's list): their
            # radius is the parent's, so the search finds few points and is cheap
            # as long as the chunk's radii are alike (sorted above)
            xyz = grid.xyz(children[sl])
            cnb = gather_neighbours(tree, xyz, radius=float(child_radius[sl].max()), k=k)
            cnb = _short_lists_reach(tree, xyz, cnb, child_radius[sl], reach, need)
            yield children[sl], cnb, child_radius[sl], child_dup[sl]

    def site_radius(sites: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # each fine site's coarse cell corner (even indices): its radius and padding
        # rule; the lookup is built only for a run that asks (the near-zero pass)
        m = grid.shape[0]
        coarse_rows = np.full(((m + 1) // 2) ** 3, -1, dtype=np.int64)
        coarse_rows[_coarse_cell(coarse, m)] = np.arange(n_coarse)
        row = coarse_rows[_coarse_cell(sites, m)]
        fallback = max(r0, floor)  # a cell whose corner was not near the surface
        r = np.where(row >= 0, radius[np.maximum(row, 0)], fallback)
        return r, np.where(row >= 0, duplicate[np.maximum(row, 0)], False)

    def site_supported(sites: np.ndarray) -> np.ndarray:
        return supported_sites(
            tree,
            grid.xyz(sites),
            radius=r0,
            min_neighbours=cfg.sampling.min_neighbours,
            point_scale=point_scale,
        )

    stages = {
        "r0": r0,
        "coarse_queries": int(n_coarse),
        "refined_parents": int(len(parents)),
        "refinement_sites": int(len(children)),
        "sigma_percentiles": sched.as_dict(),
        "neighbour_lists_truncated": int(nb.truncated.sum()),
        "data_scaled_queries": int((scale > r0 * s_of).sum()),
        "sigma_rule": cfg.radius.sigma_rule.value,
        "uniform_radius": bool(uniform),
        "curved_shrink": not (uniform or no_shrink),
        "edge_shrunk_queries": int(edge.sum()),  # no_shrink: kept the shrink at a scan edge
        # the noise taken off sigma's eigenvalues (radius schedule, refinement test)
        "sigma_noise_taken_off": dict(
            zip(("radius", "refine"), _sigma_noises(cfg, noise), strict=True)
        ),
        "padding": padding.value,
        "duplicated_queries": int(duplicate.sum()),
        "noise_floor": floor,
        "noise_floored_queries": int((floor > np.maximum(r0 * s_of, scale)).sum()),
    }
    return QueryPlan(
        chunks,
        stages,
        seconds,
        total=n_coarse + len(children),
        site_radius=site_radius,
        site_supported=site_supported,
    )


def _short_lists_reach(
    tree: cKDTree,
    xyz: np.ndarray,
    nb: Neighbours,
    radius: np.ndarray,
    reach: float,
    need: int,
) -> Neighbours:
    """``nb`` with the lists holding fewer than ``need`` points within their
    ``radius`` replaced by their ``need`` nearest points within ``reach``: a
    patch that short is padded from its nearest points wherever its list reaches
    (:func:`pipeline.patches._selection`), so this keeps those patches what they
    were when every child was gathered to the widest radius, while the others
    gather only to their chunk's."""
    short = np.flatnonzero(nb.count_within(radius) < need)
    if len(short) == 0:
        return nb
    far = gather_neighbours(tree, xyz[short], radius=reach, k=need)
    keep = np.setdiff1d(np.arange(len(nb)), short, assume_unique=True)
    both = Neighbours.concat([nb.take(keep), far], sentinel=tree.n)
    return both.take(np.argsort(np.concatenate([keep, short]), kind="stable"))


def _edge_queries(
    pts: np.ndarray,
    nb: Neighbours,
    xyz: np.ndarray,
    radius: np.ndarray,
    curved: np.ndarray,
    cfg: ReconstructConfig,
) -> np.ndarray:
    """Which ``curved`` queries sit at the edge of the scan (their points' centroid
    more than ``radius.edge_offset`` radii along the surface,
    :func:`pipeline.curvature.tangential_offset`, over their shrunk ``radius``).

    Why: without the shrink, a query past the last points of a real scan finds
    enough of them within r0 for the network to continue the surface (the Autzen
    tile: 2.7 voxels past its edge, docs/adaptive.md session 11); the paper's
    2/3 r0 there keeps the surface at the points."""
    thr = cfg.radius.edge_offset
    edge = np.zeros(len(xyz), dtype=bool)
    if thr is None or not curved.any():
        return edge
    rows = np.flatnonzero(curved)
    off = tangential_offset(pts, nb.take(rows), xyz[rows], radius=radius[rows])
    edge[rows] = off > thr
    return edge


def padding_rule(cfg: ReconstructConfig, noisy: bool, strays: bool) -> NoisyPadding:
    """The padding rule in force: ``radius.noisy_padding`` on noisy data (with
    ``strays``, whether the outlier step dropped points, deciding 'strays'), else
    the paper's."""
    rule = cfg.radius.noisy_padding if noisy else NoisyPadding.PAPER
    if rule is NoisyPadding.STRAYS:
        return NoisyPadding.CENTROID if strays else NoisyPadding.PAPER
    return rule


def _duplicate(
    sigma: np.ndarray,
    sigma_refine: np.ndarray,
    sched: RadiusSchedule,
    cfg: ReconstructConfig,
    rule: NoisyPadding,
) -> np.ndarray:
    """Which coarse queries pad by duplicating their points (the rest: the centroid).
    The paper's rule is sigma > p60; on noisy data ``radius.noisy_padding`` may
    replace it (:func:`padding_rule`), since there sigma ranks the noise."""
    if rule is NoisyPadding.CENTROID:
        return np.zeros(len(sigma), dtype=bool)
    if rule is NoisyPadding.DENOISED:
        thr = cfg.sampling.refine_threshold
        return sigma_refine > (np.inf if thr is None else thr)
    return sigma > sched.p60


def _coarse_cell(sites: np.ndarray, m: int) -> np.ndarray:
    """Flat id, on the coarse lattice, of the even-index corner of each fine site's cell."""
    i, j, k = np.unravel_index(sites, (m, m, m))
    c = (m + 1) // 2
    return np.ravel_multi_index((i // 2, j // 2, k // 2), (c, c, c))


def near_zero_plan(
    tree: cKDTree, grid: Grid, cfg: ReconstructConfig, plan: QueryPlan, sites: np.ndarray
) -> QueryPlan:
    """A second adaptive pass: the filled fine ``sites`` nearest the zero set,
    evaluated by the network with their coarse cell's radius.

    Why: the fill is exact for a linear field but a learned UDF near its zero set
    is not linear, and on noisy input the coarse values it interpolates carry the
    noise of a coarse lattice; the extractor moves the cover exactly through
    these sites. Evaluating them (``sampling.refine_near``) gives the extractor
    the field the baseline has there at a fraction of its evaluations.
    """
    if plan.site_radius is None:
        raise ValueError("near_zero_plan needs an adaptive plan")
    k = cfg.sampling.gather_k
    radius, duplicate = plan.site_radius(sites)

    def chunks() -> Iterator[QueryChunk]:
        for s in range(0, len(sites), CHUNK):
            sl = slice(s, min(s + CHUNK, len(sites)))
            nb = gather_neighbours(tree, grid.xyz(sites[sl]), radius=float(radius[sl].max()), k=k)
            yield sites[sl], nb, radius[sl], duplicate[sl]

    return QueryPlan(chunks, {"near_zero_sites": int(len(sites))}, {}, total=len(sites))


def _baseline(
    pts: np.ndarray, tree: cKDTree, grid: Grid, cfg: ReconstructConfig, noise: float
) -> QueryPlan:
    r0, s = cfg.r0, cfg.sampling
    floor = _noise_floor(cfg, noise)
    stages: dict[str, Any] = {"r0": r0, "noise_floor": floor}
    point_scale = _point_scale(pts, tree, cfg)

    def chunks() -> Iterator[QueryChunk]:
        # streaming: ~10^6 fine lists at 256 are gathered as the network consumes them
        n = 0
        for sites, nb, scale in near_surface_neighbours(
            pts,
            tree,
            grid,
            step=1,
            radius=r0,
            gather_radius=max(r0, floor),
            k=s.gather_k,
            min_neighbours=s.min_neighbours,
            point_scale=point_scale,
        ):
            n += len(sites)
            yield sites, nb, np.maximum(scale, max(r0, floor)), np.zeros(len(sites), dtype=bool)
        stages["fine_queries"] = n

    return QueryPlan(chunks, stages, {})


def plan_queries(
    pts: np.ndarray,
    tree: cKDTree,
    grid: Grid,
    config: ReconstructConfig,
    *,
    noise: float = 0.0,
    strays: bool = False,
    spacing: float = 0.0,
) -> QueryPlan:
    """The query plan of ``config.mode`` for unit-cube points ``pts`` whose noise
    and point spacing (:class:`pipeline.scale.DataScale`, unit-cube units) are
    ``noise`` and ``spacing``; ``strays``: the outlier step dropped points from
    them (the 'strays' padding rule).

    Raises
    ------
    ReconstructionError
        No coarse query has enough points (adaptive; the baseline finds out
        while streaming and ends with no evaluated query instead).
    """
    if config.mode is Mode.ADAPTIVE:
        return _adaptive(pts, tree, grid, config, noise, strays, spacing)
    return _baseline(pts, tree, grid, config, noise)  # centroid padding: strays moot
