"""Adaptive vs baseline reconstruction, same process, same clouds: stage times,
UDF evaluation counts and their ratio, and CD/F1/NC (EVAL.md).

Clouds are sampled from GT meshes in ``data/meshes`` as EVAL.md prescribes
(normalised GT, 50,000 points, seed 0; ``--variant`` noisy/outliers/sparse) and
written to .npy files, so the read time is part of the patch time (stages 1-7).

    .venv/bin/python benchmarks/bench_pipeline.py                      # full, 256
    .venv/bin/python benchmarks/bench_pipeline.py --patch-only          # stages 1-7 only
    .venv/bin/python benchmarks/bench_pipeline.py --resolution 128 --shapes fandisk spot \\
        --thresholds none 0.05 0.1

``--patch-only`` replaces the network and the extractor by stubs (zeros, one
triangle) so stages 1-7 and the counts are measured exactly without the cost of
inference; its UDF/extract columns are then meaningless and left blank.
Timings on a shared machine are noisy: compare the rows of one run, as ratios.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline import reconstruct as R  # noqa: E402
from pipeline.config import FillRule  # noqa: E402
from pipeline.metrics import load_gt, mesh_metrics, normalise_gt, sample_input  # noqa: E402
from tests.paths import MESHES  # noqa: E402

DEFAULT_SHAPES = ["fandisk", "spot", "libigl_camelhead", "trimesh_chair_model", "abc_00009484"]


class _ZeroUDF:
    k = 128
    info = {"name": "stub (patch-only)"}

    def predict(self, queries, patches, *, progress=None):
        return np.zeros(len(queries), dtype=np.float32)


def _stub_extract(udf, bounds, **_):
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    return SimpleNamespace(vertices=v, faces=np.array([[0, 1, 2]]), timings={}, info={})


def _mesh_path(name: str) -> Path:
    hits = sorted(p for p in MESHES.iterdir() if p.stem == name or p.name == name)
    if not hits:
        raise SystemExit(f"no mesh named {name!r} in {MESHES}")
    return hits[0]


def _run(path: Path, gt, opts: R.ReconstructConfig, *, patch_only: bool) -> dict:
    t, c = time.perf_counter(), time.process_time()
    res = R.reconstruct(path, opts)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    rep = res.report
    row = {
        "mode": opts.mode,
        "thr": "-" if opts.mode == "baseline" else str(opts.refine_threshold),
        "fill": "-" if opts.mode == "baseline" else opts.fill,
        "t_patch": rep["timings"]["read"] + rep["timings"]["patch"],
        "t_udf": rep["timings"]["udf"],
        "t_extract": rep["timings"]["extract"],
        "t_total": wall,
        "cpu_total": cpu,
        "evaluated": rep["counts"]["queries_evaluated"],
        "filled": rep["counts"]["queries_filled"],
        "refined": rep["stages"].get("refinement_sites", 0),
        "seconds": rep["stages"].get("seconds", {}),
    }
    if not patch_only:
        import trimesh

        recon = trimesh.Trimesh(res.vertices, res.faces, process=False)
        row.update(mesh_metrics(recon, gt))
    return row


def _fmt(rows: list[dict], *, patch_only: bool) -> str:
    base = next((r["evaluated"] for r in rows if r["mode"] == "baseline"), None)
    head = [
        "cpu s" if patch_only else "cpu total s",
        "mode",
        "thr",
        "fill",
        "patch s",
        "udf s",
        "extract s",
        "total s",
        "UDF evals",
        "ratio",
        "filled",
        "refined",
    ]
    if not patch_only:
        head += ["CD", "F1@.005", "F1@.01", "NC"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        ratio = f"{r['evaluated'] / base:.3f}" if base else "-"
        cells = [
            f"{r['cpu_total']:.2f}",
            r["mode"],
            r["thr"],
            r.get("fill", "-"),
            f"{r['t_patch']:.2f}",
            "" if patch_only else f"{r['t_udf']:.1f}",
            "" if patch_only else f"{r['t_extract']:.1f}",
            "" if patch_only else f"{r['t_total']:.1f}",
            f"{r['evaluated']:,}",
            ratio,
            f"{r['filled']:,}",
            f"{r['refined']:,}",
        ]
        if not patch_only:
            cells += [
                f"{r['cd']:.3f}",
                f"{r['f1_0.005']:.3f}",
                f"{r['f1_0.01']:.3f}",
                f"{r['nc']:.3f}",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shapes", nargs="+", default=DEFAULT_SHAPES)
    ap.add_argument("--variant", default="clean", choices=["clean", "noisy", "outliers", "sparse"])
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument(
        "--thresholds",
        nargs="+",
        default=["0.05"],
        help="adaptive refine thresholds to compare ('none' = no refinement)",
    )
    ap.add_argument(
        "--fills",
        nargs="+",
        default=["paper"],
        choices=[r.value for r in FillRule],
        help="adaptive fill rules to compare (each with every threshold)",
    )
    ap.add_argument("--iso", type=float, default=None, help="extraction iso in fine spacings")
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--patch-only", action="store_true", help="stub the network and extractor")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = ap.parse_args(argv)

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.patch_only:
        R._load_predictor = lambda weights, device: _ZeroUDF()
        R._extract = _stub_extract
    thresholds = [None if t.lower() == "none" else float(t) for t in args.thresholds]
    print(
        f"# bench_pipeline: resolution {args.resolution}, variant {args.variant}, "
        f"{'patch-only' if args.patch_only else 'full'}, torch threads {torch.get_num_threads()}, "
        f"cpus {os.cpu_count()}, load {os.getloadavg()[0]:.1f}, device {args.device}"
    )
    summary: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.shapes:
            gt, _ = normalise_gt(load_gt(_mesh_path(name)))
            pts = sample_input(gt, args.variant, seed=0)
            path = Path(tmp) / f"{name}.npy"
            np.save(path, pts)
            rows = []
            # warm-up: imports, model load and first-call costs are not stage costs
            if not args.patch_only:
                try:
                    R.reconstruct(
                        path, R.ReconstructConfig.from_flat(resolution=32, device=args.device)
                    )
                except R.ReconstructionError:
                    pass
            for thr in thresholds:
                for fill in args.fills:
                    o = R.ReconstructConfig.from_flat(
                        resolution=args.resolution,
                        refine_threshold=thr,
                        device=args.device,
                        fill=fill,
                        iso=args.iso,
                    )
                    rows.append(_run(path, gt, o, patch_only=args.patch_only))
            if not args.no_baseline:
                o = R.ReconstructConfig.from_flat(
                    mode="baseline", resolution=args.resolution, device=args.device, iso=args.iso
                )
                rows.append(_run(path, gt, o, patch_only=args.patch_only))
            summary[name] = rows
            print(f"\n## {name} ({len(pts):,} points)\n")
            print(_fmt(rows, patch_only=args.patch_only))
            for r in rows:
                secs = ", ".join(f"{k} {v:.2f}" for k, v in r["seconds"].items())
                print(f"  {r['mode']} thr={r['thr']}: {secs}")
            sys.stdout.flush()
    if len(summary) > 1:
        print("\n## mean over shapes\n")
        keys = [
            "cpu_total",
            "t_patch",
            "t_udf",
            "t_extract",
            "t_total",
            "evaluated",
            "filled",
            "refined",
        ]
        if not args.patch_only:
            keys += ["cd", "f1_0.005", "f1_0.01", "nc"]
        n_rows = len(next(iter(summary.values())))
        mean_rows = []
        for i in range(n_rows):
            col = [rows[i] for rows in summary.values()]
            m = {k: float(np.mean([c[k] for c in col])) for k in keys}
            m.update(mode=col[0]["mode"], thr=col[0]["thr"], fill=col[0]["fill"], seconds={})
            m["evaluated"] = int(round(m["evaluated"]))
            m["filled"] = int(round(m["filled"]))
            m["refined"] = int(round(m["refined"]))
            mean_rows.append(m)
        print(_fmt(mean_rows, patch_only=args.patch_only))
    return 0


if __name__ == "__main__":
    sys.exit(main())
