# ruff: noqa: F811  (fixtures imported from the runner and tiled tests)
"""Every job ends, and a degraded result is never a success (real Redis, local storage).

In-process runs of the worker's task bodies: a GT mesh that cannot be scored,
a merge that raises, a tiled result whose merged mesh misses half the scan, and
a real reconstruction that the pipeline's self-check calls degraded.
"""

from __future__ import annotations

import json

import numpy as np
import trimesh

from core.jobs import InputFile
from tests.pipeline.tiling.surfaces import LatticeMC
from tests.worker.test_runner import _job, _run
from tests.worker.test_runner import env as env  # noqa: F401  (fixture)
from tests.worker.test_tiled import _drain
from tests.worker.test_tiled import _job as _tiled_job
from tests.worker.test_tiled import env as tiled_env  # noqa: F401  (fixture)


def test_gt_mesh_with_one_degenerate_triangle_fails_the_job(env, tmp_path):
    _, store, live = env
    rec = _job(store, "laspy_simple.las")
    gt = tmp_path / "gt.obj"
    trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], process=False).export(gt)
    key = rec.prefix + "gt/gt.obj"
    store.storage.put_file(key, gt)
    rec.gt = InputFile(key=key, filename="gt.obj", bytes=gt.stat().st_size)
    store.save(rec)
    assert _run(env, rec) == "failed"
    final = store.get("alpha", rec.id)
    assert final.state == "failed" and final.finished_at
    assert "GT scoring against gt.obj failed" in final.error, final.error
    assert rec.id not in live.active_jobs() and live.run_owner(rec.id) is None


def test_a_cloud_meshed_badly_ends_degraded_with_its_reasons(env, tmp_path):
    """Uniform noise in a cube at resolution 32: the real pipeline makes a mesh that
    covers about 80 % of the points; the job ends degraded, mesh and report stored."""
    _, store, live = env
    pts = np.random.default_rng(0).uniform(0, 1, (3000, 3))
    np.save(tmp_path / "noise.npy", pts)
    rec = _job(store, "laspy_simple.las", resolution=32)
    key = rec.prefix + "input/noise.npy"
    store.storage.put_file(key, tmp_path / "noise.npy")
    rec.input = InputFile(
        key=key, filename="noise.npy", bytes=(tmp_path / "noise.npy").stat().st_size
    )
    store.save(rec)
    assert _run(env, rec) == "degraded"
    final = store.get("alpha", rec.id)
    assert final.state == "degraded"
    check = final.metrics["self_check"]
    assert check["status"] == "degraded" and check["coverage"] < 0.9
    assert final.warnings == check["reasons"] and final.error.startswith("degraded result: ")
    assert {"mesh.ply", "report.json"} <= {a.name for a in final.artifacts}
    report = json.loads(store.storage.get_bytes(final.prefix + "report.json"))
    assert report["self_check"]["status"] == "degraded"


class HalfTiles(LatticeMC):
    """Meshes only the tiles whose x index is even: the merged mesh misses the rest."""

    def __call__(self, points, tile, plan):
        v, f, rep = super().__call__(points, tile, plan)
        if tile.index[0] % 2:
            return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), rep
        return v, f, rep


def test_tiled_merged_self_check_marks_degraded(tiled_env, tmp_path):
    _, store, _ = tiled_env
    rec = _tiled_job(store, tmp_path, voxel=0.01, resolution=128)
    outcomes, _ = _drain(tiled_env, rec, HalfTiles("plane"))
    final = store.get(rec.tenant, rec.id)
    assert outcomes[-1] == "degraded" and final.state == "degraded", final.error
    assert final.metrics["self_check"]["coverage"] < 0.9 and final.warnings


def test_tiled_self_check_ok_on_a_full_mesh(tiled_env, tmp_path):
    _, store, _ = tiled_env
    rec = _tiled_job(store, tmp_path, voxel=0.01, resolution=128)
    _drain(tiled_env, rec, LatticeMC("plane"))
    final = store.get(rec.tenant, rec.id)
    assert final.state == "succeeded", final.error
    assert final.metrics["self_check"]["status"] == "ok"


def test_merge_that_raises_fails_the_job(tiled_env, tmp_path, monkeypatch):
    import pipeline.tiling.run as run

    def boom(*a, **k):
        raise RuntimeError("seam fill blew up")

    monkeypatch.setattr(run, "merge_tile_results", boom)
    _, store, live = tiled_env
    rec = _tiled_job(store, tmp_path, voxel=0.01, resolution=128)
    outcomes, _ = _drain(tiled_env, rec, LatticeMC("plane"))
    final = store.get(rec.tenant, rec.id)
    assert outcomes[-1] == "failed" and final.state == "failed"
    assert final.error == "merging the tiles failed: RuntimeError: seam fill blew up"
