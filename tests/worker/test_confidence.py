"""Per-vertex confidence: distances known by construction, written into PLY and GLB,
summarised in the report and the record of a real job (in-process runner)."""

from __future__ import annotations

import io
import json

import numpy as np
import trimesh

from pipeline.meshio import DISTANCE_COLORMAP, save_mesh, value_colors
from tests.worker.test_runner import _job, _run, env  # noqa: F401  (fixture)
from worker.confidence import preview_points, summarise, vertex_distances


def _ply_vertices(data: bytes) -> np.ndarray:
    head, body = data.split(b"end_header\n", 1)
    n = int(head.split(b"element vertex ")[1].split(b"\n")[0])
    assert b"property float distance" in head
    return np.frombuffer(body[: n * 28], dtype=[("xyz", "<f8", (3,)), ("d", "<f4")])


def test_vertex_distances_known_answer(tmp_path):
    # points on the plane z = 0, vertices at heights 0, 0.5, 2 above grid points
    g = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0), [0.0]), -1).reshape(-1, 3)
    v = np.array([[1.0, 1.0, 0.0], [2.0, 3.0, 0.5], [4.0, 4.0, 2.0]])
    d = vertex_distances(g + 1e6, v + 1e6)  # large coordinates, same frame
    assert np.allclose(d, [0.0, 0.5, 2.0])
    s = summarise(d)
    assert s["p50"] == 0.5 and s["max"] == 2.0 and s["p95"] <= 2.0 and s["n"] == 3
    assert summarise(np.empty(0)) == {"n": 0}

    f = np.array([[0, 1, 2]])
    save_mesh(v, f, tmp_path / "m.ply", vertex_values=d)
    rec = _ply_vertices((tmp_path / "m.ply").read_bytes())
    assert np.allclose(rec["xyz"], v) and np.allclose(rec["d"], d)
    mesh = trimesh.load(tmp_path / "m.ply", process=False)  # still a valid PLY for others
    assert len(mesh.faces) == 1

    save_mesh(v, f, tmp_path / "m.glb", vertex_values=d)
    glb = trimesh.load(tmp_path / "m.glb", force="mesh", process=False)
    colours = np.asarray(glb.visual.vertex_colors)[:, :3]
    assert colours[0].tolist() == list(DISTANCE_COLORMAP[0][1])  # on the points: near colour
    assert colours[2].tolist() == list(DISTANCE_COLORMAP[-1][1])  # above p95: far colour
    assert value_colors(np.zeros(4))[:, :3].tolist() == [list(DISTANCE_COLORMAP[0][1])] * 4

    p = preview_points(g, tmp_path / "p.ply", n=10)
    cloud = trimesh.load(p)
    assert len(cloud.vertices) == 10


def test_job_outputs_carry_vertex_distance(env):  # noqa: F811
    _, store, _ = env
    rec = _job(store, "laspy_simple.las")
    rec.formats = ["ply", "glb"]
    store.save(rec)
    assert _run(env, rec) == "succeeded"
    done = store.get("alpha", rec.id)
    vd = done.metrics["vertex_distance"]
    assert 0 <= vd["p50"] <= vd["p95"] <= vd["max"] and vd["n"] == done.counts["vertices"]
    assert done.metrics["self_check"]["coverage"] > 0
    rec_v = _ply_vertices(store.storage.get_bytes(rec.prefix + "mesh.ply"))
    assert len(rec_v) == vd["n"] and np.isclose(rec_v["d"].max(), vd["max"], rtol=1e-6)
    glb = trimesh.load(
        io.BytesIO(store.storage.get_bytes(rec.prefix + "mesh.glb")), file_type="glb", force="mesh"
    )
    assert len(np.unique(np.asarray(glb.visual.vertex_colors)[:, :3], axis=0)) > 3
    assert "preview/points.ply" in {a.name for a in done.artifacts}
    report = json.loads(store.storage.get_bytes(rec.prefix + "report.json"))
    assert report["quality"]["vertex_distance"]["p95"] == vd["p95"]
