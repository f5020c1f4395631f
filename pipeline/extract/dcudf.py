"""DCUDF mesh extraction: double cover, shrink onto the zero set, cut to one layer.

References
----------
.. [1] F. Hou, X. Chen, W. Wang, H. Qin, Y. He, "Robust Zero Level-Set
   Extraction from Unsigned Distance Fields Based on Double Covering", ACM
   Trans. Graph. 42(6), 2023. https://doi.org/10.1145/3618314
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from pipeline.device import resolve_device
from pipeline.extract.cover import double_cover
from pipeline.extract.cut import (
    CutSettings,
    nearest_face,
    one_layer,
    peel_flaps,
    points_uncovered,
)
from pipeline.extract.field import CallableField, cap_far_values
from pipeline.extract.interpolate import GridField
from pipeline.extract.optimise import ShrinkSchedule, shrink_cover
from pipeline.extract.topology import (
    compact,
    drop_non_manifold_edges,
    face_adjacency,
    face_components,
    face_edges,
    split_non_manifold_vertices,
)

DEFAULT_ISO = 1.2  # grid spacings; below about 0.9 the cover breaks into tunnels
#: Levels tried in turn when no iso is given: a noisy learned field (noise of
#: half a grid spacing, e.g. a 256 grid on LiDAR-grade noise) rises above 1.2 h
#: in patches along the surface, the cover's two layers then join through the
#: gaps, and the cut keeps almost nothing (fandisk, EVAL `noisy`, 256: 0.1 % of
#: the cover's faces kept at 1.2 h, 48 % at 1.6 h).
AUTO_ISOS = (DEFAULT_ISO, 1.6, 2.0)
#: A cut that keeps less than MIN or more than MAX of the cover's faces has
#: failed (a healthy cut keeps one of two layers, 40-60 % measured): the next
#: level is tried. Above MAX the cut could not separate the layers (both kept).
MIN_KEPT_FRACTION = 0.2
MAX_KEPT_FRACTION = 0.85
#: Support points that make a part worth keeping (see ``extract_mesh(support=)``).
MIN_SUPPORT = 20


@dataclass
class ExtractResult:
    """A mesh extracted from a UDF grid.

    Attributes
    ----------
    vertices : (v, 3) float64
        World units of the ``bounds`` given.
    faces : (f, 3) int64
    timings : dict
        Seconds per step: cover, optimise, cut, cleanup.
    info : dict
        Counts and settings (JSON-ready).
    """

    vertices: np.ndarray
    faces: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)
    info: dict = field(default_factory=dict)


def extract_mesh(
    udf: np.ndarray,
    bounds: np.ndarray,
    *,
    iso: float | None = None,
    cut: bool = True,
    device: str = "auto",
    field: Callable | None = None,
    progress: Callable[[float], None] | None = None,
    schedule: ShrinkSchedule | None = None,
    cut_settings: CutSettings | None = None,
    min_component: float = 0.01,
    support: np.ndarray | None = None,
    support_tolerance: float | None = None,
    min_support: int = MIN_SUPPORT,
    restore_tolerance: float | None = None,
) -> ExtractResult:
    """Extract the zero level set of an unsigned distance field sampled on a grid.

    Parameters
    ----------
    udf : (n, n, n) float
        UDF values; site (i, j, k) lies at ``bounds[0] + (i, j, k) * (bounds[1]
        - bounds[0]) / (n - 1)``, axis order x, y, z. Values far above the
        surface (a "not evaluated" marker such as 10) are capped, and sites
        wrongly marked far next to evaluated ones are given a distance bound
        from their neighbours, so the interpolation near the surface stays clean.
    bounds : (2, 3) float
        Min and max corner; the box must be a cube (equal spacing on all axes).
    iso : float, optional
        Level of the double cover in grid spacings. By default the levels of
        :data:`AUTO_ISOS` are tried in turn until the cut keeps between
        :data:`MIN_KEPT_FRACTION` and :data:`MAX_KEPT_FRACTION` of the cover
        (``info["iso_tried"]`` lists them; if none does, the attempt that kept
        the most is returned); a given value is used alone.
    cut : bool
        Cut the double cover to one layer (default). ``False`` returns the shrunk
        double cover (two coincident layers), as DCUDF does without its cut.
    device : str
        "auto" (CUDA when present), "cpu", "cuda" or "cuda:N".
    field : callable, optional
        The UDF itself (e.g. the network) used instead of the grid while
        shrinking: takes an (m, 3) float32 torch tensor of world points on
        ``device`` and returns (m,) distances, differentiable by autograd. The
        grid still gives the cover.
    progress : callable, optional
        Called with the fraction done (0..1); may raise to abort the run.
    schedule : ShrinkSchedule, optional
        Iterations and weights of the shrinking stage.
    cut_settings : CutSettings, optional
        Knobs of the layer separation.
    min_component : float
        Components with fewer faces than this fraction of the largest one are
        removed.
    support : (p, 3) float, optional
        The input points (world units of ``bounds``). Where the cut or the
        small-component clean-up left at least ``min_support`` of them farther
        than ``support_tolerance`` from the mesh, the cover's faces next to them
        are put back and their components kept: a thin pole or wire whose
        double cover the cut dropped whole stays in the mesh (issue 13).
    restore_tolerance : float, optional
        That put-back after the cut looks for points farther than this (world
        units) from the kept faces when it is below ``support_tolerance``: on a
        sparse cloud the support tolerance is twice the point spacing (4
        voxels), which a plate 1-3 voxels thick, whose far side the cut
        dropped, lies within (the kept side is that near its far side's
        points); None: ``support_tolerance``.

    Returns
    -------
    ExtractResult

    Raises
    ------
    ValueError
        Bad shapes, non-finite or negative values, bad bounds, a non-cubic box.
    RuntimeError
        Nothing lies below the iso-value (no surface in the grid).
    """
    vol, lo, h = _check_grid(udf, bounds)
    levels = AUTO_ISOS if iso is None else (float(iso),)
    if not all(np.isfinite(v) and 0.3 <= v <= 8.0 for v in levels):
        raise ValueError(f"iso must be between 0.3 and 8 grid spacings, got {iso}")
    if not 0.0 <= min_component < 1.0:
        raise ValueError(f"min_component must be in [0, 1), got {min_component}")
    dev = resolve_device(device)
    schedule = schedule or ShrinkSchedule()
    report = _Progress(progress)
    tried: list[dict] = []
    timings: dict[str, float] = {}
    cpu: dict[str, float] = {}  # process CPU seconds per step: a check on noisy wall times
    best: tuple | None = None  # (kept fraction, x, faces, info) of the fullest failed attempt
    sup = None
    if support is not None and len(support):
        sup = (np.asarray(support, dtype=np.float64) - lo) / h  # grid-index units
    tol = (support_tolerance if support_tolerance is not None else 2.0 * h) / h
    restore_tol = tol if restore_tolerance is None else min(tol, restore_tolerance / h)
    for i, level in enumerate(levels):
        if i + 1 < len(levels) and not np.any(vol < level * h):
            tried.append({"iso": level, "kept_fraction": 0.0})  # nothing below: next level
            continue
        # a level tried after a failed cut (a noisy field) runs the whole
        # schedule: the early stop moved CD by up to +1.5 % there (abc noisy, 1.6 h)
        retry = best is not None
        x, faces, dropped, step_s, step_cpu, info = _cover_shrink_cut(
            vol,
            level,
            h,
            lo,
            dev,
            dataclasses.replace(schedule, converged_fraction=0.0) if retry else schedule,
            field,
            cut,
            cut_settings,
            report,  # monotone: a retry holds at the fraction the first attempt reached
            sup,
            tol,
        )
        for k, v in step_s.items():  # a retry's time is part of the stage's time
            timings[k] = timings.get(k, 0.0) + v
        for k, v in step_cpu.items():
            cpu[k] = cpu.get(k, 0.0) + v
        kept = len(faces) / max(info["cover_faces"], 1)
        tried.append({"iso": level, "kept_fraction": round(kept, 4)})
        if not cut or _kept_ok(kept):
            info["cut_ok"] = True
            break
        if best is None or kept > best[0]:
            best = (kept, x, faces, dropped, info)
    else:
        if best is not None:  # every level failed: both layers beat almost nothing
            _, x, faces, dropped, info = best
        # the caller must not take this for a clean result (reconstruct's self-check)
        info["cut_ok"] = False
    info["iso_tried"] = tried
    c0 = time.process_time()
    t0 = time.perf_counter()
    if sup is not None:
        if cut:
            faces, info["restored_supported_faces"] = _restore_supported(
                x, faces, dropped, sup, restore_tol, min_support
            )
    x, faces = _cleanup(
        x, faces, min_component=min_component, support=sup, tol=tol, min_support=min_support
    )
    timings["cleanup"] = time.perf_counter() - t0
    cpu["cleanup"] = time.process_time() - c0
    info.update(vertices=len(x), faces=len(faces), cpu_seconds=cpu)
    report(1.0)
    return ExtractResult(vertices=lo + x * h, faces=faces, timings=timings, info=info)


def _cover_shrink_cut(
    vol: np.ndarray,
    iso: float,
    h: float,
    lo: np.ndarray,
    dev: Any,
    schedule: ShrinkSchedule,
    field: Callable | None,
    cut: bool,
    cut_settings: CutSettings | None,
    report: Callable[[float], None],
    support: np.ndarray | None = None,
    support_tolerance: float = 2.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, float], dict[str, float], dict]:
    """One extraction attempt at ``iso``: cover, shrink, cut; ``faces`` (the kept
    ones) and the cover's dropped faces index ``x``."""
    timings: dict[str, float] = {}
    cpu: dict[str, float] = {}
    c0 = time.process_time()
    t0 = time.perf_counter()
    v = cap_far_values(vol / np.float32(h), cap=iso + 3.0, inplace=True)
    verts, faces = double_cover(v, iso)
    timings["cover"] = time.perf_counter() - t0
    cpu["cover"], c0 = time.process_time() - c0, time.process_time()
    report(0.05)

    t0 = time.perf_counter()
    if field is None:
        lo_i = np.maximum(np.floor(verts.min(0)).astype(int) - 3, 0)
        hi_i = np.minimum(np.ceil(verts.max(0)).astype(int) + 4, np.array(v.shape))
        block = v[lo_i[0] : hi_i[0], lo_i[1] : hi_i[1], lo_i[2] : hi_i[2]]
        fld = GridField(block, lo_i, device=dev, kind=schedule.interpolation)
    else:
        fld = CallableField(field, lo=lo, h=h, device=dev)
    # the cover's connectivity, shared by the shrinking and the cut
    edges, eoc, edge_counts = face_edges(faces)
    pairs, edge_ids = face_adjacency(faces, eoc)
    manifold = bool((edge_counts <= 2).all())
    shrunk: dict = {}
    state: dict = {}
    info: dict = {
        "iso": iso,
        "grid": int(v.shape[0]),
        "h": h,
        "device": str(dev),
        "cover_vertices": len(verts),
        "cover_faces": len(faces),
        "cut": bool(cut),
    }
    timings["optimise"] = timings["cut"] = cpu["optimise"] = cpu["cut"] = 0.0
    while True:
        x = shrink_cover(
            verts,
            faces,
            fld,
            schedule=schedule,
            device=dev,
            progress=lambda f: report(0.05 + 0.8 * f),
            topology=(edges, pairs, edge_ids),
            stats=shrunk,
            state=state,
        )
        timings["optimise"] += time.perf_counter() - t0
        cpu["optimise"] += time.process_time() - c0
        c0, t0 = time.process_time(), time.perf_counter()
        info["shrink_iterations"] = shrunk.get("iterations")
        kept_mask = np.ones(len(faces), bool)
        if cut:
            keep, rep = one_layer(
                x,
                faces,
                settings=cut_settings,
                adjacency=(pairs, edge_ids),
                edges=edges,
                support=support,
                support_tolerance=support_tolerance,
            )
            rows = np.flatnonzero(keep)
            rows = rows[
                peel_flaps(
                    x,
                    faces[rows],
                    edge_of_corner=eoc[rows],
                    pairs=_sub_pairs(pairs, keep) if manifold else None,
                )
            ]
            kept_mask = np.zeros(len(faces), bool)
            kept_mask[rows] = True
            info.update(
                components=rep.components,
                sausages=rep.sausages,
                shell_pairs=rep.shell_pairs,
                unpaired=rep.unpaired,
                cut_imbalance=[round(v_, 4) for v_ in rep.imbalance],
                cut_retries=rep.retries,
                restored_faces=rep.restored,
                flipped_cuts=rep.flipped,
                sausages_kept_whole=rep.whole,
            )
        timings["cut"] += time.perf_counter() - t0
        cpu["cut"] += time.process_time() - c0
        c0, t0 = time.process_time(), time.perf_counter()
        if not cut or _kept_ok(kept_mask.mean()) or state["iterations"] >= schedule.iterations:
            break
        # the cut failed on the cover shrunk until it converged: the rest of
        # the schedule (from where it stopped, not from the start) and cut again
        # before this level is given up
        info["resumed_from"] = state["iterations"]
    report(0.95)
    return x, faces[kept_mask], faces[~kept_mask], timings, cpu, info


