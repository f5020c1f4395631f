"""DCUDF extraction on analytic UDF grids: accuracy, topology, manifoldness, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from pipeline.extract import CutSettings, ExtractResult, extract_mesh
from pipeline.extract.topology import (
    boundary_edge_count,
    euler_characteristic,
    face_adjacency,
    face_components,
    face_edges,
    non_manifold_edge_count,
    split_non_manifold_vertices,
)
from tests.pipeline.extract import shapes as S

# Thresholds, in grid spacings h (measured values: docs/extract.md):
# - output -> truth, mean over 20k area samples: < 0.05 h (issue 4); measured
#   0.002-0.03 h (the cube's rounded edges are the worst).
# - truth -> output (2k samples of the true surface, exact point-mesh
#   distance): mean < 0.05 h, max < 1 h; measured mean <= 0.026 h, max <= 0.51 h
#   (open boundaries come out slightly shrunk, cube corners rounded).
# - folded face pairs (dihedral angle > 120 degrees): closed shapes at most 20
#   (measured 0-10, at the cube's corners); open shapes only within 1 h of the
#   output boundary (the collapsed rim of the cover) and at most one per
#   boundary edge (measured up to 0.43 per edge, two sheets).
MEAN_OUT = 0.05
MEAN_IN = 0.05
MAX_IN = 1.0
FOLDS_CLOSED = 20


def _folds(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Centroids of the face pairs folded over by more than 120 degrees, (k, 3)."""
    pairs, _ = face_adjacency(f)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    bad = (n[pairs[:, 0]] * n[pairs[:, 1]]).sum(1) < -0.5
    return tri[pairs[bad, 0]].mean(1)


def _check(shape: S.Shape, res: ExtractResult, n: int) -> dict:
    h = 1.0 / (n - 1)
    v, f = res.vertices, res.faces
    assert v.dtype == np.float64 and f.dtype == np.int64 and v.shape[1] == 3 and f.shape[1] == 3
    assert len(f) > 100
    mesh = trimesh.Trimesh(v, f, process=False)
    rng = np.random.default_rng(0)
    out_pts, _ = trimesh.sample.sample_surface(mesh, 20000, seed=1)
    d_out = shape.distance(out_pts) / h
    true_pts = shape.sample(2000, rng)
    _, d_in, _ = trimesh.proximity.closest_point(mesh, true_pts)
    d_in = d_in / h
    stats = {"out_mean": d_out.mean(), "in_mean": d_in.mean(), "in_max": d_in.max()}
    assert d_out.mean() < MEAN_OUT, stats
    assert d_in.mean() < MEAN_IN, stats
    assert d_in.max() < MAX_IN, stats
    assert int(face_components(f).max()) + 1 == shape.components
    assert euler_characteristic(f) == shape.euler
    assert non_manifold_edge_count(f) == 0
    # no non-manifold vertex: splitting fans adds no vertex
    v2, _ = split_non_manifold_vertices(v, f)
    assert len(v2) == len(v)
    n_boundary = boundary_edge_count(f)
    folds = _folds(v, f)
    if shape.open:
        assert n_boundary > 0  # the open boundary is kept
        assert len(folds) <= n_boundary, (len(folds), n_boundary)
        if len(folds):
            e, _, counts = face_edges(f)
            bv = v[np.unique(e[counts == 1])]
            near = np.min(np.linalg.norm(folds[:, None] - bv[None], axis=2), axis=1) / h
            assert near.max() < 1.0
    else:
        assert n_boundary == 0
        assert len(folds) <= FOLDS_CLOSED
    return stats


CASES = [
    (S.sphere(), 64),
    (S.hemisphere(), 64),
    (S.sheet(), 64),
    (S.two_sheets(4.0 / 63), 64),
    (S.cube(), 64),
    (S.cylinder(), 64),
    (S.sphere(0.4), 128),
]


