"""Mesh files: PLY keeps float64 (UTM), OBJ and GLB load back, bad suffix refused."""

import numpy as np
import pytest
import trimesh

from pipeline.meshio import save_mesh

V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) + [
    512_345.123456,
    5_403_210.654321,
    250.0,
]
F = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])


@pytest.mark.parametrize("suffix,atol", [(".ply", 1e-9), (".obj", 1e-3), (".glb", 1.0)])
def test_round_trip(tmp_path, suffix, atol):
    path = tmp_path / f"m{suffix}"
    save_mesh(V, F, path)
    m = trimesh.load(path, force="mesh", process=False)
    assert len(m.faces) == 4
    np.testing.assert_allclose(np.sort(m.vertices, axis=0), np.sort(V, axis=0), atol=atol)
    assert not list(tmp_path.glob(".*part"))


def test_bad_suffix_and_indices(tmp_path):
    with pytest.raises(ValueError, match="unknown mesh format"):
        save_mesh(V, F, tmp_path / "m.stl")
    with pytest.raises(ValueError, match="out of range"):
        save_mesh(V, F + 4, tmp_path / "m.ply")
    assert not list(tmp_path.iterdir())