def _sub_pairs(pairs: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """The adjacency pairs among the ``keep`` faces, renumbered to their rows:
    the subset's own ``face_adjacency`` where every edge has at most two faces
    (an edge with more gives consecutive pairs, which a subset would re-link)."""
    both = keep[pairs[:, 0]] & keep[pairs[:, 1]]
    new = np.cumsum(keep) - 1
    return new[pairs[both]]


def _kept_ok(kept: float) -> bool:
    """Whether a cut keeping this fraction of the cover's faces kept one layer."""
    return MIN_KEPT_FRACTION <= kept <= MAX_KEPT_FRACTION


class _Progress:
    """Clamped to [0, 1] and never lower than before (a retry restarts its steps)."""

    def __init__(self, fn: Callable[[float], None] | None):
        self.fn = fn
        self.last = 0.0

    def __call__(self, f: float) -> None:
        self.last = max(self.last, float(min(max(f, 0.0), 1.0)))
        if self.fn is not None:
            self.fn(self.last)


def _check_grid(udf: np.ndarray, bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Validate the grid and bounds; return the volume (float32), min corner and spacing."""
    vol = np.asanyarray(udf)
    if vol.ndim != 3 or len(set(vol.shape)) != 1:
        raise ValueError(f"udf must be an (n, n, n) grid, got shape {vol.shape}")
    if vol.shape[0] < 4:
        raise ValueError(f"udf grid must have at least 4 sites per axis, got {vol.shape[0]}")
    if not np.issubdtype(vol.dtype, np.number) or np.iscomplexobj(vol):
        raise ValueError(f"udf must hold real numbers, got dtype {vol.dtype}")
    vol = vol.astype(np.float32, copy=False)
    if not np.isfinite(vol).all():
        raise ValueError("udf holds NaN or infinite values (mark far sites with a large value)")
    if vol.min() < 0:
        raise ValueError(f"udf must be unsigned (>= 0), its minimum is {vol.min():.4g}")
    b = np.asanyarray(bounds, dtype=np.float64)
    if b.shape != (2, 3) or not np.isfinite(b).all():
        raise ValueError(f"bounds must be a finite (2, 3) array [min, max], got shape {b.shape}")
    ext = b[1] - b[0]
    if (ext <= 0).any():
        raise ValueError(f"bounds max must exceed min on every axis, got extents {ext}")
    if np.ptp(ext) > 1e-6 * ext.max():
        raise ValueError(f"bounds must span a cube (equal grid spacing), got extents {ext}")
    h = float(ext.mean() / (vol.shape[0] - 1))
    return vol, b[0].copy(), h


def _support_counts(
    x: np.ndarray, faces: np.ndarray, label: np.ndarray, sup: np.ndarray, tol: float
) -> np.ndarray:
    """Per label, the support points whose nearest face centroid (within ``tol``)
    carries that label."""
    i = nearest_face(x[faces].mean(axis=1), sup, tol)
    return np.bincount(label[i[i >= 0]], minlength=int(label.max()) + 1)


def _restore_supported(
    x: np.ndarray,
    faces: np.ndarray,
    dropped: np.ndarray,
    sup: np.ndarray,
    tol: float,
    min_support: int,
) -> tuple[np.ndarray, int]:
    """Put back the cover faces next to support points the kept faces miss.

    The cut keeps one of the cover's two layers; where a part is thinner than
    the cover's offset (a pole, a wire, a railing 1-3 spacings across) it can
    drop both, and the part vanishes while its points are there. The
    ``dropped`` faces within ``tol`` (+ a voxel) of such uncovered points come
    back, per connected piece, when at least ``min_support`` points need it;
    both layers of a thin part may come back, which lies on the data (a double
    wall) instead of losing it.
    """
    lost = sup[points_uncovered(x, faces, sup, tol)]
    if len(lost) < min_support or len(dropped) == 0:
        return faces, 0
    cen = x[dropped].mean(axis=1)
    d, _ = cKDTree(lost).query(cen, k=1, distance_upper_bound=tol + 1.0, workers=-1)
    near = dropped[np.isfinite(d)]
    if len(near) == 0:
        return faces, 0
    comp = face_components(near)
    back = near[_support_counts(x, near, comp, lost, tol)[comp] >= min_support]
    return (np.concatenate([faces, back]) if len(back) else faces), int(len(back))


def _cleanup(
    x: np.ndarray,
    faces: np.ndarray,
    *,
    min_component: float,
    support: np.ndarray | None = None,
    tol: float | None = None,
    min_support: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Drop degenerate faces and tiny components (unless ``min_support`` support
    points lie on one: a small part the data holds is a part, not debris);
    make edges and vertices manifold."""
    if len(faces) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    tri = x[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    distinct = (
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    )
    faces = faces[distinct & (area > 1e-10)]
    faces = faces[drop_non_manifold_edges(faces)]
    if len(faces):
        comp = face_components(faces)
        size = np.bincount(comp)
        big = size >= min_component * size.max()
        if support is not None and tol is not None and not big.all():
            big |= _support_counts(x, faces, comp, support, tol) >= min_support
        faces = faces[big[comp]]
    x, faces = compact(x, faces)
    x, faces = split_non_manifold_vertices(x, faces)
    return x, faces
