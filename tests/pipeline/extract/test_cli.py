"""``geola extract``: writes a mesh by suffix; one-line errors and exit code 2 on bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from pipeline.cli import main
from tests.pipeline.extract import shapes as S

BOUNDS = ["-0.5", "-0.5", "-0.5", "0.5", "0.5", "0.5"]


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("udf") / "sphere.npy"
    np.save(path, S.grid(S.sphere(0.3), 32).astype(np.float32))
    return path


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_writes_mesh(grid: Path, tmp_path: Path, suffix: str, capsys) -> None:
    out = tmp_path / f"m{suffix}"
    assert main(["extract", str(grid), "--bounds", *BOUNDS, "-o", str(out), "--device", "cpu"]) == 0
    mesh = trimesh.load(out, process=False)
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert len(mesh.faces) > 500 and np.abs(r - 0.3).mean() < 0.05 / 31
    assert "faces" in capsys.readouterr().out


def test_no_cut_and_iso(grid: Path, tmp_path: Path) -> None:
    out = tmp_path / "m.ply"
    args = ["extract", str(grid), "--bounds", *BOUNDS, "-o", str(out), "--no-cut", "--iso", "1.5"]
    assert main(args) == 0
    # two coincident shells
    assert trimesh.load(out, process=False).body_count == 2


def _err(args: list[str], capsys) -> tuple[int, str]:
    code = main(["extract", *args])
    err = capsys.readouterr().err.strip()
    return code, err


def test_bad_inputs(grid: Path, tmp_path: Path, capsys) -> None:
    out = str(tmp_path / "m.ply")
    flat = tmp_path / "flat.npy"
    np.save(flat, np.zeros((8, 8, 4)))
    cases = {
        "no such file": [str(tmp_path / "missing.npy"), "--bounds", *BOUNDS, "-o", out],
        "(n, n, n)": [str(flat), "--bounds", *BOUNDS, "-o", out],
        "cube": [str(grid), "--bounds", "0", "0", "0", "1", "1", "2", "-o", out],
        "exceed": [str(grid), "--bounds", "1", "1", "1", "0", "0", "0", "-o", out],
        ".ply or .obj": [str(grid), "--bounds", *BOUNDS, "-o", str(tmp_path / "m.stl")],
        "iso": [str(grid), "--bounds", *BOUNDS, "-o", out, "--iso", "-1"],
    }
    for needle, args in cases.items():
        code, err = _err(args, capsys)
        assert code == 2, (needle, err)
        assert needle in err and len(err.splitlines()) == 1, err
    junk = tmp_path / "junk.npy"
    junk.write_text("not numpy")
    code, err = _err([str(junk), "--bounds", *BOUNDS, "-o", out], capsys)
    assert code == 2 and "not a readable .npy" in err


def test_empty_grid_exits_1(tmp_path: Path, capsys) -> None:
    far = tmp_path / "far.npy"
    np.save(far, np.full((16, 16, 16), 10.0))
    code, err = _err([str(far), "--bounds", *BOUNDS, "-o", str(tmp_path / "m.ply")], capsys)
    assert code == 1 and "nothing to extract" in err
