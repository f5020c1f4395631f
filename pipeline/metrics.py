"""Reconstruction quality metrics and GT/input preparation of the evaluation protocol.

Implements ``/work/shared/EVAL.md``: GT normalisation (scenes concatenated,
coincident vertices merged, duplicate faces dropped, unit bounding box),
the input clouds (``clean``, ``noisy``, ``outliers``, ``sparse``), the mesh
metrics (L1 Chamfer x100, L2 Chamfer x1e4, F1 at 0.005 and 0.01, unsigned
normal consistency), the sampling floor, and for inputs without GT the exact
point-to-mesh distance and the scan metrics of issue 13 (spacing, coverage@k,
precision@k, p95 input-to-mesh distance over the spacing).

Sampling conventions
--------------------
All surface samples are drawn by this module (not by trimesh) so the numbers do
not change with the trimesh version. The GT is sampled with ``seed`` and the
reconstruction with ``seed + 1``: with the defaults (seed 1) the GT samples are
the same for every method and a perfect reconstruction scores exactly the
sampling floor (GT seed 1 against GT seed 2) rather than a spurious 0.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

#: Input variants of EVAL.md, in report order.
VARIANTS: tuple[str, ...] = ("clean", "noisy", "outliers", "sparse")

#: F-score thresholds (unit-cube units).
F1_THRESHOLDS: tuple[float, ...] = (0.005, 0.01)

N_INPUT = 50_000
N_SPARSE = 10_000
NOISE_SIGMA = 0.0025
OUTLIER_FRACTION = 0.10
OUTLIER_SIGMA = 0.1
OUTLIER_CLAMP = 0.52


def load_gt(path: str | Path) -> trimesh.Trimesh:
    """Load a GT mesh file as one triangle mesh (scenes are concatenated).

    Loading is done with ``process=False`` so that the merge and duplicate
    removal of :func:`normalise_gt` are the only cleaning applied.
    """
    loaded = trimesh.load(str(path), process=False, force=None)
    return _as_mesh(loaded, name=str(path))


def _as_mesh(obj: trimesh.Trimesh | trimesh.Scene, *, name: str = "mesh") -> trimesh.Trimesh:
    if isinstance(obj, trimesh.Scene):
        geoms = [g for g in obj.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if not geoms:
            raise ValueError(f"{name}: scene holds no triangle mesh")
        return trimesh.util.concatenate(geoms)
    if not isinstance(obj, trimesh.Trimesh):
        raise ValueError(f"{name}: expected a triangle mesh, got {type(obj).__name__}")
    return obj


def normalise_gt(
    mesh: trimesh.Trimesh | trimesh.Scene,
) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Clean a GT mesh and scale it into the unit cube (EVAL.md steps 1-2).

    Many CAD/ShapeNet files store every face twice, back to back with reversed
    winding; left in, these double the GT area and bias the sampling, so faces
    are deduplicated on their sorted vertex triple.

    Parameters
    ----------
    mesh : trimesh.Trimesh or trimesh.Scene
        The GT as loaded; a scene is concatenated.

    Returns
    -------
    mesh : trimesh.Trimesh
        A new mesh: coincident vertices merged, duplicate and degenerate faces
        dropped, bounding-box centre at the origin, largest extent 1.
    transform : (4, 4) float
        Homogeneous transform from the input frame to the normalised frame.
    """
    mesh = _as_mesh(mesh)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(vertices) == 0 or len(faces) == 0:
        raise ValueError("GT mesh is empty")
    if not np.isfinite(vertices).all():
        raise ValueError("GT mesh has non-finite vertices")
    # merge coincident vertices (exact, after rounding away float noise)
    scale0 = float(np.ptp(vertices, axis=0).max()) or 1.0
    key = np.round(vertices / (scale0 * 1e-9)).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    vertices = vertices[first]
    faces = inverse.reshape(-1)[faces]
    # drop degenerate faces (a repeated index) and duplicates in either winding
    f_sorted = np.sort(faces, axis=1)
    ok = (f_sorted[:, 0] != f_sorted[:, 1]) & (f_sorted[:, 1] != f_sorted[:, 2])
    faces, f_sorted = faces[ok], f_sorted[ok]
    _, keep = np.unique(f_sorted, axis=0, return_index=True)
    faces = faces[np.sort(keep)]
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    vertices, faces = vertices[used], remap[faces]

    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    extent = float((hi - lo).max())
    if extent <= 0:
        raise ValueError("GT mesh has zero extent")
    centre = (lo + hi) / 2
    s = 1.0 / extent
    transform = np.eye(4)
    transform[:3, :3] *= s
    transform[:3, 3] = -centre * s
    out = trimesh.Trimesh((vertices - centre) * s, faces, process=False)
    return out, transform


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, count: int, *, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Sample points uniformly by area, each with its face's unit normal.

    Parameters
    ----------
    vertices : (v, 3) float
    faces : (f, 3) int
    count : int
    seed : int

    Returns
    -------
    points : (count, 3) float64
    normals : (count, 3) float64
        Unit normal of the face the point lies on (zero for a zero-area face,
        which is never drawn unless the whole mesh has zero area).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError("vertices and faces must be (n, 3)")
    tri = v[f]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    dbl_area = np.linalg.norm(cross, axis=1)
    total = dbl_area.sum()
    if not np.isfinite(total) or total <= 0:
        raise ValueError("mesh has zero area")
    rng = np.random.default_rng(seed)
    cdf = np.cumsum(dbl_area)
    face = np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right")
    face = np.minimum(face, len(f) - 1)
    u, w = rng.random(count), rng.random(count)
    flip = u + w > 1
    u[flip], w[flip] = 1 - u[flip], 1 - w[flip]
    t = tri[face]
    points = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + w[:, None] * (t[:, 2] - t[:, 0])
    normals = np.zeros_like(cross)
    nz = dbl_area > 0
    normals[nz] = cross[nz] / dbl_area[nz, None]
    return points, normals[face]