@pytest.mark.parametrize(("shape", "n"), CASES, ids=[f"{s.name}-{n}" for s, n in CASES])
def test_analytic_shapes(shape: S.Shape, n: int) -> None:
    torch.manual_seed(0)
    res = extract_mesh(S.grid(shape, n), S.BOUNDS, device="cpu")
    _check(shape, res, n)
    assert set(res.timings) == {"cover", "optimise", "cut", "cleanup"}
    assert all(t >= 0 for t in res.timings.values())


def test_far_values_next_to_the_band_do_not_hurt() -> None:
    """Sites beyond 2.5 h hold the 'not evaluated' value 10, as the pipeline passes them."""
    n = 64
    h = 1.0 / (n - 1)
    shape = S.hemisphere()
    udf = S.grid(shape, n)
    udf[udf > 2.5 * h] = 10.0
    res = extract_mesh(udf, S.BOUNDS, device="cpu")
    _check(shape, res, n)


def test_world_frame_of_an_offset_box() -> None:
    """A box not starting at -1 (the reference's grid-to-world bug) maps sites exactly."""
    n = 48
    lo, size = np.array([3.0, -7.0, 11.5]), 2.0
    shape = S.sphere(0.3)
    axes = [np.linspace(0, 1, n) - 0.5] * 3
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    udf = (shape.distance(pts) * size).reshape(n, n, n)
    bounds = np.stack([lo, lo + size])
    res = extract_mesh(udf, bounds, device="cpu")
    centre = lo + size / 2
    r = np.linalg.norm(res.vertices - centre, axis=1)
    h = size / (n - 1)
    assert np.abs(r - 0.3 * size).mean() < 0.05 * h


def test_no_cut_keeps_both_layers() -> None:
    n = 48
    shape = S.sheet()
    cut = extract_mesh(S.grid(shape, n), S.BOUNDS, device="cpu")
    both = extract_mesh(S.grid(shape, n), S.BOUNDS, device="cpu", cut=False)
    assert boundary_edge_count(both.faces) == 0  # the closed sausage
    assert len(both.faces) > 1.7 * len(cut.faces)


def test_field_callable_replaces_the_grid() -> None:
    n = 40
    shape = S.sphere(0.3)
    h = 1.0 / (n - 1)

    def udf(p: torch.Tensor) -> torch.Tensor:
        return (p.norm(dim=1) - 0.3).abs()

    res = extract_mesh(S.grid(shape, n), S.BOUNDS, device="cpu", field=udf)
    d = shape.distance(res.vertices) / h
    assert d.mean() < MEAN_OUT
    assert euler_characteristic(res.faces) == 2


def test_patchy_floor_retries_a_higher_level() -> None:
    """A learned field on noisy input rises above 1.2 h in patches along the surface:
    the layers of the 1.2 h cover join through the gaps and the cut keeps almost
    nothing; the default tries higher levels until a cut keeps one layer."""
    n = 64
    h = 1.0 / (n - 1)
    axes = [np.linspace(-0.5, 0.5, n)] * 3
    p = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    k = 2 * np.pi / 0.15
    patches = np.sin(k * p[..., 0]) * np.sin(k * p[..., 1]) * np.sin(k * p[..., 2]) > 0.2
    udf = (S.grid(S.sphere(0.3), n) + 1.5 * h * patches).astype(np.float32)
    fixed = extract_mesh(udf, S.BOUNDS, device="cpu", iso=1.2)
    assert len(fixed.faces) < 0.1 * fixed.info["cover_faces"]  # the failure retried below
    res = extract_mesh(udf, S.BOUNDS, device="cpu")
    tried = res.info["iso_tried"]
    assert tried[0] == {"iso": 1.2, "kept_fraction": pytest.approx(0.0, abs=0.1)}
    assert len(tried) > 1 and tried[-1]["kept_fraction"] > 0.4
    assert res.info["iso"] == tried[-1]["iso"]
    d = np.abs(np.linalg.norm(res.vertices, axis=1) - 0.3) / h
    assert d.mean() < 0.5
    assert euler_characteristic(res.faces) == 2


