"""Reconstruction quality metrics and GT/input preparation of the evaluation protocol.

Implements ``/work/shared/EVAL.md``: GT normalisation (scenes concatenated,
coincident vertices merged, duplicate faces dropped, unit bounding box),
the input clouds (``clean``, ``noisy``, ``outliers``, ``sparse``), the mesh
metrics (L1 Chamfer x100, L2 Chamfer x1e4, F1 at 0.005 and 0.01, unsigned
normal consistency), the sampling floor, and a one-sided point-to-mesh
distance for inputs without GT.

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


def points_to_mesh_distance(
    points: np.ndarray, mesh: trimesh.Trimesh, *, k: int = 8, seed: int = 0
) -> dict:
    """One-sided distance from each point to a mesh surface (for inputs without GT).

    Method: the mesh is sampled densely (at least 200,000 samples and 4 per
    point); for each point the faces of its ``k`` nearest samples are the
    candidates and the exact point-triangle distance to them is taken
    (vectorised ``trimesh.triangles.closest_point``). The result is an upper
    bound on the true distance, exact whenever the closest face is among the
    candidates, and far faster than ``trimesh.proximity`` on 10^5 points.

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
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    # sample face ids directly so the candidates are faces
    tri = v[f]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    m = max(200_000, 4 * len(p))
    rng = np.random.default_rng(seed)
    cdf = np.cumsum(area)
    face = np.minimum(np.searchsorted(cdf, rng.random(m) * cdf[-1], side="right"), len(f) - 1)
    u, w = rng.random(m), rng.random(m)
    flip = u + w > 1
    u[flip], w[flip] = 1 - u[flip], 1 - w[flip]
    t = tri[face]
    samples = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + w[:, None] * (t[:, 2] - t[:, 0])
    # every face with area also contributes its centroid, so small faces are candidates
    cent_faces = np.flatnonzero(area > 0)
    samples = np.concatenate([samples, tri[cent_faces].mean(axis=1)])
    face = np.concatenate([face, cent_faces])
    kk = min(k, len(samples))
    _, idx = cKDTree(samples).query(p, k=kk, workers=-1)
    idx = idx.reshape(len(p), kk)
    cand = face[idx]  # (n, k)
    best = np.full(len(p), np.inf)
    chunk = 200_000 // kk + 1
    for s in range(0, len(p), chunk):  # bounded memory, vectorised inside
        c = cand[s : s + chunk].reshape(-1)
        q = np.repeat(p[s : s + chunk], kk, axis=0)
        cp = trimesh.triangles.closest_point(tri[c], q)
        d = np.linalg.norm(cp - q, axis=1).reshape(-1, kk)
        best[s : s + chunk] = d.min(axis=1)
    return {
        "mean": float(best.mean()),
        "p95": float(np.percentile(best, 95)),
        "max": float(best.max()),
        "n": len(p),
    }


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