def sample_input(gt: trimesh.Trimesh, variant: str, *, seed: int = 0) -> np.ndarray:
    """The input point cloud of one EVAL.md variant, from a normalised GT.

    The clean samples come from ``seed``; the noise draws from an independent
    stream ``[seed, 1]`` and the outliers from ``[seed, 2]``, so ``noisy`` is
    ``clean`` plus noise and ``outliers`` is ``noisy`` with 10 % of its points
    moved (the same points and noise as ``noisy``).

    Parameters
    ----------
    gt : trimesh.Trimesh
        GT in the normalised frame (see :func:`normalise_gt`).
    variant : {"clean", "noisy", "outliers", "sparse"}
    seed : int

    Returns
    -------
    points : (n, 3) float64
        n = 50,000, or 10,000 for ``sparse``.
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose from {', '.join(VARIANTS)}")
    n = N_SPARSE if variant == "sparse" else N_INPUT
    points, _ = sample_surface(gt.vertices, gt.faces, n, seed=seed)
    if variant in ("noisy", "outliers"):
        points = points + np.random.default_rng([seed, 1]).normal(0, NOISE_SIGMA, points.shape)
    if variant == "outliers":
        rng = np.random.default_rng([seed, 2])
        idx = rng.choice(n, size=int(round(OUTLIER_FRACTION * n)), replace=False)
        moved = points[idx] + rng.normal(0, OUTLIER_SIGMA, (len(idx), 3))
        points[idx] = np.clip(moved, -OUTLIER_CLAMP, OUTLIER_CLAMP)
    return points


def failed_metrics() -> dict:
    """The score of an empty or failed reconstruction (EVAL.md): counted, never dropped."""
    out: dict = {"cd": float("inf"), "cd_l2": float("inf")}
    for t in F1_THRESHOLDS:
        out[f"f1_{t}"] = 0.0
    out["nc"] = 0.0
    out["failed"] = True
    return out


def _is_empty(mesh: trimesh.Trimesh | None) -> bool:
    if mesh is None or len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        return True
    v = np.asarray(mesh.vertices)
    if not np.isfinite(v).all():
        return True
    tri = v[np.asarray(mesh.faces)]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    return not area > 0


def metrics_from_samples(
    p_rec: np.ndarray, n_rec: np.ndarray, p_gt: np.ndarray, n_gt: np.ndarray
) -> dict:
    """Chamfer, F1 and NC between two oriented sample sets (EVAL.md).

    Parameters
    ----------
    p_rec, n_rec : (m, 3) float
        Reconstruction samples and their unit normals.
    p_gt, n_gt : (k, 3) float
        GT samples and their unit normals.
    """
    d_pg, i_pg = cKDTree(p_gt).query(p_rec, k=1, workers=-1)
    d_gp, i_gp = cKDTree(p_rec).query(p_gt, k=1, workers=-1)
    out: dict = {
        "cd": float((d_pg.mean() + d_gp.mean()) / 2 * 100),
        "cd_l2": float(((d_pg**2).mean() + (d_gp**2).mean()) / 2 * 1e4),
    }
    for t in F1_THRESHOLDS:
        precision = float((d_pg < t).mean())
        recall = float((d_gp < t).mean())
        s = precision + recall
        out[f"f1_{t}"] = 2 * precision * recall / s if s > 0 else 0.0
    nc_pg = np.abs(np.einsum("ij,ij->i", n_rec, n_gt[i_pg])).mean()
    nc_gp = np.abs(np.einsum("ij,ij->i", n_gt, n_rec[i_gp])).mean()
    out["nc"] = float((nc_pg + nc_gp) / 2)
    out["failed"] = False
    return out


def mesh_metrics(
    recon: trimesh.Trimesh | None,
    gt: trimesh.Trimesh,
    *,
    n_samples: int = 100_000,
    seed: int = 1,
) -> dict:
    """Score a reconstruction against its GT, both in the normalised GT frame.

    Parameters
    ----------
    recon : trimesh.Trimesh or None
        The reconstruction; ``None``, no faces, zero area or non-finite
        vertices count as a failure.
    gt : trimesh.Trimesh
        The normalised GT (see :func:`normalise_gt`).
    n_samples : int
        Samples on each surface (EVAL.md: 100,000).
    seed : int
        GT samples use ``seed``, reconstruction samples ``seed + 1`` (see the
        module docstring).

    Returns
    -------
    dict
        ``cd`` (L1 Chamfer x100), ``cd_l2`` (x1e4), ``f1_0.005``, ``f1_0.01``,
        ``nc`` (unsigned), ``failed`` (bool).
    """
    if _is_empty(recon):
        return failed_metrics()
    p_gt, n_gt = sample_surface(gt.vertices, gt.faces, n_samples, seed=seed)
    p_rec, n_rec = sample_surface(recon.vertices, recon.faces, n_samples, seed=seed + 1)
    return metrics_from_samples(p_rec, n_rec, p_gt, n_gt)


def sampling_floor(gt: trimesh.Trimesh, *, n_samples: int = 100_000, seeds=(1, 2)) -> dict:
    """The metrics of the GT against a second sampling of itself (EVAL.md floor).

    A method cannot be told apart from the GT below this; figures near it are
    saturated.
    """
    p1, n1 = sample_surface(gt.vertices, gt.faces, n_samples, seed=seeds[0])
    p2, n2 = sample_surface(gt.vertices, gt.faces, n_samples, seed=seeds[1])
    return metrics_from_samples(p2, n2, p1, n1)


#: Point-triangle pairs per vectorised batch (about 300 MB of temporaries at most).
_PAIR_CHUNK = 500_000
#: Centroid neighbours whose exact distances give each point's first upper bound.
_BOUND_K = 4


def point_triangle_distance(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Exact distance from each point to the triangle in the same row.

    Parameters
    ----------
    points : (n, 3) float
    triangles : (n, 3, 3) float

    Returns
    -------
    (n,) float64
        Euclidean distance to the closest point of the triangle (its face,
        an edge or a vertex, whichever region the point projects to).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    out = np.empty(len(p))
    for s in range(0, len(p), _PAIR_CHUNK):
        q = p[s : s + _PAIR_CHUNK]
        out[s : s + _PAIR_CHUNK] = np.linalg.norm(
            trimesh.triangles.closest_point(t[s : s + _PAIR_CHUNK], q) - q, axis=1
        )
    return out


def points_to_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact unsigned distance from every point to a triangle mesh.

    Method: an upper bound ``u`` per point from the exact distance to the
    faces of its 4 nearest face centroids (cKDTree); then every face whose
    bounding box meets the box ``p +- u`` (an R-tree bulk query) is a
    candidate, and the minimum exact point-triangle distance over them is the
    answer. The closest face is always among the candidates (its closest point
    lies in the ball of radius ``u``, inside the box), so the result is exact,
    not sampled; all steps are vectorised and chunked. Zero-area faces are
    left out (they add no surface).

    Parameters
    ----------
    points : (n, 3) float
    vertices : (v, 3) float
    faces : (f, 3) int

    Returns
    -------
    (n,) float64
        All ``inf`` when the mesh has no face with area.
    """
    from rtree import index

    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError("points must be (n, 3)")
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64).reshape(-1, 3)]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    tri = tri[np.isfinite(area2) & (area2 > 0)]
    if len(tri) == 0 or len(p) == 0:
        return np.full(len(p), np.inf)
    k = min(_BOUND_K, len(tri))
    _, near = cKDTree(tri.mean(axis=1)).query(p, k=k, workers=-1)
    near = near.reshape(len(p), k)
    bound = point_triangle_distance(np.repeat(p, k, axis=0), tri[near.ravel()])
    bound = bound.reshape(-1, k).min(axis=1)
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    prop = index.Property()
    prop.dimension = 3
    tree = index.Index(((i, (*lo[i], *hi[i]), None) for i in range(len(tri))), properties=prop)
    # widen by a hair so rounding cannot drop the bound's own face
    pad = bound * (1 + 1e-9) + 1e-12 * (1.0 + np.abs(p).max())
    best = bound.copy()
    step = max(1, _PAIR_CHUNK // 16)
    for s in range(0, len(p), step):
        q, r = p[s : s + step], pad[s : s + step, None]
        ids, counts = tree.intersection_v(q - r, q + r)
        if len(ids) == 0:
            continue
        ids = ids.astype(np.int64)
        owner = np.repeat(np.arange(len(q)), counts.astype(np.int64))
        d = point_triangle_distance(q[owner], tri[ids])
        np.minimum.at(best[s : s + step], owner, d)
    return best


def points_to_mesh_distance(points: np.ndarray, mesh: trimesh.Trimesh, **_: object) -> dict:
    """One-sided distance from each point to a mesh surface (for inputs without GT).

    Exact point-triangle distances (:func:`points_to_mesh`), summarised.

    Parameters
    ----------
    points : (n, 3) float
    mesh : trimesh.Trimesh

    Returns
    -------
    dict
        ``mean``, ``p95``, ``max`` (units of the input), ``n`` points. All
        ``inf`` when the mesh is empty.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError("points must be (n, 3)")
    if len(p) == 0:
        raise ValueError("no points")
    if _is_empty(mesh):
        return {"mean": float("inf"), "p95": float("inf"), "max": float("inf"), "n": len(p)}
    best = points_to_mesh(p, mesh.vertices, mesh.faces)
    return {
        "mean": float(best.mean()),
        "p95": float(np.percentile(best, 95)),
        "max": float(best.max()),
        "n": len(p),
    }


# --------------------------------------------------------------------------- scans (no GT)

#: Multiples of the scan's spacing at which coverage and precision are quoted.
SCAN_KS: tuple[float, ...] = (2, 4)
#: Surface samples for precision: at least this many, and ``SAMPLES_PER_S2`` per
#: spacing-square of area, capped at ``MAX_SCAN_SAMPLES``.
MIN_SCAN_SAMPLES = 100_000
SAMPLES_PER_S2 = 20
MAX_SCAN_SAMPLES = 2_000_000


def scan_spacing(points: np.ndarray) -> float:
    """A scan's spacing s: the median distance from a point to its 4th nearest
    neighbour. The 4th, not the 1st, so the near-duplicate pairs that
    overlapping strips and multiple returns leave do not shrink it."""
    from .scale import SPACING_K, point_spacing

    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) <= SPACING_K:
        raise ValueError(f"need an (n >= 5, 3) cloud for the spacing, got {p.shape}")
    return point_spacing(p, sample=None)


def _k_label(k: float) -> str:
    return f"{k:g}"


def scan_metrics(
    points: np.ndarray,
    vertices: np.ndarray | None,
    faces: np.ndarray | None,
    *,
    ks: tuple[float, ...] = SCAN_KS,
    seed: int = 0,
    spacing: float | None = None,
    max_samples: int = MAX_SCAN_SAMPLES,
) -> dict:
    """Coverage and precision of a mesh against the scan it was made from (no GT).

    With s the scan's spacing (:func:`scan_spacing`):

    - ``coverage@k``: fraction of the input points within k·s of the mesh
      (exact point-triangle distances, :func:`points_to_mesh`);
    - ``precision@k``: fraction of the mesh's *area* within k·s of an input
      point: the mesh is sampled uniformly by area (max(100k, 20 per s^2 of
      area), capped at ``max_samples``; seed ``seed``) and each sample's
      nearest input point found with a cKDTree;
    - ``p95_over_s``: the 95th percentile of the input-to-mesh distance over s.

    Parameters
    ----------
    points : (n, 3) float
        The input cloud (what the method saw).
    vertices : (v, 3) float or None
    faces : (f, 3) int or None
        The mesh; None, no faces or zero area score as a failure (coverage and
        precision 0, p95 inf).
    ks : tuple of float
    seed : int
    spacing : float, optional
        s, when already known (computed from ``points`` otherwise).

    Returns
    -------
    dict
        ``spacing``, ``points``, ``faces``, ``area``, ``samples``,
        ``coverage@k`` and ``precision@k`` per k, ``p95_over_s``,
        ``mean_over_s``, ``failed``.
    """
    p = np.asarray(points, dtype=np.float64)
    s = scan_spacing(p) if spacing is None else float(spacing)
    if not s > 0:
        raise ValueError(f"the scan's spacing must be > 0, got {s}")
    out: dict = {"spacing": s, "points": len(p), "faces": 0, "area": 0.0, "samples": 0}
    mesh = None
    if vertices is not None and faces is not None and len(faces):
        mesh = trimesh.Trimesh(vertices, faces, process=False)
    if _is_empty(mesh):
        for k in ks:
            out[f"coverage@{_k_label(k)}"] = 0.0
            out[f"precision@{_k_label(k)}"] = 0.0
        return {**out, "p95_over_s": float("inf"), "mean_over_s": float("inf"), "failed": True}
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    out["faces"] = len(f)
    out["area"] = float(mesh.area)
    d_in = points_to_mesh(p, v, f)
    m = int(round(min(max(MIN_SCAN_SAMPLES, SAMPLES_PER_S2 * out["area"] / s**2), max_samples)))
    samples, _ = sample_surface(v, f, m, seed=seed)
    d_out, _ = cKDTree(p).query(samples, k=1, workers=-1)
    out["samples"] = m
    for k in ks:
        out[f"coverage@{_k_label(k)}"] = float((d_in <= k * s).mean())
        out[f"precision@{_k_label(k)}"] = float((d_out <= k * s).mean())
    out["p95_over_s"] = float(np.percentile(d_in, 95) / s)
    out["mean_over_s"] = float(d_in.mean() / s)
    out["failed"] = False
    return out


def load_gt_frame(path: str | Path) -> tuple[trimesh.Trimesh, np.ndarray]:
    """A GT mesh normalised as EVAL.md says, with its input-frame -> GT-frame
    transform; ValueError naming the file when it cannot be read (an option
    error to the caller, raised before any work)."""
    try:
        return normalise_gt(load_gt(path))
    except Exception as exc:  # any loader failure: a bad GT file
        raise ValueError(f"{Path(path).name}: cannot read the GT mesh ({exc})") from exc


def gt_metrics(
    vertices: np.ndarray, faces: np.ndarray, gt_mesh: trimesh.Trimesh, transform: np.ndarray
) -> dict:
    """CD/F1/NC (EVAL.md) of a mesh given in the GT file's (= input's) frame.

    ``gt_mesh`` and ``transform`` are :func:`load_gt_frame`'s; the transform is
    applied to ``vertices`` so both meshes are scored in the normalised frame.
    """
    from .jsonutil import jsonable

    v = np.asarray(vertices, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]
    recon = trimesh.Trimesh(v, faces, process=False)
    return jsonable(mesh_metrics(recon, gt_mesh))