def test_nothing_below_the_first_level_tries_the_next() -> None:
    n = 48
    h = 1.0 / (n - 1)
    udf = S.grid(S.sphere(0.3), n) + 1.3 * h  # a field that never comes below 1.3 h
    res = extract_mesh(udf, S.BOUNDS, device="cpu")
    assert res.info["iso_tried"][0] == {"iso": 1.2, "kept_fraction": 0.0}
    assert res.info["iso"] == 1.6 and len(res.faces) > 1000
    with pytest.raises(RuntimeError, match="below the iso-value"):
        extract_mesh(udf, S.BOUNDS, device="cpu", iso=1.2)


def test_progress_is_monotone_and_can_abort() -> None:
    n = 32
    udf = S.grid(S.sphere(0.3), n)
    seen: list[float] = []
    extract_mesh(udf, S.BOUNDS, device="cpu", progress=seen.append)
    assert seen[-1] == 1.0 and all(b >= a for a, b in zip(seen, seen[1:], strict=False))

    class Stop(Exception):
        pass

    def stop(f: float) -> None:
        if f > 0.3:
            raise Stop

    with pytest.raises(Stop):
        extract_mesh(udf, S.BOUNDS, device="cpu", progress=stop)


def test_invalid_input() -> None:
    good = S.grid(S.sphere(0.3), 16)
    with pytest.raises(ValueError, match="n, n, n"):
        extract_mesh(good[:, :, :8], S.BOUNDS)
    with pytest.raises(ValueError, match="NaN"):
        bad = good.copy()
        bad[0, 0, 0] = np.nan
        extract_mesh(bad, S.BOUNDS)
    with pytest.raises(ValueError, match="unsigned"):
        extract_mesh(good - 1.0, S.BOUNDS)
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        extract_mesh(good, np.zeros(6))
    with pytest.raises(ValueError, match="exceed"):
        extract_mesh(good, S.BOUNDS[::-1])
    with pytest.raises(ValueError, match="cube"):
        extract_mesh(good, np.array([[0, 0, 0], [1, 1, 2.0]]))
    with pytest.raises(ValueError, match="iso"):
        extract_mesh(good, S.BOUNDS, iso=0.0)
    with pytest.raises(ValueError, match="device"):
        extract_mesh(good, S.BOUNDS, device="tpu")
    with pytest.raises(RuntimeError, match="nothing to extract"):
        extract_mesh(np.full((16, 16, 16), 10.0), S.BOUNDS)


def test_shrinking_stops_on_convergence() -> None:
    """The first stage ends once almost no vertex moves (issue 15); the mesh is as
    accurate as with the whole schedule, and ``converged_fraction=0`` runs it all."""
    from pipeline.extract import ShrinkSchedule

    n = 64
    shape = S.sphere()
    early = extract_mesh(
        S.grid(shape, n), S.BOUNDS, device="cpu", schedule=ShrinkSchedule(converged_fraction=0.01)
    )
    full = extract_mesh(S.grid(shape, n), S.BOUNDS, device="cpu")  # the default: all of it
    assert early.info["shrink_iterations"] < ShrinkSchedule().iterations
    assert full.info["shrink_iterations"] == ShrinkSchedule().iterations
    _check(shape, early, n)
    h = 1.0 / (n - 1)
    d_early = shape.distance(early.vertices).mean() / h
    d_full = shape.distance(full.vertices).mean() / h
    assert d_early < d_full + 0.005
    with pytest.raises(ValueError, match="check_every"):
        ShrinkSchedule(check_every=0)


