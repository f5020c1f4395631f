"""Per-step times and accuracy of DCUDF extraction at 128^3 and 256^3.

Exact UDF grids of a GT mesh (default: libigl_truck, normalised to the unit
cube as in EVAL.md, grid over [-0.52, 0.52]^3 as in LoSF) are computed once in
a narrow band (about 5 cells) with Open3D's exact point-to-triangle distance,
the rest set to the far value 10, and cached under .cache/extract/.

    .venv/bin/python benchmarks/bench_extract.py                # 128 and 256, truck
    .venv/bin/python benchmarks/bench_extract.py --sizes 128 --mesh fandisk.obj
    .venv/bin/python benchmarks/bench_extract.py --threads 2 --device auto
    .venv/bin/python benchmarks/bench_extract.py --analytic     # the tests' shapes

Wall times on a shared machine are noisy; "total CPU s" (process time) is the
check: with one thread and an idle core it is the wall time to expect.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.extract import ShrinkSchedule, extract_mesh  # noqa: E402
from pipeline.extract.topology import (  # noqa: E402
    boundary_edge_count,
    face_components,
    non_manifold_edge_count,
)

CACHE = REPO / ".cache" / "extract"
MESHES = Path("/work/shared/data/meshes")
HALF = 0.52
FAR = 10.0
BAND = 5  # cells


def load_normalised(path: Path):
    """GT mesh, bounding-box centre at 0, largest extent 1 (EVAL.md steps 1-2)."""
    import trimesh

    mesh = trimesh.load(path, force="mesh", process=True)
    mesh.merge_vertices()
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    mesh.apply_scale(1.0 / (hi - lo).max())
    return mesh


def exact_udf_grid(mesh, n: int) -> np.ndarray:
    """Exact UDF on the n^3 grid over [-HALF, HALF]^3 within BAND cells, FAR elsewhere."""
    import open3d as o3d
    from scipy import ndimage

    h = 2 * HALF / (n - 1)
    pts, _ = __import__("trimesh").sample.sample_surface_even(
        mesh, int(mesh.area / h**2 * 4), seed=0
    )
    near = np.zeros((n, n, n), dtype=bool)
    idx = np.clip(np.rint((pts + HALF) / h).astype(int), 0, n - 1)
    near[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    near = ndimage.binary_dilation(near, iterations=BAND)
    sites = np.argwhere(near)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)),
        o3d.core.Tensor(mesh.faces.astype(np.uint32)),
    )
    q = (-HALF + sites * h).astype(np.float32)
    d = scene.compute_distance(o3d.core.Tensor(q)).numpy()
    grid = np.full((n, n, n), FAR, dtype=np.float32)
    grid[sites[:, 0], sites[:, 1], sites[:, 2]] = d
    return grid


def cached_grid(mesh_name: str, n: int):
    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"{Path(mesh_name).stem}_{n}.npy"
    mesh = load_normalised(MESHES / mesh_name)
    if not path.exists():
        t = time.perf_counter()
        np.save(path, exact_udf_grid(mesh, n))
        print(f"# cached {path.name} in {time.perf_counter() - t:.1f} s")
    return np.load(path), mesh


def analytic_table() -> None:
    """Accuracy and topology on the analytic grids of the tests (docs/extract.md table)."""
    import trimesh

    from pipeline.extract.topology import euler_characteristic
    from tests.pipeline.extract import shapes as S
    from tests.pipeline.extract.test_dcudf import _folds

    print(
        "| shape | n | faces | out->true mean (h) | true->out mean (h) | true->out max (h) "
        "| comps | chi | boundary edges | folded pairs | time s |"
    )
    print("|" + "|".join(["---"] * 11) + "|")
    cases = [(S.sphere(), 64), (S.hemisphere(), 64), (S.sheet(), 64)]
    cases += [(S.two_sheets(4 / 63), 64), (S.cube(), 64), (S.cylinder(), 64), (S.sphere(0.4), 128)]
    for sh, n in cases:
        h = 1 / (n - 1)
        t = time.perf_counter()
        r = extract_mesh(S.grid(sh, n), S.BOUNDS, device="cpu")
        dt = time.perf_counter() - t
        m = trimesh.Trimesh(r.vertices, r.faces, process=False)
        op, _ = trimesh.sample.sample_surface(m, 20000, seed=1)
        do = sh.distance(op) / h
        _, di, _ = trimesh.proximity.closest_point(m, sh.sample(2000, np.random.default_rng(0)))
        di = di / h
        print(
            f"| {sh.name} | {n} | {len(r.faces)} | {do.mean():.4f} | {di.mean():.3f} | "
            f"{di.max():.2f} | {face_components(r.faces).max() + 1} | "
            f"{euler_characteristic(r.faces)} | {boundary_edge_count(r.faces)} | "
            f"{len(_folds(r.vertices, r.faces))} | {dt:.2f} |"
        )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--mesh", default="libigl_truck.obj")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="auto")
    ap.add_argument(
        "--iterations", type=int, default=None, help="override ShrinkSchedule.iterations"
    )
    ap.add_argument("--analytic", action="store_true", help="the analytic-grid table instead")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.analytic:
        analytic_table()
        return
    bounds = np.array([[-HALF] * 3, [HALF] * 3])
    import open3d as o3d

    rows = []
    for n in args.sizes:
        grid, mesh = cached_grid(args.mesh, n)
        h = 2 * HALF / (n - 1)
        kw = {}
        if args.iterations is not None:
            kw["schedule"] = ShrinkSchedule(iterations=args.iterations)
        t, c = time.perf_counter(), time.process_time()
        res = extract_mesh(grid, bounds, device=args.device, **kw)
        total, cpu = time.perf_counter() - t, time.process_time() - c
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(mesh.vertices.astype(np.float32)),
            o3d.core.Tensor(mesh.faces.astype(np.uint32)),
        )
        d = scene.compute_distance(o3d.core.Tensor(res.vertices.astype(np.float32))).numpy() / h
        # coverage: GT samples -> output mesh (lost surface shows here)
        import trimesh

        gt_pts, _ = trimesh.sample.sample_surface(mesh, 100_000, seed=1)
        out_scene = o3d.t.geometry.RaycastingScene()
        out_scene.add_triangles(
            o3d.core.Tensor(res.vertices.astype(np.float32)),
            o3d.core.Tensor(res.faces.astype(np.uint32)),
        )
        dg = out_scene.compute_distance(o3d.core.Tensor(gt_pts.astype(np.float32))).numpy() / h
        comps = int(face_components(res.faces).max() + 1) if len(res.faces) else 0
        rows.append(
            (
                n,
                res.info["device"],
                res.info["cover_vertices"],
                len(res.faces),
                *(res.timings[k] for k in ("cover", "optimise", "cut", "cleanup")),
                total,
                cpu,
                float(d.mean()),
                float(np.percentile(d, 95)),
                float(dg.mean()),
                float((dg > 1.0).mean()),
                comps,
                non_manifold_edge_count(res.faces),
                boundary_edge_count(res.faces),
                res.info["cpu_seconds"],
            )
        )
    print(f"# mesh {args.mesh}, torch threads {args.threads}, distances in grid spacings h")
    head = "| n | device | cover V | out F | cover s | optimise s | cut s | cleanup s | total s | total CPU s | out->GT mean d/h | out->GT p95 d/h | GT->out mean d/h | GT >1h from out | comps | non-manifold e | boundary e |"
    print(head)
    print(
        "|" + "---|" * head.count("|")[:-1]
        if False
        else "|" + "|".join(["---"] * (head.count("|") - 1)) + "|"
    )
    for r in rows:
        print(
            f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]:.2f} | {r[5]:.2f} | {r[6]:.2f} | {r[7]:.2f} | "
            f"{r[8]:.2f} | {r[9]:.2f} | {r[10]:.4f} | {r[11]:.3f} | {r[12]:.3f} | {r[13]:.2%} | "
            f"{r[14]} | {r[15]} | {r[16]} |"
        )
    for r in rows:
        cpu = ", ".join(f"{k} {v:.2f}" for k, v in r[17].items())
        print(f"# n={r[0]}: process CPU seconds per step: {cpu}")


if __name__ == "__main__":
    main()
