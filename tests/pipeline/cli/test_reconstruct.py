"""``geola reconstruct``: mesh + JSON report, one-line errors with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from pipeline.cli import main
from tests.paths import EXAMPLE, REPO, SCANS
from tests.pipeline.test_reconstruct import sphere


def test_writes_mesh_and_report(standins, tmp_path, capsys):
    gt, pts = sphere(5000)
    np.save(tmp_path / "s.npy", pts)
    gt.export(tmp_path / "gt.ply")
    out = tmp_path / "out" / "s.obj"
    code = main(
        [
            "reconstruct",
            str(tmp_path / "s.npy"),
            "-o",
            str(out),
            "--resolution",
            "48",
            "--gt",
            str(tmp_path / "gt.ply"),
            "--quiet",
        ]
    )
    assert code == 0
    mesh = trimesh.load(out, force="mesh")
    assert len(mesh.faces) > 100
    rep = json.loads((tmp_path / "out" / "s.json").read_text())
    assert set(rep["timings"]) == {"read", "patch", "udf", "extract", "total"}
    assert rep["counts"]["points_read"] == 5000
    assert rep["options"]["resolution"] == 48 and rep["options"]["mode"] == "adaptive"
    assert rep["metrics"]["cd"] < 5 and not rep["metrics"]["failed"]
    assert "UDF evaluations" in capsys.readouterr().err


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "pipeline", "reconstruct", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )


def test_bad_files_give_one_line_and_exit_2(tmp_path):
    np.savetxt(tmp_path / "fake.laz", np.zeros((10, 3)))
    (tmp_path / "empty.ply").write_bytes(b"")
    for name in ("fake.laz", "empty.ply", "missing.xyz"):
        sub = _cli(str(tmp_path / name), "-o", str(tmp_path / "o.ply"), "--quiet")
        assert sub.returncode == 2, sub.stderr
        lines = [ln for ln in sub.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and name in lines[0] and "Traceback" not in sub.stderr
    assert not (tmp_path / "o.ply").exists() and not (tmp_path / "o.json").exists()


def test_unreadable_gt_fails_before_the_work(tmp_path):
    (tmp_path / "gt.obj").write_text("not a mesh\n")
    sub = _cli(str(EXAMPLE), "-o", str(tmp_path / "o.ply"), "--gt", str(tmp_path / "gt.obj"))
    assert sub.returncode == 2 and "gt.obj" in sub.stderr
    assert not (tmp_path / "o.ply").exists()


def test_bad_options_exit_2(tmp_path):
    sub = _cli(str(EXAMPLE), "-o", str(tmp_path / "o.stl"))
    assert sub.returncode == 2 and "o.stl" in sub.stderr
    sub = _cli(str(EXAMPLE), "-o", str(tmp_path / "o.ply"), "--resolution", "63")
    assert sub.returncode == 2 and "even" in sub.stderr


@pytest.mark.slow
@pytest.mark.parametrize("path", sorted(SCANS.iterdir()) + [EXAMPLE], ids=lambda p: p.name)
def test_every_shared_scan_completes(tmp_path, path):
    """The real network and extractor, at a low resolution to keep CI fast."""
    out = tmp_path / "m.ply"
    code = main(
        [
            "reconstruct",
            str(path),
            "-o",
            str(out),
            "--resolution",
            "48",
            "--device",
            "cpu",
            "--quiet",
        ]
    )
    # 3: a mesh was written but its self-check failed (at 48 a few scans' cuts cannot
    # separate the layers): said so, never reported as a plain success
    assert code in (0, 3)
    rep = json.loads(out.with_suffix(".json").read_text())
    assert rep["counts"]["faces"] > 0 and out.stat().st_size > 0
    assert (rep["self_check"]["status"] == "ok") == (code == 0)
    assert code == 0 or rep["self_check"]["reasons"]


def test_fill_option_reaches_the_report(standins, tmp_path):
    _, pts = sphere(3000)
    np.save(tmp_path / "s.npy", pts)
    out = tmp_path / "s.ply"
    args = ["reconstruct", str(tmp_path / "s.npy"), "-o", str(out), "--resolution", "32"]
    assert main([*args, "--fill", "paper", "--quiet"]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["options"]["fill"] == "paper"
    assert main([*args, "--fill", "kink", "--quiet"]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["options"]["fill"] == "kink"
