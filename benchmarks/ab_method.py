"""A/B of reconstruction configs on dev shapes x variants (EVAL.md inputs and metrics).

Runs every (shape, variant) with each named config in one process (the model
is loaded once), interleaved so load on a shared box hits all configs alike,
and prints one row per run plus per-config means: CD x100, F1@0.005, NC, the
self-check, the grid used, evaluations and seconds. Results are appended to
``--out`` as JSON lines, so a long run can be stopped and read at any time.

    .venv/bin/python benchmarks/ab_method.py --shapes trimesh_chair_model libigl_truck \\
        --variants noisy sparse --configs paper:'{"resolution":256,"scale_k":0,"retry_coarser":false}' \\
        default:'{}'
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.cli.eval import _shared_data  # noqa: E402
from pipeline.config import ReconstructConfig  # noqa: E402
from pipeline.errors import ReconstructionError  # noqa: E402
from pipeline.io import PointCloud  # noqa: E402
from pipeline.metrics import load_gt, mesh_metrics, normalise_gt, sample_input  # noqa: E402
from pipeline.reconstruct import reconstruct  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--shapes", nargs="+", required=True)
    ap.add_argument("--variants", nargs="+", default=["clean", "noisy", "sparse"])
    ap.add_argument("--configs", nargs="+", required=True, help="name:JSON of flat options")
    ap.add_argument("--out", default=None, help="JSON lines file (appended)")
    ap.add_argument("--threads", type=int, default=None)
    a = ap.parse_args()
    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    configs = {}
    for spec in a.configs:
        name, _, js = spec.partition(":")
        configs[name] = ReconstructConfig.from_flat(json.loads(js or "{}"))
    meshes = _shared_data() / "meshes"
    rows = []
    for shape in a.shapes:
        path = next(p for p in sorted(meshes.iterdir()) if p.stem == shape or p.name == shape)
        gt, _ = normalise_gt(load_gt(path))
        for variant in a.variants:
            pts = sample_input(gt, variant)
            for name, cfg in configs.items():
                t0 = time.perf_counter()
                try:
                    res = reconstruct(PointCloud.from_array(pts), cfg)
                    mesh = trimesh.Trimesh(res.vertices, res.faces, process=False)
                    m = mesh_metrics(mesh, gt)
                    rep = res.report
                    row = {
                        "shape": path.stem, "variant": variant, "config": name,
                        "cd": m["cd"], "f1": m["f1_0.005"], "nc": m["nc"],
                        "coverage": rep["self_check"]["coverage"],
                        "status": rep["self_check"]["status"],
                        "grid": rep["grid"]["resolution_used"],
                        "attempts": len(rep.get("attempts") or [1]),
                        "evals": rep["counts"]["queries_evaluated"],
                        "faces": rep["counts"]["faces"],
                    }  # fmt: skip
                except ReconstructionError as exc:
                    row = {"shape": path.stem, "variant": variant, "config": name,
                           "cd": float("inf"), "f1": 0.0, "nc": 0.0, "status": f"error: {exc}"}  # fmt: skip
                row["seconds"] = round(time.perf_counter() - t0, 1)
                rows.append(row)
                line = "  ".join(
                    f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()
                )
                print(line, flush=True)
                if a.out:
                    with open(a.out, "a") as fh:
                        fh.write(json.dumps(row) + "\n")
    print(
        "\n| config | variant | runs | mean CD x100 | mean F1@0.005 | mean NC | degraded | mean s |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for variant in a.variants:
        for name in configs:
            r = [x for x in rows if x["config"] == name and x["variant"] == variant]
            if not r:
                continue
            cd = np.mean([x["cd"] for x in r])  # mesh_metrics' cd is already x100
            print(
                f"| {name} | {variant} | {len(r)} | {cd:.4f} | "
                f"{np.mean([x['f1'] for x in r]):.3f} | {np.mean([x['nc'] for x in r]):.3f} | "
                f"{sum(x['status'] != 'ok' for x in r)} | {np.mean([x['seconds'] for x in r]):.1f} |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
