"""Accuracy and speed of the local-patch UDF network against geometric estimators.

Prints three tables:

1. per synthetic family (held-out seeds, never trained on): MAE in units of r of
   the network, of the distance to a least-squares plane and to a least-squares
   quadric fitted to the same patches;
2. inference throughput (queries/s, GFLOP/s, share of the fp32/bf16 matmul floor
   measured in the same run) for one ``predict`` call of the pipeline's chunk size
   (32768 queries) per variant (the plain module forward before this work, with
   bf16 autocast, int8 dynamic quantisation and torch.compile; the fused path in
   fp32 and bf16), interleaved, at 1 and 2 threads; then each variant's MAE
   against the fp32 reference and against the GT on held-out synthetic patches;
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


def matmul_floor(threads: int, n: int = 2048, reps: int = 5) -> dict[str, float]:
    """GFLOP/s of a plain (n, n) @ (n, n) matmul in fp32 and bf16: the box's floor."""
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    out = {}
    for name, dt in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        a, b = torch.randn(n, n).to(dt), torch.randn(n, n).to(dt)
        a @ b
        best = min(_timed(lambda a=a, b=b: a @ b) for _ in range(reps))
        out[name] = 2 * n**3 / best / 1e9
    torch.set_num_threads(old)
    return out


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _quantised(weights):
    """The plain module path with int8 dynamic quantisation of its Linear layers
    (att_k is used as a weight matrix, not called, so it stays fp32)."""
    from torch import nn
    from torch.ao.quantization import default_dynamic_qconfig, quantize_dynamic

    pred = load_predictor(weights, device="cpu", fused=False, precision="fp32")
    spec = {
        name: default_dynamic_qconfig
        for name, mod in pred.model.named_modules()
        if isinstance(mod, nn.Linear) and name != "att_k"
    }
    pred.model = quantize_dynamic(pred.model, spec, dtype=torch.qint8)
    return pred


def _compiled(weights, chunk: int = 512):
    """The plain module path under torch.compile (inductor), fixed chunk shapes."""
    pred = load_predictor(weights, device="cpu", fused=False, precision="fp32", chunk=chunk)
    pred.model.forward = torch.compile(pred.model.forward, dynamic=False)
    return pred


#: name -> (constructor(weights), floor it is measured against)
VARIANTS = {
    "reference fp32 (before)": (
        lambda w: load_predictor(w, device="cpu", fused=False, precision="fp32"),
        "fp32",
    ),
    "reference bf16 autocast (before)": (
        lambda w: load_predictor(w, device="cpu", fused=False, precision="bf16"),
        "bf16",
    ),
    "int8 dynamic (reference path)": (_quantised, "fp32"),
    "torch.compile (reference path)": (_compiled, "fp32"),
    "fused fp32": (lambda w: load_predictor(w, device="cpu", precision="fp32"), "fp32"),
    "fused bf16": (lambda w: load_predictor(w, device="cpu", precision="bf16"), "bf16"),
}


def variant_accuracy(preds: dict, n: int, seed: int) -> list[dict]:
    """MAE of each variant against the fp32 reference forward and against the GT, on
    held-out synthetic patches of every family (units of r), beside the mean UDF."""
    sets = []
    for fam in FAMILIES:
        f, cfg = heldout_config(fam)
        d = generate(n, seed=seed + 1, config=cfg, family=f or None)
        sets.append((d, cfg.r))
    ref_name = next(iter(preds))
    ref = [preds[ref_name].predict(d.queries, d.patches) for d, _ in sets]
    mean_udf = np.mean([np.abs(u).mean() / r for u, (_, r) in zip(ref, sets, strict=True)])
    rows = []
    for name, pred in preds.items():
        u = [pred.predict(d.queries, d.patches) for d, _ in sets]
        vs_ref = np.mean(
            [np.abs(a - b).mean() / r for a, b, (_, r) in zip(u, ref, sets, strict=True)]
        )
        vs_gt = np.mean([np.abs(a - d.udf).mean() / r for a, (d, r) in zip(u, sets, strict=True)])
        rows.append(
            {
                "variant": name,
                "MAE vs fp32 ref": vs_ref,
                "% of mean UDF": 100 * vs_ref / mean_udf,
                "MAE vs GT (net error)": vs_gt,
                "mean UDF": mean_udf,
            }
        )
    return rows


