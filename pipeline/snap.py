"""Sub-voxel refinement: bring the extracted vertices onto the surface the points define.

DCUDF's vertices sit on the learned field's zero set, which on clean data is
within a fraction of a voxel of the surface but not on it; ball pivoting
interpolates the points and so sits at the sampling floor (issue 14). This
step moves each vertex along the normal n of a Gaussian-weighted local fit of
its ``k`` nearest input points, onto that fit (how far it may go: below):

- ``quadric`` (default): a weighted least-squares height quadric
  ``z = a x^2 + b xy + c y^2 + d x + e y + f`` in the frame of the
  neighbourhood's principal axes, evaluated under the vertex. A plane through
  the centroid of points on a curved surface lies on its concave side by about
  the sagitta of the neighbourhood, which on a 10k-point cloud is the F1
  threshold itself (spacing 0.016: 12 points span 0.03; at a curvature radius
  of 0.1 the sagitta is 0.005); the quadric follows the curvature, so it can
  also run at creases and corners (the move is still capped). Where the points
  are noisy at the fit's own scale (the 30th percentile of the 12-point fits'
  residuals at least :data:`NOISY_RESIDUAL` voxel) the fits take
  :data:`NOISY_K` points, so the six coefficients average the noise. The fits
  decide this, not the cloud's plane-fit noise (``pipeline.scale``): on a
  sparse cloud of a detailed shape that reads curvature as noise (the EVAL
  sparse truck: 0.35 voxel, where the 12-point quadrics leave 0.08 and truly
  noisy clouds 0.26-0.28), and 24 points there span too much of the shape.
- ``plane`` (the previous rule): ``v' = v + (n . (c - v)) n`` with ``c`` the
  weighted centroid, skipped where the neighbourhood is not a plane (surface
  variation above :data:`MAX_VARIATION`: a crease, a corner, two close sheets).

A move is taken when it is at most ``max_shift`` (a voxel: the field put the
vertex about that close), or, given ``field`` (the extraction field's value at
each vertex), up to ``reach`` x ``max_shift`` where the field says the vertex
is at least half the move off the surface: two independent estimates agree.
That reaches the vertices the shrink left on the cover's offset (on clean
fandisk 0.3 % of the adaptive mesh, 1.1 voxels out where the field is 1.1
and the fit says 1.1), and not the on-surface vertex whose fit reached a
neighbouring sheet (the field there is near its floor).

Vectorised: one kNN query and a compiled loop over the vertices
(:mod:`pipeline.snap_kernels`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .config import SnapFit
from .snap_kernels import local_fits

__all__ = ["FIELD_AGREEMENT", "NOISY_K", "NOISY_RESIDUAL", "SNAP_K", "snap_to_points"]

#: Points per local fit on clean data.
SNAP_K = 12
#: Points per quadric fit on noisy data: 12 points for 6 coefficients follow
#: the noise (EVAL noisy, 8 shapes: CD x100 0.287 with 12, 0.272 with 24,
#: against 0.283 for the plane; results/ab_snap_fit.jsonl).
NOISY_K = 24
#: The 12-point quadrics' 30th-percentile weighted residual, in voxels, from
#: which the points count as noisy at the fit's scale (EVAL noisy and outliers:
#: 0.26-0.28; clean and sparse clouds: at most 0.08).
NOISY_RESIDUAL = 0.15
#: Percentile of the fits' residuals that decides (the flatter part of the
#: surface: curvature the quadric misses is in the upper tail, noise is everywhere).
RESIDUAL_PERCENTILE = 30
#: The plane fit's gate: above this surface variation l0 / (l0 + l1 + l2) the
#: neighbourhood is not a plane and the vertex stays.
MAX_VARIATION = 0.03
#: Tikhonov weight on the quadric's curvature terms (coordinates in units of
#: the k-th neighbour distance, weights summing to 1).
RIDGE = 1e-3
#: A move beyond ``max_shift`` is taken only where the field at the vertex is at
#: least this fraction of the move (the field's own floor on the surface is
#: 0.3-0.4 voxel; a vertex left on the cover's offset reads about its distance).
FIELD_AGREEMENT = 0.5
_CHUNK = 65536


def snap_to_points(
    vertices: np.ndarray,
    points: np.ndarray,
    *,
    max_shift: float,
    fit: SnapFit | str = SnapFit.QUADRIC,
    k: int | None = None,
    max_variation: float | None = None,
    tree: cKDTree | None = None,
    field: np.ndarray | None = None,
    reach: float = 1.0,
) -> tuple[np.ndarray, dict]:
    """Vertices moved onto the local fits of ``points`` (same frame).

    Parameters
    ----------
    vertices : (v, 3) float
    points : (p, 3) float
    max_shift : float
        Largest move (e.g. one voxel): the field already put the vertex within
        about that of the surface, so a larger move means a wrong neighbourhood.
    fit : "quadric" or "plane"
    k : int, optional
        Points per fit (default: :data:`SNAP_K`, or :data:`NOISY_K` for a quadric
        where the 12-point fits say the points are noisy; see the module docstring).
    max_variation : float, optional
        Leave vertices whose neighbourhood's surface variation is above this
        (default: :data:`MAX_VARIATION` for the plane, no gate for the quadric).
    field : (v,) float, optional
        The extraction field at each vertex (same units); with ``reach`` > 1 a
        move up to ``reach * max_shift`` is taken where ``field`` is at least
        :data:`FIELD_AGREEMENT` of it (non-finite: no longer move).
    reach : float
        See ``field``; 1 (default) or no ``field``: every move at most ``max_shift``.

    Returns
    -------
    vertices : (v, 3) float64
    info : dict
        ``moved`` (vertices moved), ``mean_shift``, ``fit``, ``k``, ``max_variation``,
        ``residual_voxels`` (the 12-point quadrics' residual percentile that chose
        ``k``, in units of ``max_shift``; absent when ``k`` was given or for the plane),
        ``moved_beyond`` (moves longer than ``max_shift`` the field agreed with).
    """
    fit = SnapFit(fit)
    if max_variation is None:
        max_variation = MAX_VARIATION if fit is SnapFit.PLANE else 1.0
    v = np.asarray(vertices, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    quadric = fit is SnapFit.QUADRIC
    choose = k is None and quadric
    k = int(min(SNAP_K if k is None else k, len(pts)))
    info = {
        "moved": 0,
        "moved_beyond": 0,
        "mean_shift": 0.0,
        "fit": fit.value,
        "k": k,
        "max_variation": max_variation,
    }
    if len(v) == 0 or k < (6 if quadric else 3):
        return v.copy(), info
    tree = tree if tree is not None else cKDTree(pts)
    shift, n, variation, residual = _fits(v, pts, tree, k, quadric)
    if choose:
        level = float(np.nanpercentile(residual, RESIDUAL_PERCENTILE)) / max_shift
        info["residual_voxels"] = round(level, 4)
        if level >= NOISY_RESIDUAL and len(pts) >= NOISY_K:
            info["k"] = k = NOISY_K
            shift, n, variation, _ = _fits(v, pts, tree, k, quadric)
    size = np.abs(shift)
    near = size <= max_shift
    beyond = np.zeros_like(near)
    if field is not None and reach > 1.0:
        f = np.asarray(field, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            beyond = ~near & (size <= reach * max_shift) & (f >= FIELD_AGREEMENT * size)
    ok = (variation <= max_variation) & (near | beyond) & (shift != 0.0)
    out = v.copy()
    out[ok] = v[ok] + shift[ok, None] * n[ok]
    info.update(
        moved=int(ok.sum()),
        mean_shift=float(size[ok].sum()) / max(int(ok.sum()), 1),
        moved_beyond=int((ok & beyond).sum()),
    )
    return out, info


def _fits(
    v: np.ndarray, pts: np.ndarray, tree: cKDTree, k: int, quadric: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`pipeline.snap_kernels.local_fits` over the vertices in chunks (the
    kNN arrays of a chunk are (chunk, k, 3) float64)."""
    parts = []
    for s in range(0, len(v), _CHUNK):
        q = v[s : s + _CHUNK]
        d, idx = tree.query(q, k=k, workers=-1)
        parts.append(local_fits(q, pts[idx], np.ascontiguousarray(d), quadric, RIDGE))
    return tuple(np.concatenate(p) for p in zip(*parts, strict=True))
