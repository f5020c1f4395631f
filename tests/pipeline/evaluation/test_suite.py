"""The quick suite end to end: outputs written, numbers sane for ours and the peers."""

from __future__ import annotations

import json

import pytest

from pipeline.evaluation.suite import SuiteConfig, run_scans, run_suite
from tests.paths import MESHES, SCANS

pytest.importorskip("open3d")

RES = 64
# one grid spacing of the 64 grid over [-0.52, 0.52] in CD x100 units: a mean
# error above a whole voxel means the surface is misplaced, not merely coarse
ONE_VOXEL_CD = 1.04 / (RES - 1) * 100


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    cfg = SuiteConfig.named(
        "quick",
        meshes_dir=MESHES,
        scans_dir=None,
        out=out,
        shapes=("spot", "trimesh_plate_holes"),
        resolution=RES,
        device="cpu",
        command="test",
    )
    data = run_suite(cfg, log=lambda s: None)
    return out, data


@pytest.mark.slow
def test_quick_suite_writes_everything(quick):
    out, data = quick
    for name in ("summary.md", "table_noisy.md", "table_noisy.json", "records.json", "means.json"):
        assert (out / name).stat().st_size > 100, name
    for name in ("bars_cd.png", "bars_f1.png", "previews/spot.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG", name
    rec = json.loads((out / "records.json").read_text())
    assert rec["partial"] is False
    assert len(rec["records"]) == 2 * 4  # 2 shapes x 1 variant x 4 methods, none dropped
    summary = (out / "summary.md").read_text()
    assert "| CAD |" in summary and "| classic |" in summary


@pytest.mark.slow
@pytest.mark.parametrize("method", ["ours_adaptive", "ours_baseline", "poisson", "bpa"])
def test_quick_suite_numbers_are_sane(quick, method):
    _, data = quick
    recs = [r for r in data["records"] if r["method"] == method]
    for r in recs:
        assert not r["failed"], (r["shape"], r["error"])
        floor = data["floors"][r["shape"]]["cd"]
        assert floor < r["cd"]  # nothing beats a resampling of the GT itself
        bound = ONE_VOXEL_CD if method.startswith("ours") else 2 * floor
        assert r["cd"] < bound, (r["shape"], r["cd"], bound)
        # unsigned NC of unrelated normals is 0.5; 0.7 rules out a meaningless surface
        # while leaving room for the coarse 64 grid on noisy input (ours measured 0.79)
        assert r["f1_0.01"] > 0.5 and r["nc"] > 0.7
        if method.startswith("ours"):
            assert r["counts"]["queries_evaluated"] > 0
            assert {"patch", "udf", "extract"} <= set(r["timings"])


@pytest.mark.slow
def test_real_scan_row(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    (scans / "laspy_simple.las").symlink_to(SCANS / "laspy_simple.las")
    cfg = SuiteConfig(
        name="t", meshes_dir=MESHES, scans_dir=scans, out=tmp_path, resolution=RES, device="cpu"
    )
    (tmp_path / "previews").mkdir()
    (row,) = run_scans(cfg, tmp_path, log=lambda s: None)
    assert row["error"] is None, row["error"]
    assert row["faces"] > 100
    # the mesh passes near the input: 95 % of the points within 2 % of the extent
    assert row["dist_rel"]["p95"] < 0.02
    assert (tmp_path / "previews" / "scan_laspy_simple.png").exists()
