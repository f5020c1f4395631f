"""Shrinking the double cover onto the UDF's zero set (VectorAdam on vertex positions)."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from scipy import sparse

from pipeline.extract.topology import face_adjacency, face_edges


class Field(Protocol):
    """What the optimiser needs from a UDF: value and gradient in grid-index units."""

    def linear(
        self, x: torch.Tensor, *, slot: str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]: ...

    def cubic(
        self, x: torch.Tensor, *, slot: str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]: ...


@dataclass(frozen=True)
class ShrinkSchedule:
    """Knobs of the shrinking stage, in grid-index units (h = 1).

    The energy is mean UDF at vertices + mean UDF at face centroids (from
    ``centroids_from``) + ``laplacian`` * mean(w_v |L x_v|^2), with L the
    uniform Laplacian and w_v = sqrt(max A / A_v) (small triangles are smoothed
    more). Steps are VectorAdam's (one second moment per vertex, so a vertex
    moves along its gradient direction, not per coordinate), with a linear
    warm-up to ``lr`` and a cosine decay to ``lr * final_lr``. The cheap
    trilinear field moves the cover most of the way; the cubic B-spline of d^2
    takes over at ``cubic_from`` for accuracy. A last stage of
    ``normal_iterations`` drops the Laplacian and penalises tangential motion of
    the face centroids, so faces settle along their normals only.

    The first stage stops early once converged: every ``check_every``
    iterations (after the warm-up) the fraction of vertices whose last step
    exceeded ``tolerance`` is measured, and below ``converged_fraction`` the
    remaining iterations (whose steps the decay makes smaller still) are
    skipped; ``converged_fraction = 0`` runs them all.
    """

    iterations: int = 60
    warmup: int = 5
    lr: float = 0.1
    final_lr: float = 0.02
    laplacian: float = 8.6
    cubic_from: int | None = None
    centroids_from: int | None = None
    normal_iterations: int = 0
    normal_lr: float = 0.01
    normal_weight: float = 0.5
    beta1: float = 0.9
    beta2: float = 0.99
    interpolation: str = "catmull-rom"
    projections: int = 2
    unfold_passes: int = 3
    tolerance: float = 0.01
    #: 0 by default (the whole schedule): with 0.01 the shrink stopped at 45-50 of 60
    #: iterations and a pole two spacings across came out in two pieces
    #: (tests/pipeline/test_scans_synthetic.py); over 8 clouds it saved no time in all
    #: (docs/extract.md). ``converged_fraction=0.01`` is the setting that was measured.
    converged_fraction: float = 0.0
    check_every: int = 5
    #: run the first phase with the compiled CPU kernels where it applies
    #: (:mod:`pipeline.extract.shrink_kernels`: 10x less time, same arithmetic);
    #: False keeps the torch loop (the reference)
    compiled: bool = True

    def __post_init__(self) -> None:
        for name in (
            "iterations",
            "warmup",
            "cubic_from",
            "centroids_from",
            "normal_iterations",
            "projections",
        ):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ValueError(f"ShrinkSchedule.{name} must be >= 0, got {getattr(self, name)}")
        if self.lr <= 0 or self.normal_lr < 0:
            raise ValueError("ShrinkSchedule learning rates must be positive")
        if self.check_every < 1 or self.tolerance < 0 or not 0 <= self.converged_fraction < 1:
            raise ValueError(
                "ShrinkSchedule needs check_every >= 1, tolerance >= 0, converged_fraction in [0, 1)"
            )


def shrink_cover(
    vertices: np.ndarray,
    faces: np.ndarray,
    field: Field,
    *,
    schedule: ShrinkSchedule | None = None,
    device: torch.device,
    progress: Callable[[float], None] | None = None,
    topology: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    stats: dict | None = None,
    state: dict | None = None,
) -> np.ndarray:
    """Move the cover's vertices onto the zero set of ``field``.

    Parameters
    ----------
    vertices : (v, 3) float
        Cover vertices in grid-index coordinates.
    faces : (f, 3) int
    field : Field
        Gives (u, grad u) for (m, 3) float32 tensors of index coordinates.
    schedule : ShrinkSchedule, optional
    device : torch.device
    progress : callable, optional
        Called with the fraction done (0..1); may raise to abort.
    topology : (edges, pairs, edge_ids), optional
        ``face_edges(faces)[0]`` and ``face_adjacency(faces)`` when the caller
        has them (the cut needs them too): not computed again.
    stats : dict, optional
        Filled with ``iterations`` (run; fewer than scheduled when the cover
        converged, see :class:`ShrinkSchedule`).
    state : dict, optional
        Where the first stage ended (positions, moments, iteration) is kept
        here; given again (same cover and field), the first stage resumes from
        there and runs the rest of the schedule without the convergence stop,
        ending exactly where an uninterrupted run ends (what a caller whose
        cut failed on the early result does before trying another level).

    Returns
    -------
    (v, 3) float64
        Optimised positions, grid-index coordinates.
    """
    s = schedule or ShrinkSchedule()
    nv, nf = len(vertices), len(faces)
    x = torch.as_tensor(vertices, dtype=torch.float32, device=device).clone()
    fc = torch.as_tensor(faces, dtype=torch.int64, device=device)
    pairs = None
    if topology is None:
        edges, eoc, _ = face_edges(faces)
    else:
        edges, pairs, _ = topology
    # mean of the neighbours (uniform Laplacian) and face centroids as CSR
    # matrices: one sparse product each, several times faster than gather + index_add
    src = np.r_[edges[:, 0], edges[:, 1]]
    dst = np.r_[edges[:, 1], edges[:, 0]]
    deg = np.bincount(src, minlength=nv).astype(np.float64)
    nb_sp = _csr_scipy(src, dst, 1.0 / np.maximum(deg[src], 1), (nv, nv))
    neighbours = _torch_csr(nb_sp, device)
    rows = np.repeat(np.arange(nf), 3)
    to_centroid = _csr(rows, faces.ravel(), np.full(3 * nf, 1 / 3), (nf, nv), device)
    # scatter of face gradients to vertices: V/(3F) sum over the vertex's faces
    from_faces = _csr(faces.ravel(), rows, np.full(3 * nf, nv / (3.0 * nf)), (nv, nf), device)
    resume = state is not None and "x" in state
    if resume:
        x = state["x"].clone()
    w = _laplacian_weights(x, fc)[:, None] if not resume else state["w"]

    def neighbour_mean(z: torch.Tensor) -> torch.Tensor:
        return neighbours @ z

    def scatter_faces(gf: torch.Tensor) -> torch.Tensor:
        return from_faces @ gf

    m1 = torch.zeros_like(x) if not resume else state["m1"].clone()
    m2 = torch.zeros(nv, 1, device=device) if not resume else state["m2"].clone()
    total = s.iterations + s.normal_iterations
    step = 0 if not resume else state["step"]
    first = 0 if not resume else state["iterations"]

    def adam(g: torch.Tensor, lr: float, *, moving: bool = False) -> float | None:
        # VectorAdam with the bias corrections folded into the step size; with
        # ``moving``, the fraction of vertices that moved more than the tolerance
        nonlocal step
        step += 1
        m1.lerp_(g, 1 - s.beta1)
        m2.lerp_((g * g).sum(1, keepdim=True), 1 - s.beta2)
        scale = lr * math.sqrt(1 - s.beta2**step) / (1 - s.beta1**step)
        den = m2.sqrt().add_(1e-12)
        x.addcdiv_(m1, den, value=-scale)
        if not moving:
            return None
        far = m1.norm(dim=1) > (s.tolerance / scale) * den[:, 0]
        return float(far.sum()) / max(nv, 1)

    done = s.iterations
    converge = s.converged_fraction > 0 and not resume
    compiled = _compiled_first_phase(field, s, x)
    if compiled is not None:
        done = compiled(x, m1, m2, w, nb_sp, first, step, converge, progress, total)
        step += done - first
        first = s.iterations  # the loop below has nothing left to run
    for it in range(first, s.iterations):
        fine = s.cubic_from is not None and it >= s.cubic_from
        evaluate = field.cubic if fine else field.linear
        _, g = evaluate(x, slot="vertices")
        if s.centroids_from is not None and it >= s.centroids_from:
            _, gc = evaluate(to_centroid @ x, slot="centroids")
            g = g + scatter_faces(gc)
        lx = x - neighbour_mean(x)
        y = w * lx
        g = g + (2.0 * s.laplacian) * (y - neighbour_mean(y))
        check = converge and it >= s.warmup and (it + 1) % s.check_every == 0
        moving = adam(g, _lr(it, s), moving=check)
        if progress is not None:
            progress((it + 1) / total)
        if moving is not None and moving < s.converged_fraction:
            done = it + 1  # converged: the rest of the schedule would move nothing
            break
    if stats is not None:
        stats["iterations"] = done
    if state is not None:
        state.update(x=x.clone(), m1=m1.clone(), m2=m2.clone(), w=w, step=step, iterations=done)

    if s.normal_iterations:
        c0 = to_centroid @ x
        e1 = x[fc[:, 1]] - x[fc[:, 0]]
        e2 = x[fc[:, 2]] - x[fc[:, 0]]
        n0 = torch.nn.functional.normalize(torch.linalg.cross(e1, e2), dim=1, eps=1e-12)
        # fresh moments: the Laplacian's gradients no longer apply
        m1.zero_()
        m2.zero_()
        step = 0
        for it in range(s.normal_iterations):
            _, g = field.cubic(x, slot="vertices")
            c = to_centroid @ x
            _, gc = field.cubic(c, slot="centroids")
            t = torch.linalg.cross(c - c0, n0)
            tn = t.norm(dim=1, keepdim=True).clamp(min=1e-9)
            gt = torch.linalg.cross(n0, t) / tn
            g = g + scatter_faces(gc + s.normal_weight * gt)
            lr = s.normal_lr * 0.5 * (1 + math.cos(math.pi * it / s.normal_iterations))
            adam(g, lr)
            if progress is not None:
                progress((s.iterations + it + 1) / total)
    if s.projections and _compiled_projection(field, s, x):
        from pipeline.extract import shrink_kernels as K

        K.project(x.numpy(), field.table_sq, field.origin_index, float(field.pad), s.projections)
    else:
        for _ in range(s.projections):
            u, g = field.cubic(x, slot="vertices")
            x.sub_(g * (u / (g * g).sum(1).clamp(min=0.25))[:, None])
    if s.unfold_passes:
        if pairs is None:
            pairs = face_adjacency(faces, eoc)[0]
        _unfold(x, faces, pairs, field, neighbour_mean, passes=s.unfold_passes)
    return x.double().cpu().numpy()


def _unfold(
    x: torch.Tensor,
    faces: np.ndarray,
    pairs: np.ndarray,
    field: Field,
    neighbour_mean: Callable[[torch.Tensor], torch.Tensor],
    *,
    passes: int,
) -> None:
    """Re-place the vertices of flipped slivers at their neighbours' mean, projected.

    Projecting accurately onto the zero set can flip a marching-cubes sliver
    (two of its vertices land on the surface in swapped order). A face whose
    normal opposes those of at least two of its three edge-neighbours is such
    a flip (a face on the fold of an open boundary opposes one at most); its
    vertices move to their neighbours' mean and are projected again.
    """
    pa = torch.as_tensor(pairs[:, 0], device=x.device)
    pb = torch.as_tensor(pairs[:, 1], device=x.device)
    fc = torch.as_tensor(faces, device=x.device)
    for _ in range(passes):
        tri = x[fc]
        n = torch.nn.functional.normalize(
            torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), dim=1, eps=1e-12
        )
        opposed = ((n[pa] * n[pb]).sum(1) < -0.5).float()
        votes = torch.zeros(len(faces), device=x.device)
        votes.index_add_(0, pa, opposed).index_add_(0, pb, opposed)
        bad = torch.nonzero(votes >= 2).squeeze(1)
        if len(bad) == 0:
            return
        vid = torch.unique(fc[bad].reshape(-1))
        y = neighbour_mean(x)[vid]
        u, g = field.cubic(y)
        x[vid] = y - g * (u / (g * g).sum(1).clamp(min=0.25))[:, None]


def _compiled_first_phase(field: Field, s: ShrinkSchedule, x: torch.Tensor):
    """The compiled CPU loop of the first phase, or None where it does not apply.

    It applies when the phase is the trilinear grid field throughout (no cubic
    switch, no centroid term: the default schedule) on a CPU tensor; anything
    else runs the torch loop, which is also the reference the kernels are
    tested against.
    """
    if not s.compiled or x.device.type != "cpu":
        return None
    if s.cubic_from is not None or s.centroids_from is not None:
        return None
    table = getattr(field, "table", None)
    if table is None:
        return None
    from pipeline.extract import shrink_kernels as K

    origin = field.origin_index
    pad = float(field.pad)

    def run(x, m1, m2, w, nb, first, step, converge, progress, total) -> int:
        xn, m1n, m2n = x.numpy(), m1.numpy(), m2.numpy()  # shared memory: updated in place
        wn = np.ascontiguousarray(w.numpy()[:, 0])
        indptr, indices = nb.indptr.astype(np.int64), nb.indices.astype(np.int64)
        data = nb.data.astype(np.float32)
        g = np.empty_like(xn)
        y = np.empty_like(xn)
        nv = len(xn)
        key = np.full(nv, -1, dtype=np.int64)
        corners = np.empty((nv, 8), dtype=np.float32)
        for it in range(first, s.iterations):
            step += 1
            scale = _lr(it, s) * math.sqrt(1 - s.beta2**step) / (1 - s.beta1**step)
            check = converge and it >= s.warmup and (it + 1) % s.check_every == 0
            K.gradient_pass(xn, table, origin, pad, indptr, indices, data, wn, g, y, key, corners)
            far = K.adam_pass(
                xn, g, y, indptr, indices, data, 2.0 * s.laplacian, m1n, m2n,
                s.beta1, s.beta2, scale, s.tolerance if check else -1.0,
            )  # fmt: skip
            if progress is not None:
                progress((it + 1) / total)
            if check and far / max(nv, 1) < s.converged_fraction:
                return it + 1
        return s.iterations

    return run


def _compiled_projection(field: Field, s: ShrinkSchedule, x: torch.Tensor) -> bool:
    """Whether the compiled projection applies: a Catmull-Rom grid field on a CPU."""
    return (
        s.compiled
        and x.device.type == "cpu"
        and getattr(field, "table_sq", None) is not None
        and getattr(field, "kind", None) == "catmull-rom"
    )


def _csr_scipy(
    rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, shape: tuple[int, int]
) -> sparse.csr_matrix:
    """A CSR matrix from COO arrays, duplicates summed (scipy's conversion is
    linear time; torch's coalesce sorts)."""
    m = sparse.csr_matrix((vals, (rows, cols)), shape=shape)
    m.sum_duplicates()
    return m


def _csr(
    rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, shape: tuple[int, int], device
) -> torch.Tensor:
    """A float32 CSR matrix on ``device`` from COO arrays (duplicates summed)."""
    return _torch_csr(_csr_scipy(rows, cols, vals, shape), device)


def _torch_csr(m: sparse.csr_matrix, device) -> torch.Tensor:
    """``m`` as a float32 torch CSR tensor on ``device``."""
    shape = m.shape
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "CSR support is in beta"
        return torch.sparse_csr_tensor(
            torch.as_tensor(m.indptr.astype(np.int64)),
            torch.as_tensor(m.indices.astype(np.int64)),
            torch.as_tensor(m.data, dtype=torch.float32),
            size=shape,
        ).to(device)


def _lr(it: int, s: ShrinkSchedule) -> float:
    """Linear warm-up, then cosine decay from ``lr`` to ``lr * final_lr``."""
    if it < s.warmup:
        return s.lr * (it + 1) / s.warmup
    span = max(s.iterations - s.warmup, 1)
    cos = 0.5 * (1 + math.cos(math.pi * (it - s.warmup) / span))
    return s.lr * (s.final_lr + (1 - s.final_lr) * cos)


def _laplacian_weights(x: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """w_v = sqrt(max A / A_v), A_v a third of the area of v's faces, capped at 100."""
    e1 = x[faces[:, 1]] - x[faces[:, 0]]
    e2 = x[faces[:, 2]] - x[faces[:, 0]]
    area = 0.5 * torch.linalg.cross(e1, e2).norm(dim=1)
    av = torch.zeros(len(x), device=x.device).index_add_(
        0, faces.reshape(-1), (area / 3).repeat_interleave(3)
    )
    av = av.clamp(min=1e-6)
    return torch.sqrt(av.max() / av).clamp(max=100.0)
