"""The scan benchmark (``geola eval --suite scans``) end to end on one tiny made-up scan."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.evaluation.scans import (
    SCANS_BEGIN,
    SCANS_END,
    ScanSuiteConfig,
    find_scans,
    run_scan_method,
    run_scan_suite,
)


def _terrain(n: int = 36, seed: int = 0) -> np.ndarray:
    """A gently curved height field in metres, 0.5 m spacing, with a little noise."""
    g = np.arange(n) * 0.5
    xx, yy = np.meshgrid(g, g, indexing="ij")
    z = 0.8 * np.sin(xx / 5.0) + 0.3 * np.cos(yy / 4.0)
    noise = np.random.default_rng(seed).normal(0, 0.01, xx.shape)
    return np.stack([xx.ravel(), yy.ravel(), (z + noise).ravel()], axis=1)


@pytest.fixture(scope="module")
def scans_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("scans")
    pts = _terrain()
    head = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\nDATA ascii\n"
    )
    rows = "\n".join(f"{x:.3f}        {y:.3f}        {z:.3f}" for x, y, z in pts)  # pcldata style
    (d / "tiny_terrain.pcd").write_text(head + rows + "\n")
    (d / "broken.pcd").write_text(head.replace(f"POINTS {len(pts)}", "POINTS 5") + "1 2 3\n")
    return d


@pytest.fixture(scope="module")
def run(scans_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    cfg = ScanSuiteConfig(
        scans_dir=scans_dir, out=out, resolution=32, threads=2, timeout_s=120, command="test"
    )
    return out, run_scan_suite(cfg, log=lambda s: None)


def test_every_scan_and_method_is_a_row(run):
    out, data = run
    assert [r["scan"] for r in data["scans"]] == ["broken.pcd", "tiny_terrain.pcd"]
    broken, tiny = data["scans"]
    # an unreadable scan fails every method with the reader's reason: reported, not dropped
    assert {m: x["status"] for m, x in broken["runs"].items()} == dict.fromkeys(
        ("ours", "poisson", "bpa"), "failed"
    )
    assert "WIDTH x HEIGHT" in broken["runs"]["ours"]["reason"]
    assert tiny["points"] == 36 * 36 and not tiny["subsampled"]
    assert tiny["spacing"] == pytest.approx(0.5, rel=0.05)
    for m, x in tiny["runs"].items():
        assert x["status"] == "ok", (m, x["reason"])
        assert x["faces"] > 100 and x["seconds"] > 0
        assert 0 <= x["precision@2"] <= x["precision@4"] <= 1
    # ball pivoting on a clean height field at 1.5-6 x spacing covers it
    assert tiny["runs"]["bpa"]["coverage@2"] > 0.95
    assert tiny["runs"]["ours"]["coverage@4"] > 0.5
    for name in ("scans.md", "scans.json", "previews/tiny_terrain.png"):
        assert (out / name).is_file(), name
    md = (out / "scans.md").read_text()
    assert "| tiny_terrain.pcd | 1296 |" in md and "failed: read:" in md
    assert json.loads((out / "scans.json").read_text())["meta"]["suite"] == "scans"


def test_readme_gets_only_its_scans_block(run, scans_dir):
    out, _ = run
    readme = out / "README.md"
    readme.write_text(f"intro\n\n{SCANS_BEGIN}\nold\n{SCANS_END}\n\nafter\n")
    args = ["eval", "--suite", "scans", "--scans", str(scans_dir), "--out", str(out)]
    assert main([*args, "--report-only", "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert text.startswith("intro\n\n" + SCANS_BEGIN) and text.endswith(SCANS_END + "\n\nafter\n")
    assert "old" not in text and "| tiny_terrain.pcd |" in text


def test_a_method_past_its_limit_is_a_timeout_row(tmp_path):
    cfg = ScanSuiteConfig(scans_dir=tmp_path, out=tmp_path, timeout_s=0.01)
    got = run_scan_method("bpa", _terrain(seed=1), cfg)
    assert got["status"] == "timeout" and "did not finish" in got["reason"]


def test_scan_filter_and_subsample(scans_dir, tmp_path):
    assert [p.name for p in find_scans(scans_dir, ["tiny_terrain"])] == ["tiny_terrain.pcd"]
    assert len(find_scans(scans_dir, ["*.pcd"])) == 2
    with pytest.raises(ValueError, match="no_such"):
        find_scans(scans_dir, ["no_such"])
    cfg = ScanSuiteConfig(
        scans_dir=scans_dir, out=tmp_path, names=["tiny_terrain"], methods=["bpa"], max_points=500
    )
    row = run_scan_suite(cfg, log=lambda s: None)["scans"][0]
    assert row["points"] == 500 and row["points_file"] == 1296 and row["subsampled"]
    assert "500 of 1296 ‡" in (tmp_path / "scans.md").read_text()


def test_merge_fills_in_the_methods_an_earlier_run_had(run, scans_dir, tmp_path):
    """--merge PATH@poisson,bpa on a run of ours alone: the peers' rows of the
    earlier run join each scan this run has; ours stays this run's."""
    out, data = run
    earlier = json.loads((out / "scans.json").read_text())
    for r in earlier["scans"]:
        for x in r["runs"].values():
            x["marker"] = "earlier"  # marks what came from the earlier run
    old = tmp_path / "old.json"
    old.write_text(json.dumps(earlier))
    only_ours = {
        "meta": {**data["meta"], "methods": ["ours"]},
        "scans": [{**r, "runs": {"ours": r["runs"]["ours"]}} for r in data["scans"]],
    }
    new = tmp_path / "new"
    new.mkdir()
    (new / "scans.json").write_text(json.dumps(only_ours))
    args = ["eval", "--suite", "scans", "--scans", str(scans_dir), "--out", str(new)]
    assert main([*args, "--report-only", "--merge", f"{old}@poisson,bpa"]) == 0
    merged = json.loads((new / "scans.json").read_text())
    for r in merged["scans"]:
        assert set(r["runs"]) == {"ours", "poisson", "bpa"}
        assert "marker" not in r["runs"]["ours"]
        assert r["runs"]["bpa"]["marker"] == r["runs"]["poisson"]["marker"] == "earlier"
    md = (new / "scans.md").read_text()
    assert "Merged with" in md and "| bpa |" in md