def throughput_table(
    weights, threads: list[int], *, m: int = 32768, repeats: int = 3, variants=None
) -> tuple[list[dict], dict]:
    """queries/s and GFLOP/s of one ``predict`` of ``m`` queries (the pipeline's chunk)
    per variant, the variants interleaved ``repeats`` times at each thread count,
    beside the matmul floor measured in the same run."""
    d = generate(2048, seed=77)
    reps = -(-m // len(d))
    q = np.tile(d.queries, (reps, 1))[:m]
    p = np.tile(d.patches, (reps, 1, 1))[:m]
    rows = []
    old = torch.get_num_threads()
    names = [v for v in VARIANTS if variants is None or v in variants]
    preds, setup = {}, {}
    for name in names:
        t0 = time.perf_counter()
        try:
            pr = VARIANTS[name][0](weights)
            pr.predict(q[:1024], p[:1024])  # warm-up (compiles)
        except Exception as e:  # noqa: BLE001 - a variant that does not run is reported
            print(f"{name}: unavailable ({type(e).__name__}: {e})")
            continue
        preds[name], setup[name] = pr, time.perf_counter() - t0
    flops = next(iter(preds.values())).info["flops_per_query"]
    for t in threads:
        torch.set_num_threads(t)
        floor = matmul_floor(t)
        times: dict[str, list[float]] = {n: [] for n in preds}
        for pr in preds.values():  # warm at this thread count
            pr.predict(q[:2048], p[:2048])
        for _ in range(repeats):
            for name, pr in preds.items():
                times[name].append(_timed(lambda pr=pr: pr.predict(q, p)))
        base = np.median(times[names[0]])
        for name in preds:
            med = float(np.median(times[name]))
            qps = m / med
            fl = VARIANTS[name][1]
            rows.append(
                {
                    "threads": t,
                    "variant": name,
                    "chunk": preds[name].chunk or preds[name]._auto_chunk(),
                    "queries_per_s": qps,
                    "best_q_per_s": m / min(times[name]),
                    "GFLOP/s": qps * flops / 1e9,
                    "floor": f"{fl} {floor[fl]:.0f}",
                    "% of floor": 100 * qps * flops / 1e9 / floor[fl],
                    "speed-up": base / med,
                    "setup_s": setup[name],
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
        dt = time.perf_counter() - t0
        rows.append(
            {
                "threads": torch.cuda.get_device_name(),
                "variant": f"fused {pred.precision}",
                "chunk": pred.chunk or pred._auto_chunk(),
                "queries_per_s": m / dt,
                "GFLOP/s": m / dt * flops / 1e9,
            }
        )
    return rows, preds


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
    ap.add_argument("--m", type=int, default=32768, help="queries per predict() call")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--variants", default="", help="comma list of throughput variants (default: all)"
    )
    ap.add_argument("--meshes", default=",".join(DEFAULT_MESHES), help="comma list or 'all'")
    ap.add_argument("--mesh-queries", type=int, default=1500)
    ap.add_argument("--r", type=float, default=0.018)
    ap.add_argument(
        "--skip", default="", help="comma list of tables to skip: synthetic,speed,meshes"
    )
    args = ap.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    torch.set_num_threads(1)
    pred = load_predictor(args.weights, device="cpu", precision="fp32")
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
        rows, preds = throughput_table(
            args.weights,
            [int(t) for t in args.threads.split(",")],
            m=args.m,
            repeats=args.repeats,
            variants=args.variants.split(",") if args.variants else None,
        )
        _print(
            rows,
            f"Inference throughput, one predict() of {args.m} queries (the pipeline's chunk; "
            f"median of {args.repeats} interleaved runs; {info['flops_per_query'] / 1e6:.2f} "
            "MFLOP/query; floor = plain 2048^3 matmul GFLOP/s in the same run)",
        )
        _print(
            variant_accuracy(preds, args.n // 2, args.seed),
            f"Accuracy of each variant, held-out synthetic patches ({args.n // 2} per family), "
            "units of r",
        )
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
