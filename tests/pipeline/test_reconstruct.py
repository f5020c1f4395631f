"""reconstruct(): wiring with stand-ins (fast), then end to end with the real
network and extractor on a sampled sphere and an open sheet read from files.

The stand-ins are the exact UDF of the cloud (distance to the nearest patch point)
and marching cubes; they check counts, modes, frames, progress and abort without
depending on how well the network is trained. The end-to-end checks use the
shipped network and DCUDF and bound the Chamfer distance (EVAL.md).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
from scipy.spatial import Delaunay

import pipeline.reconstruct as R
from pipeline.io import PointCloud, PointCloudError
from pipeline.metrics import mesh_metrics, sample_surface
from pipeline.scale import NOISY_FRACTION, SPARSE_SPACING

RES = 64  # test resolution: r0 = 0.072, h = 0.019 (unit cube)


class NearestPoint:
    """UDF = distance from the query to the nearest point of its patch."""

    k = 128
    info = {"name": "nearest-point stand-in"}

    def __init__(self) -> None:
        self.calls = 0

    def predict(self, queries, patches, *, weights=None, progress=None):
        self.calls += len(queries)
        d = np.linalg.norm(patches - queries[:, None, :], axis=2).min(axis=1)
        if progress is not None:
            progress(1.0)
        return d.astype(np.float32)


def marching_cubes(udf, bounds, *, iso=None, cut=True, device="auto", progress=None, **_):
    from skimage.measure import marching_cubes as mc

    n = udf.shape[0]
    h = (bounds[1, 0] - bounds[0, 0]) / (n - 1)
    v, f, _, _ = mc(np.minimum(udf, 1.0), level=(iso or 1.2) * h, spacing=(h, h, h))
    if progress is not None:
        progress(1.0)
    return SimpleNamespace(vertices=v + bounds[0], faces=f.astype(np.int64), timings={}, info={})


def sphere(n: int, *, seed: int = 0, centre=(0.0, 0.0, 0.0), radius=0.5):
    gt = trimesh.creation.icosphere(4, radius=radius)
    gt.apply_translation(centre)
    pts, _ = sample_surface(gt.vertices, gt.faces, n, seed=seed)
    return gt, pts


def sheet(n: int, *, seed: int = 0):
    """An open, gently curved square sheet (boundary on all four sides)."""
    x, y = np.meshgrid(np.linspace(-0.5, 0.5, 41), np.linspace(-0.5, 0.5, 41))
    z = 0.12 * np.sin(3 * x) * np.cos(2 * y)
    xy = np.c_[x.ravel(), y.ravel()]
    gt = trimesh.Trimesh(np.c_[xy, z.ravel()], Delaunay(xy).simplices, process=False)
    pts, _ = sample_surface(gt.vertices, gt.faces, n, seed=seed)
    return gt, pts


def test_adaptive_vs_baseline_counts(standins):
    _, pts = sphere(6000)
    pc = PointCloud.from_array(pts)
    a = R.reconstruct(pc, R.ReconstructConfig.from_flat(resolution=RES, refine_threshold=None))
    b = R.reconstruct(pc, R.ReconstructConfig.from_flat(mode="baseline", resolution=RES))
    ca, cb = a.report["counts"], b.report["counts"]
    assert cb["queries_filled"] == 0 and ca["queries_filled"] > 0
    # the coarse lattice holds ~1/8 of the fine near-surface sites
    assert 0.08 < ca["queries_evaluated"] / cb["queries_evaluated"] < 0.2
    assert standins.calls == ca["queries_evaluated"] + cb["queries_evaluated"]
    for res in (a, b):
        assert set(res.report["timings"]) >= {"read", "patch", "udf", "extract", "total"}
        r = np.linalg.norm(res.vertices, axis=1)
        assert abs(np.median(r) - 0.5) < 0.02  # the iso-surface hugs the sphere


def test_kink_fill_is_closer_to_the_exact_udf_near_the_surface(standins, monkeypatch):
    # the stand-in network is the UDF of the cloud: compare the filled sites of
    # both rules with the distance to the sphere where it is under 2 fine spacings
    from pipeline.normalise import fit_unit_cube
    from pipeline.queries import Grid

    _, pts = sphere(15000)
    grids = {}
    for rule in ("paper", "kink"):

        def keep(udf, bounds, rule=rule, **kw):
            grids[rule] = udf.copy()
            return marching_cubes(udf, bounds, **kw)

        monkeypatch.setattr(R, "_extract", keep)
        res = R.reconstruct(
            PointCloud.from_array(pts), R.ReconstructConfig.from_flat(resolution=RES, fill=rule)
        )
        assert res.report["options"]["fill"] == rule
    grid = Grid.for_resolution(RES)
    unit = fit_unit_cube(pts)
    centre, rim = unit.forward(np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]]))
    xyz = grid.xyz(np.arange(grid.n**3)).reshape(*grid.shape, 3)
    exact = np.abs(np.linalg.norm(xyz - centre, axis=-1) - np.linalg.norm(rim - centre))
    filled = (grids["paper"] < R.FAR) & (grids["paper"] != grids["kink"])
    near = filled & (exact < 2 * grid.h)
    assert near.sum() > 1000
    err = {r: float(np.abs(g[near] - exact[near]).mean()) for r, g in grids.items()}
    # measured at RES 64 (h = 0.0187): paper 0.30 h, kink 0.15 h (0.51 of it)
    assert err["kink"] < 0.7 * err["paper"], err


def test_refinement_adds_sites_where_sigma_is_high(standins):
    gt = trimesh.creation.box(extents=(0.8, 0.8, 0.8))
    pts, _ = sample_surface(gt.vertices, gt.faces, 8000, seed=0)
    pc = PointCloud.from_array(pts)
    off = R.reconstruct(pc, R.ReconstructConfig.from_flat(resolution=RES, refine_threshold=None))
    on = R.reconstruct(pc, R.ReconstructConfig.from_flat(resolution=RES, refine_threshold=0.05))
    st = on.report["stages"]
    assert st["refined_parents"] > 0 and st["refinement_sites"] > st["refined_parents"]
    assert st["refinement_sites"] <= 26 * st["refined_parents"]
    added = on.report["counts"]["queries_evaluated"] - off.report["counts"]["queries_evaluated"]
    assert 0 < added <= st["refinement_sites"]
    pcts = st["sigma_percentiles"]
    assert pcts["p10"] <= pcts["p40"] <= pcts["p60"] <= pcts["p90"]


def test_near_zero_pass_evaluates_the_filled_sites_by_the_zero_set(standins, monkeypatch):
    """refine_near: the filled fine sites below the gate are evaluated (the stand-in
    network is the exact UDF of the cloud, so those sites then hold it), and the
    counts move from filled to evaluated."""
    _, clean = sphere(8000)
    rng = np.random.default_rng(1)
    pts = clean + rng.normal(0, 0.008, clean.shape)  # noise >= 0.2 voxel: the pass runs
    pc = PointCloud.from_array(pts)
    grids = {}

    def keep(udf, bounds, **kw):
        grids[len(grids)] = udf.copy()
        return marching_cubes(udf, bounds, **kw)

    monkeypatch.setattr(R, "_extract", keep)
    base = dict(resolution=RES, refine_threshold=None, outliers="off", smooth=0)
    off = R.reconstruct(pc, R.ReconstructConfig.from_flat(**base, refine_near=0))
    on = R.reconstruct(pc, R.ReconstructConfig.from_flat(**base, refine_near=1.5))
    co, cn = off.report["counts"], on.report["counts"]
    added = cn["queries_evaluated"] - co["queries_evaluated"]
    assert added > 0.2 * co["queries_evaluated"]  # a band of ~3 fine sites across the surface
    assert cn["queries_filled"] == co["queries_filled"] - added
    assert on.report["stages"]["near_zero_sites"] == added
    assert (
        cn["queries_evaluated"] + cn["queries_filled"]
        == co["queries_evaluated"] + co["queries_filled"]
    )
    g_off, g_on = grids[0], grids[1]
    from pipeline.queries import Grid

    h = Grid.for_resolution(RES).h
    changed = g_on != g_off
    assert 0 < changed.sum() <= added  # only re-evaluated sites move (a few keep their value)
    assert (g_off[changed] < 1.5 * h).all()  # and only sites the fill put below the gate
    assert on.report["grid"]["noise"] >= NOISY_FRACTION * h
    # on clean data the fill is near-exact by the zero set: no pass
    a = R.reconstruct(
        PointCloud.from_array(clean), R.ReconstructConfig.from_flat(**base, refine_near=0)
    )
    b = R.reconstruct(
        PointCloud.from_array(clean), R.ReconstructConfig.from_flat(**base, refine_near=1.5)
    )
    assert a.report["counts"] == b.report["counts"]
    # on a cloud as sparse as its grid it runs (pipeline.scale.is_sparse)
    _, few = sphere(500)
    cfg_few = dict(base, refine_near=1.5)
    sp = R.reconstruct(PointCloud.from_array(few), R.ReconstructConfig.from_flat(**cfg_few))
    sp0 = R.reconstruct(
        PointCloud.from_array(few), R.ReconstructConfig.from_flat(**dict(cfg_few, refine_near=0))
    )
    assert sp.report["grid"]["spacing"] >= SPARSE_SPACING * h
    assert sp.report["counts"]["queries_evaluated"] > sp0.report["counts"]["queries_evaluated"]
    # and where asked for on every cloud
    c = R.reconstruct(
        PointCloud.from_array(clean),
        R.ReconstructConfig.from_flat(**base, refine_near=1.5, refine_near_always=True),
    )
    assert c.report["counts"]["queries_evaluated"] > 1.2 * a.report["counts"]["queries_evaluated"]


def test_output_in_input_frame_with_offset(standins):
    _, pts = sphere(5000, centre=(3.0, -2.0, 1.0), radius=2.0)
    big = pts + np.array([512_000.0, 5_400_000.0, 300.0])
    pc = PointCloud.from_array(big)
    assert pc.offset[1] > 5e6
    res = R.reconstruct(pc, R.ReconstructConfig.from_flat(resolution=RES))
    centre = np.array([512_003.0, 5_399_998.0, 301.0])
    r = np.linalg.norm(res.vertices - centre, axis=1)
    assert abs(np.median(r) - 2.0) < 0.08


def test_progress_is_monotone_and_abort_propagates(standins, tmp_path):
    _, pts = sphere(4000)
    seen = []
    R.reconstruct(
        PointCloud.from_array(pts),
        R.ReconstructConfig.from_flat(resolution=32),
        progress=lambda s, f: seen.append((s, f)),
    )
    fr = [f for _, f in seen]
    assert fr == sorted(fr) and fr[-1] == 1.0
    assert {s for s, _ in seen} >= {"read", "patch", "udf", "extract", "done"}

    class Cancel(Exception):
        pass

    def abort(stage, frac):
        if stage == "udf":
            raise Cancel

    with pytest.raises(Cancel):
        R.reconstruct(
            PointCloud.from_array(pts), R.ReconstructConfig.from_flat(resolution=32), progress=abort
        )


def test_bad_inputs(standins, tmp_path):
    with pytest.raises(ValueError, match="mode"):
        R.reconstruct(
            PointCloud.from_array(np.zeros((20, 3)) + np.arange(20)[:, None]),
            R.ReconstructConfig.from_flat(mode="fast"),
        )
    with pytest.raises(PointCloudError, match="at least"):
        R.reconstruct(PointCloud.from_array(np.random.default_rng(0).normal(size=(5, 3))))
    with pytest.raises(ValueError, match="even"):
        R.ReconstructConfig.from_flat(resolution=63)
    sparse = np.random.default_rng(1).uniform(-1, 1, (30, 3))
    with pytest.raises(R.ReconstructionError, match="sparse"):
        R.reconstruct(PointCloud.from_array(sparse), R.ReconstructConfig.from_flat(resolution=128))


# ----------------------------------------------------------------- end to end (real parts)

#: CD x100 (EVAL.md, L1, both directions) bound at resolution 64: the fine spacing is
#: h = 0.019, so 2.0 means a mean two-way error under ~1.1 h. Measured with the first
#: shipped checkpoints: sphere 1.0-1.1, sheet 0.9 (docs/pipeline.md).
CD_BOUND = 2.0


@pytest.mark.slow
@pytest.mark.parametrize("shape,suffix", [("sphere", ".ply"), ("sheet", ".xyz")])
def test_end_to_end_from_files(tmp_path, shape, suffix):
    gt, pts = (sphere if shape == "sphere" else sheet)(8000)
    path = tmp_path / f"{shape}{suffix}"
    if suffix == ".ply":
        path.write_bytes(trimesh.PointCloud(pts).export(file_type="ply"))
    else:
        np.savetxt(path, pts)
    res = R.reconstruct(path, R.ReconstructConfig.from_flat(resolution=RES, device="cpu"))
    m = mesh_metrics(trimesh.Trimesh(res.vertices, res.faces, process=False), gt, n_samples=20_000)
    assert not m["failed"]
    assert m["cd"] < CD_BOUND, m
    assert res.report["model"]["name"]
    assert res.report["counts"]["faces"] == len(res.faces) > 500


def test_the_snap_reads_the_field_it_was_extracted_from():
    """``_field_at``: the trilinear field at a vertex (the distance to a plane,
    exact for a linear field), and no opinion (NaN) where the stencil touches a
    site the field stopped at (FAR)."""
    from pipeline.queries import Grid

    grid = Grid.for_resolution(32)
    z = grid.lo + np.arange(grid.n) * grid.h
    udf = np.broadcast_to(np.abs(z - 0.013)[None, None, :], grid.shape).astype(np.float32).copy()
    xyz = np.array([[0.1, -0.2, 0.013 + 1.3 * grid.h], [0.0, 0.0, 0.013 + 2.7 * grid.h]])
    np.testing.assert_allclose(R._field_at(udf, grid, xyz), [1.3 * grid.h, 2.7 * grid.h], rtol=1e-5)
    i = np.round((xyz[0] - grid.lo) / grid.h).astype(int)
    udf[i[0], i[1], i[2]] = R.FAR
    value = R._field_at(udf, grid, xyz)
    assert np.isnan(value[0]) and np.isfinite(value[1])
