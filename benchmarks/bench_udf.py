"""Accuracy and speed of the local-patch UDF network against geometric estimators.

Prints three tables:

1. per synthetic family (held-out seeds, never trained on): MAE in units of r of
   the network, of the distance to a least-squares plane and to a least-squares
   quadric fitted to the same patches;
2. inference throughput (queries/s) for one ``predict`` call of the pipeline's
   chunk size (32768 queries) at several internal chunk sizes and thread counts;
3. MAE on real patches cut from the GT meshes in ``shared/data/meshes``:
   each mesh normalised to the unit cube (EVAL.md), 50k area-uniform samples
   (seed 0), queries uniform in the r-ball around other surface samples,
   r = 0.018 (LoSF's radius for unit-cube shapes), patches = the points within r
   resampled to K (random subset; centroid padding for half, duplicates for
   the other half), GT = exact point-to-mesh distance (trimesh).

Run: ``.venv/bin/python benchmarks/bench_udf.py [--weights W] [--n 2000] [--meshes all]``
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from pipeline.udf import K, load_predictor
from pipeline.udf.baseline import plane_udf, quadric_udf
from pipeline.udf.synthetic import generate, heldout_config, resample_patch

SHARED_MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "meshes"
DEFAULT_MESHES = [
    "fandisk.obj",
    "abc_00009484.obj",
    "oded_cube_no_bottom.obj",
    "codimipc_tableCloth.obj",
    "snug_tshirt.obj",
    "stanford-bunny.obj",
    "libigl_fertility.off",
    "trimesh_plate_holes.stl",
]
FAMILIES = ("smooth", "sharp", "boundary", "two_sheet", "noisy")


def synthetic_table(pred, n: int, seed: int, pred_bf16=None) -> list[dict]:
    rows = []
    for fam in FAMILIES:
        f, cfg = heldout_config(fam)
        d = generate(n, seed=seed, config=cfg, family=f or None)
        r = cfg.r
        net = pred.predict(d.queries, d.patches)
        rows.append(
            {
                "family": fam,
                "n": len(d),
                "net": np.abs(net - d.udf).mean() / r,
                "plane": np.abs(plane_udf(d.queries, d.patches) - d.udf).mean() / r,
                "quadric": np.abs(quadric_udf(d.queries, d.patches) - d.udf).mean() / r,
            }
        )
        if pred_bf16 is not None:
            rows[-1]["net_bf16"] = (
                np.abs(pred_bf16.predict(d.queries, d.patches) - d.udf).mean() / r
            )
    return rows


def throughput_table(weights, threads: list[int], chunks: list[int], m: int = 32768) -> list[dict]:
    d = generate(2048, seed=77)
    reps = -(-m // len(d))
    q = np.tile(d.queries, (reps, 1))[:m]
    p = np.tile(d.patches, (reps, 1, 1))[:m]
    rows = []
    old = torch.get_num_threads()
    for t in threads:
        torch.set_num_threads(t)
        for c in chunks:
            pred = load_predictor(weights, device="cpu", chunk=c)
            pred.predict(q[:c], p[:c])  # warm-up
            t0 = time.perf_counter()
            pred.predict(q, p)
            dt = time.perf_counter() - t0
            rows.append({"threads": t, "chunk": c, "precision": "fp32", "queries_per_s": m / dt})
        pred = load_predictor(weights, device="cpu", precision="bf16")
        pred.predict(q[:512], p[:512])
        t0 = time.perf_counter()
        pred.predict(q, p)
        rows.append(
            {
                "threads": t,
                "chunk": pred.chunk or "auto",
                "precision": "bf16",
                "queries_per_s": m / (time.perf_counter() - t0),
            }
        )
    torch.set_num_threads(old)
    if torch.cuda.is_available():
        pred = load_predictor(weights, device="cuda")
        pred.predict(q, p)
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        pred.predict(q, p)
        torch.cuda.synchronize()
        rows.append(
            {
                "threads": torch.cuda.get_device_name(),
                "chunk": pred.chunk or "auto",
                "queries_per_s": m / (time.perf_counter() - t0),
            }
        )
    return rows


def mesh_patches(path: Path, *, r: float, n_queries: int, n_points: int = 50_000, seed: int = 0):
    """Queries, K-patches and exact UDFs on one normalised GT mesh."""
    from pipeline.metrics import load_gt, normalise_gt

    mesh, _ = normalise_gt(load_gt(path))
    pts, _ = trimesh.sample.sample_surface(mesh, n_points, seed=seed)
    rng = np.random.default_rng(seed + 1)
    centres, _ = trimesh.sample.sample_surface(mesh, n_queries, seed=seed + 2)
    u = rng.normal(size=(n_queries, 3))
    u *= (rng.random((n_queries, 1)) ** (1 / 3)) * r / np.linalg.norm(u, axis=1, keepdims=True)
    q = centres + u
    tree = cKDTree(pts)
    dist, idx = tree.query(q, k=4 * K, distance_upper_bound=r)
    valid = np.isfinite(dist)
    keep = valid.sum(1) >= 6  # the pipeline drops queries with <= 5 neighbours
    q, idx, valid = q[keep], idx[keep], valid[keep]
    cand = pts[np.where(valid, idx, 0)]
    centroid = rng.random(len(q)) < 0.5
    patches, count = resample_patch(cand, valid, rng, k=K, centroid_pad=centroid)
    _, gt, _ = trimesh.proximity.closest_point(mesh, q)
    return q.astype(np.float32), patches.astype(np.float32), gt, count


def mesh_table(pred, names: list[str], *, r: float, n_queries: int) -> list[dict]:
    rows = []
    for name in names:
        path = SHARED_MESHES / name
        t0 = time.perf_counter()
        q, p, gt, count = mesh_patches(path, r=r, n_queries=n_queries)
        net = pred.predict(q, p)
        rows.append(
            {
                "mesh": name,
                "n": len(q),
                "median_nbrs": float(np.median(count)),
                "net": np.abs(net - gt).mean() / r,
                "plane": np.abs(plane_udf(q, p) - gt).mean() / r,
                "quadric": np.abs(quadric_udf(q, p) - gt).mean() / r,
                "seconds": time.perf_counter() - t0,
            }
        )
    return rows


def _print(rows: list[dict], title: str) -> None:
    print(f"\n## {title}\n")
    keys = list(rows[0])
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for row in rows:
        vals = [float(v) if isinstance(v, np.floating) else v for v in row.values()]
        cells = [
            f"{v:.4f}"
            if isinstance(v, float) and v < 100
            else (f"{v:.0f}" if isinstance(v, float) else str(v))
            for v in vals
        ]
        print("| " + " | ".join(cells) + " |")
    if "net" in keys:
        metric = {"net", "net_bf16", "plane", "quadric"}
        cells = [
            f"{np.mean([float(r_[k]) for r_ in rows]):.4f}"
            if k in metric
            else ("mean" if i == 0 else "")
            for i, k in enumerate(keys)
        ]
        print("| " + " | ".join(cells) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None, help="weights file (default: the shipped one)")
    ap.add_argument("--n", type=int, default=2000, help="patches per synthetic family")
    ap.add_argument("--seed", type=int, default=20261214)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--chunks", default="256,512,2048,8192")
    ap.add_argument("--meshes", default=",".join(DEFAULT_MESHES), help="comma list or 'all'")
    ap.add_argument("--mesh-queries", type=int, default=1500)
    ap.add_argument("--r", type=float, default=0.018)
    ap.add_argument(
        "--skip", default="", help="comma list of tables to skip: synthetic,speed,meshes"
    )
    args = ap.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    torch.set_num_threads(1)
    pred = load_predictor(args.weights, device="cpu")
    info = pred.info
    print(
        f"model {info['name']}: {info['params']} params, {info['flops_per_query'] / 1e6:.2f} MFLOP/query, "
        f"weights {info['weights']} (sha256 {info['sha256'][:12]}), trained {info.get('trained')}"
    )
    if "synthetic" not in skip:
        bf16 = load_predictor(args.weights, device="cpu", precision="bf16")
        _print(
            synthetic_table(pred, args.n, args.seed, bf16),
            f"Synthetic held-out MAE (units of r), {args.n} per family",
        )
    if "speed" not in skip:
        rows = throughput_table(
            args.weights,
            [int(t) for t in args.threads.split(",")],
            [int(c) for c in args.chunks.split(",")],
        )
        _print(rows, "Inference throughput, one predict() of 32768 queries (CPU, fp32)")
    if "meshes" not in skip:
        names = (
            sorted(p.name for p in SHARED_MESHES.iterdir())
            if args.meshes == "all"
            else args.meshes.split(",")
        )
        _print(
            mesh_table(pred, names, r=args.r, n_queries=args.mesh_queries),
            f"Real patches from GT meshes (unit cube, 50k points, r = {args.r}), MAE in units of r",
        )


if __name__ == "__main__":
    main()
