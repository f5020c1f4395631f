"""The GPU path against the CPU one: per-stage times, memory, throughput, and
whether the meshes agree (issue 15).

Each (shape, variant) cloud (EVAL.md sampling) is reconstructed twice at the
product's defaults, once with ``--reference`` (default ``cpu``) and once with
``--device`` (default ``cuda``), in one process; the table gives each run's
patch / UDF / extract / total seconds, network evaluations and queries/s, the
peak GPU memory torch allocated (CUDA runs), CD x100 and F1@0.005 against the
GT, and how far the two meshes lie from each other (mean and 99th percentile of
the distance from each mesh's samples to the other, in voxels of the run's
grid). "agree" holds when that mean is under ``AGREE_VOXELS`` and the CDs
differ by less than ``AGREE_CD`` (x100): the same field and extraction on other
hardware differ in float rounding (tf32/bf16 matmuls, atomics), not in shape.

    .venv/bin/python benchmarks/bench_gpu.py --out results/bench_gpu/<card>.json

Without a CUDA device ``--device cuda`` stops with a message (exit 2);
``--device cpu`` runs the same comparison on the CPU twice (a determinism
check, and what the tests run).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import bench_pipeline as BP  # noqa: E402

from pipeline import reconstruct as R  # noqa: E402
from pipeline.metrics import load_gt, normalise_gt, sample_input  # noqa: E402

#: Mean mesh-to-mesh distance (voxels) under which two devices' meshes agree.
AGREE_VOXELS = 0.25
#: CD x100 difference under which they agree.
AGREE_CD = 0.005

SHAPES = ["fandisk", "trimesh_chair_model", "spot"]


def _peak_memory(device: str) -> float | None:
    """Peak bytes torch allocated on ``device`` since the last reset (None off CUDA)."""
    import torch

    if not device.startswith("cuda") or not torch.cuda.is_available():
        return None
    return float(torch.cuda.max_memory_allocated())


def _reset_memory(device: str) -> None:
    import torch

    if device.startswith("cuda") and torch.cuda.is_available():
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()


def _run(path: Path, gt, device: str, flat: dict) -> tuple[dict, object]:
    """One reconstruction on ``device``: bench_pipeline's row plus peak memory,
    and the result (its mesh is compared)."""
    from pipeline.config import ReconstructConfig

    cfg = ReconstructConfig.from_flat(device=device, **flat)
    _reset_memory(device)
    t, c = time.perf_counter(), time.process_time()
    try:
        res = R.reconstruct(path, cfg)
    except R.ReconstructionError as exc:  # a failure is a result, never dropped
        return {"error": str(exc), "total": time.perf_counter() - t, "cd": math.inf}, None
    row = BP._row(res, time.perf_counter() - t, time.process_time() - c, gt, patch_only=False)
    row["peak_gpu_bytes"] = _peak_memory(device)
    row["voxel"] = (res.report.get("grid") or {}).get("voxel")
    return row, res


def mesh_gap(a, b, *, n: int = 20_000, seed: int = 0) -> tuple[float, float]:
    """Mean and 99th percentile of the distance from samples of each mesh to the
    other mesh's surface (exact point-triangle distances, both directions
    pooled), in the meshes' units: 0 for the same mesh."""
    import trimesh

    from pipeline.metrics import points_to_mesh

    d = []
    for x, y in ((a, b), (b, a)):
        m = trimesh.Trimesh(x.vertices, x.faces, process=False)
        p, _ = trimesh.sample.sample_surface(m, n, seed=seed)
        d.append(points_to_mesh(p, np.asarray(y.vertices), np.asarray(y.faces)))
    d = np.concatenate(d)
    return float(d.mean()), float(np.percentile(d, 99))