def test_grid_field_runs_match_site_gathers() -> None:
    """The stencils gathered as runs along z equal the interpolants written out."""
    from pipeline.extract.interpolate import GridField

    rng = np.random.default_rng(0)
    u = rng.random((9, 10, 11)).astype(np.float32)
    f = GridField(u, np.zeros(3, int), device=torch.device("cpu"))
    x = torch.as_tensor(rng.random((50, 3)) * [7, 8, 9] + 0.5, dtype=torch.float32)
    val, grad = f.linear(x)
    i = np.floor(x.numpy()).astype(int)
    t = x.numpy() - i
    ref = np.zeros(len(x))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = (
                    np.where(dx, t[:, 0], 1 - t[:, 0])
                    * np.where(dy, t[:, 1], 1 - t[:, 1])
                    * np.where(dz, t[:, 2], 1 - t[:, 2])
                )
                ref += w * u[i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz]
    assert np.allclose(val.numpy(), ref, atol=1e-5)
    # Catmull-Rom reproduces d^2 of a linear field exactly: sqrt gives it back
    a = np.arange(9, dtype=np.float32)[:, None, None] * np.ones((9, 10, 11), np.float32) + 1
    g = GridField(a, np.zeros(3, int), device=torch.device("cpu"))
    xs = torch.as_tensor(rng.random((50, 3)) * [4, 5, 6] + 2, dtype=torch.float32)
    v2, g2 = g.cubic(xs, slot="p")
    assert np.allclose(v2.numpy(), xs[:, 0].numpy() + 1, atol=1e-3)
    assert np.allclose(g2.numpy(), [[1, 0, 0]] * 50, atol=1e-3)
    v3, _ = g.cubic(xs + 0.3, slot="p")  # the slot's cache re-gathers moved stencils
    assert np.allclose(v3.numpy(), xs[:, 0].numpy() + 1.3, atol=1e-3)


def test_resumed_shrinking_ends_where_a_whole_run_ends() -> None:
    """A cut that fails on the early-stopped cover resumes the schedule where it
    stopped (issue 15: a retry reuses the work done): same positions as a run of
    the whole schedule."""
    from pipeline.extract import ShrinkSchedule
    from pipeline.extract.cover import double_cover
    from pipeline.extract.interpolate import GridField
    from pipeline.extract.optimise import shrink_cover

    n = 48
    h = 1.0 / (n - 1)
    v = S.grid(S.sphere(0.3), n) / h
    verts, faces = double_cover(v, 1.2)
    dev = torch.device("cpu")
    field = GridField(v, np.zeros(3, int), device=dev)
    state: dict = {}
    stats: dict = {}
    early = ShrinkSchedule(converged_fraction=0.01)
    shrink_cover(verts, faces, field, device=dev, schedule=early, state=state, stats=stats)
    assert stats["iterations"] < ShrinkSchedule().iterations
    resumed = shrink_cover(
        verts, faces, field, device=dev, schedule=early, state=state, stats=stats
    )
    assert stats["iterations"] == ShrinkSchedule().iterations
    field = GridField(v, np.zeros(3, int), device=dev)
    whole = shrink_cover(
        verts, faces, field, device=dev, schedule=ShrinkSchedule(converged_fraction=0)
    )
    assert np.allclose(resumed, whole, atol=1e-5)


def test_whole_imbalance_keeps_a_thin_part_whole() -> None:
    """A line (a wire thinner than the cover's offset) beside a sheet: the wire's
    cover is one sausage with no two layers, so its best cut is unbalanced and
    keeps part of it; ``whole_imbalance`` keeps that sausage whole, the sheet
    (most of the cover) is still cut."""
    n = 64
    axes = [np.linspace(-0.5, 0.5, n)] * 3
    p = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    sheet = S.sheet(half=0.4, z0=-0.3).distance(p)
    z = np.clip(p[:, 2], -0.1, 0.4)
    wire = np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2 + (p[:, 2] - z) ** 2)
    udf = np.minimum(sheet, wire).reshape(n, n, n).astype(np.float32)
    both = extract_mesh(udf, S.BOUNDS, device="cpu", cut=False, iso=1.2)
    on_wire = (both.vertices[both.faces].mean(1)[:, 2] > -0.05).sum()
    runs = {}
    for wi in (None, 0.3):
        r = extract_mesh(
            udf, S.BOUNDS, device="cpu", iso=1.2, cut_settings=CutSettings(whole_imbalance=wi)
        )
        runs[wi] = (
            (r.vertices[r.faces].mean(1)[:, 2] > -0.05).sum(),
            r.info["sausages_kept_whole"],
        )
    assert runs[0.3][1] == 1 and runs[0.3][0] >= 0.95 * on_wire
    assert runs[None][1] == 0 and runs[None][0] < 0.9 * on_wire
