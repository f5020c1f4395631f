"""Quality figures on shapes with known answers."""

from __future__ import annotations

import numpy as np
import trimesh

from worker.quality import gt_scores, input_distance, mesh_stats


def test_mesh_stats_of_a_cube():
    cube = trimesh.creation.box((2, 2, 2))
    s = mesh_stats(np.asarray(cube.vertices), np.asarray(cube.faces))
    assert s["faces"] == 12 and s["vertices"] == 8
    assert abs(s["area"] - 24.0) < 1e-9 and s["watertight"] and s["euler_number"] == 2
    assert s["bounds"] == [[-1, -1, -1], [1, 1, 1]]
    assert mesh_stats(np.zeros((0, 3)), np.zeros((0, 3), int))["faces"] == 0


def test_input_distance_known_offset():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(5000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    on = input_distance(d * 1.0, v, f, max_points=2000)
    off = input_distance(d * 1.1, v, f, max_points=2000)
    assert on["n"] == 2000  # subsampled
    assert on["mean"] < 0.01  # chord error of the icosphere only
    assert abs(off["mean"] - 0.1) < 0.01 and off["max"] < 0.11


def test_gt_scores_in_the_gt_frame(tmp_path):
    """A reconstruction equal to the GT scores at the floor even in a far, scaled frame."""
    gt = trimesh.creation.icosphere(subdivisions=3, radius=50.0)
    gt.apply_translation([1000.0, -2000.0, 30.0])
    path = tmp_path / "gt.ply"
    gt.export(path)
    same = gt_scores(np.asarray(gt.vertices), np.asarray(gt.faces), str(path), n_samples=20000)
    # 20k samples: the sampling floor is CD ~0.6, F1@0.01 ~0.86 (EVAL.md floor, fewer samples)
    assert not same["failed"] and same["cd"] < 1.0 and same["f1_0.01"] > 0.8 and same["nc"] > 0.99
    shifted = np.asarray(gt.vertices) + [5.0, 0, 0]  # 5 % of the extent
    worse = gt_scores(shifted, np.asarray(gt.faces), str(path), n_samples=20000)
    assert worse["cd"] > 3 * same["cd"] and worse["f1_0.01"] < 0.5
    empty = gt_scores(np.zeros((0, 3)), np.zeros((0, 3), int), str(path), n_samples=1000)
    assert empty["failed"]