def _table(rows: list[dict], ref: str, dev: str) -> str:
    head = (
        "| shape | variant | device | n | patch s | udf s | extract s | total s | evals | q/s "
        "| peak GPU MiB | CD | F1 | gap mean vox | gap p99 vox | agree | total ratio |"
    )
    lines = [head, "|" + "---|" * 17]
    for r in rows:
        for which, name in ((ref, "ref"), (dev, "dev")):
            o = r[name]
            mem = o.get("peak_gpu_bytes")
            last = name == "dev"
            lines.append(
                f"| {r['shape']} | {r['variant']} | {which} | {o.get('resolution', '-')} "
                f"| {BP._f(o.get('patch'), '.2f')} | {BP._f(o.get('udf'), '.2f')} "
                f"| {BP._f(o.get('extract'), '.2f')} | {BP._f(o.get('total'), '.2f')} "
                f"| {o.get('evaluated', 0):,} | {BP._f(o.get('udf_qps'), ',.0f')} "
                f"| {BP._f(None if mem is None else mem / 2**20, '.0f')} "
                f"| {BP._f(o.get('cd'), '.4f')} | {BP._f(o.get('f1_0.005'), '.3f')} "
                f"| {BP._f(r['gap_mean_voxels'] if last else None, '.3f')} "
                f"| {BP._f(r['gap_p99_voxels'] if last else None, '.3f')} "
                f"| {('yes' if r['agree'] else 'NO') if last else ''} "
                f"| {BP._f(r['total_ratio'] if last else None, '.2f')} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shapes", nargs="+", default=SHAPES)
    ap.add_argument("--variants", nargs="+", default=["clean", "noisy"])
    ap.add_argument("--device", default="cuda", help="the device measured (cuda, cuda:N, cpu)")
    ap.add_argument("--reference", default="cpu", help="the device it is checked against")
    ap.add_argument("--resolution", default="auto", help='grid: "auto" (default) or n')
    ap.add_argument("--points", type=int, default=None, help="subsample each cloud to this many")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--out", type=Path, default=None, help="write the rows and the header")
    a = ap.parse_args(argv)

    import torch

    if a.device.startswith("cuda") and not torch.cuda.is_available():
        print(
            f"bench_gpu: no CUDA device here (torch {torch.__version__}, "
            f"cuda build {torch.version.cuda}); run it on a GPU machine, or with "
            "--device cpu for the CPU-against-CPU check",
            file=sys.stderr,
        )
        return 2
    if a.threads:
        torch.set_num_threads(a.threads)
    flat: dict = {}
    if a.resolution != "auto":
        flat["resolution"] = int(a.resolution)
    card = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    header = {
        "device": a.device,
        "reference": a.reference,
        "card": card,
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "host": platform.node(),
        "load_start": os.getloadavg()[0],
        "resolution": a.resolution,
    }
    print(
        f"# bench_gpu: {a.device} against {a.reference}"
        + (f" ({card})" if card else "")
        + f"; {len(a.shapes)} shapes x {', '.join(a.variants)}; torch {torch.__version__}"
    )
    rows: list[dict] = []
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        warmed: set[str] = set()
        for name in a.shapes:
            gt, _ = normalise_gt(load_gt(BP._mesh_path(name)))
            for variant in a.variants:
                pts = sample_input(gt, variant, seed=0)
                if a.points and a.points < len(pts):
                    pts = pts[np.random.default_rng(0).choice(len(pts), a.points, replace=False)]
                path = Path(tmp) / f"{name}_{variant}.npy"
                np.save(path, pts)
                for dev in {a.reference, a.device} - warmed:  # first-call costs are not stages
                    try:
                        _run(path, gt, dev, {"resolution": 32})
                    except Exception:  # noqa: BLE001 - a warm-up only
                        pass
                    warmed.add(dev)
                ref, res_ref = _run(path, gt, a.reference, flat)
                dev, res_dev = _run(path, gt, a.device, flat)
                row = {
                    "shape": name,
                    "variant": variant,
                    "points": len(pts),
                    "ref": ref,
                    "dev": dev,
                }
                if res_ref is not None and res_dev is not None:
                    gap_mean, gap_p99 = mesh_gap(res_ref, res_dev)
                    h = ref.get("voxel") or math.nan  # the scan's units, as the meshes
                    row["gap_mean_voxels"] = gap_mean / h
                    row["gap_p99_voxels"] = gap_p99 / h
                    row["agree"] = bool(
                        row["gap_mean_voxels"] < AGREE_VOXELS
                        and abs(100 * (ref["cd"] - dev["cd"])) < AGREE_CD
                    )
                    row["total_ratio"] = dev["total"] / ref["total"]
                else:
                    row.update(gap_mean_voxels=math.nan, gap_p99_voxels=math.nan, agree=False)
                    row["total_ratio"] = math.nan
                rows.append(row)
                print(
                    f"{name} {variant}: {a.reference} {ref['total']:.1f} s, {a.device} "
                    f"{dev['total']:.1f} s, gap {row['gap_mean_voxels']:.3f} voxel, "
                    f"agree {row['agree']}",
                    flush=True,
                )
    print()
    print(_table(rows, a.reference, a.device))
    ratios = [r["total_ratio"] for r in rows if math.isfinite(r["total_ratio"])]
    agree = sum(r["agree"] for r in rows)
    print(
        f"\nmedian total {a.device}/{a.reference}: "
        f"{BP._f(float(np.median(ratios)) if ratios else None, '.2f')}; "
        f"meshes agree on {agree} of {len(rows)}; {(time.perf_counter() - t_all) / 60:.1f} min"
    )
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"header": header, "rows": rows}, indent=1, default=float))
        print(f"# wrote {a.out}")
    return 0 if agree == len(rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
