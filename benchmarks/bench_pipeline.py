"""Speed and accuracy of ours at the product defaults against Open3D Poisson and
ball pivoting, on the dev shapes x input variants (issue 15).

For each shape and variant the cloud is sampled from the GT mesh as EVAL.md
prescribes (normalised GT, 50,000 points, seed 0) and written to an .npy file,
so the read time is part of ours' patch time. Ours runs ``reconstruct`` with
``ReconstructConfig()`` (adaptive, resolution "auto") unless options say
otherwise; the peers run as the evaluation runs them
(:func:`pipeline.evaluation.methods.run_method`: normals by PCA + Open3D's MST
orientation, shared by both peers and counted in each one's time, every step in
a child process killed after ``--peer-timeout`` s). Printed per run: ours'
stage times (patch, udf, extract), total, network evaluations, UDF throughput
(evaluations per second of the udf stage), CD x100 and F1@0.005; the peers'
wall times with their CD/F1; the ratios ours/Poisson and ours/BPA, and per
shape the noisy/clean ratio of evaluations. A summary gives the medians, the
ratios of the medians and whether the issue's targets are met:

- median total of ours <= 20 s (on a quiet box) and <= 2 x Poisson's median;
- noisy within 1.5 x clean in network evaluations (every shape).

    .venv/bin/python benchmarks/bench_pipeline.py                      # 8 shapes x clean, noisy
    .venv/bin/python benchmarks/bench_pipeline.py --shapes fandisk spot --variants noisy
    .venv/bin/python benchmarks/bench_pipeline.py --no-peers --out results/x.json
    .venv/bin/python benchmarks/bench_pipeline.py --resolution 256 --baseline   # + uniform grid
    .venv/bin/python benchmarks/bench_pipeline.py --patch-only          # stages 1-7 only

``--patch-only`` replaces the network and the extractor by stubs (zeros, one
triangle) so the patch stage and the counts are measured without inference;
the peers and metrics are then skipped. Timings on a shared machine are
noisy: compare the rows of one run, as ratios; the header gives the load.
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
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline import reconstruct as R  # noqa: E402
from pipeline.metrics import load_gt, mesh_metrics, normalise_gt, sample_input  # noqa: E402
from pipeline.udf import ModelConfig, flops_per_query  # noqa: E402
from tests.paths import MESHES  # noqa: E402

DEFAULT_SHAPES = [
    "fandisk",
    "trimesh_chair_model",
    "abc_00009484",
    "oded_cube_no_bottom",
    "codimipc_tableCloth",
    "snug_tshirt",
    "libigl_truck",
    "spot",
]
DEFAULT_VARIANTS = ["clean", "noisy"]
PEERS = ("poisson", "bpa")
#: Issue 15's targets.
TARGET_TOTAL_S = 20.0
TARGET_VS_POISSON = 2.0
TARGET_NOISY_EVALS = 1.5
#: fp32 torch matmul throughput of the project's 2-core CPU box (CONTRIBUTING.md)
FLOOR_FP32_GFLOPS = 100.0


class _ZeroUDF:
    k = 128
    info = {"name": "stub (patch-only)"}

    def predict(self, queries, patches, *, weights=None, progress=None):
        return np.zeros(len(queries), dtype=np.float32)


def _stub_extract(udf, bounds, *, support=None, **_):
    # a tiny triangle at an input point, so that the trim of unsupported faces keeps it
    p = np.asarray(support[0], dtype=np.float64) if support is not None else np.zeros(3)
    v = p + 1e-4 * np.eye(3)
    return SimpleNamespace(vertices=v, faces=np.array([[0, 1, 2]]), timings={}, info={})


def _mesh_path(name: str) -> Path:
    hits = sorted(p for p in MESHES.iterdir() if p.stem == name or p.name == name)
    if not hits:
        raise SystemExit(f"no mesh named {name!r} in {MESHES}")
    return hits[0]


def _metrics(vertices, faces, gt) -> dict:
    import trimesh

    if vertices is None or faces is None or len(faces) == 0:
        return {"cd": math.inf, "f1_0.005": 0.0, "f1_0.01": 0.0, "nc": 0.0}
    m = mesh_metrics(trimesh.Trimesh(vertices, faces, process=False), gt)
    return {k: float(m[k]) for k in ("cd", "f1_0.005", "f1_0.01", "nc")}


def _run_ours(path: Path, gt, cfg, *, patch_only: bool) -> dict:
    t, c = time.perf_counter(), time.process_time()
    try:
        res = R.reconstruct(path, cfg)
    except R.ReconstructionError as exc:  # a failure is a result, never dropped
        wall = time.perf_counter() - t
        return {"error": str(exc), "total": wall, "cpu": time.process_time() - c, "cd": math.inf}
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    return _row(res, wall, cpu, gt, patch_only=patch_only)


def _row(res, wall: float, cpu: float, gt, *, patch_only: bool) -> dict:
    """The table row of one reconstruction (``bench_gpu`` shares it)."""
    rep = res.report
    tm = rep["timings"]
    stages = rep.get("stages") or {}  # a tiled run (large auto grid) reports per tile
    ext = stages.get("extract") or {}
    n = (stages.get("grid") or {}).get("n") or (rep.get("grid") or {}).get("resolution")
    row = {
        "patch": tm["read"] + tm["patch"],
        "udf": tm["udf"],
        "extract": tm["extract"],
        "total": wall,
        "cpu": cpu,
        "evaluated": int(rep["counts"]["queries_evaluated"]),
        "filled": int(rep["counts"]["queries_filled"]),
        "resolution": n,
        "tiled": "grid" not in stages,
        "grid_reason": (rep.get("grid") or {}).get("reason"),
        "attempts": len(rep.get("attempts") or []) or 1,
        "self_check": (rep.get("self_check") or {}).get("status"),
        "extract_steps": {k: round(float(v), 3) for k, v in (ext.get("timings") or {}).items()},
        "iso_tried": (ext.get("info") or {}).get("iso_tried"),
        "faces": int(rep["counts"]["faces"]),
    }
    row["udf_qps"] = row["evaluated"] / row["udf"] if row["udf"] > 0 else math.nan
    slots = int(rep["counts"].get("udf_point_slots", 0))
    if slots and row["evaluated"]:
        # network FLOPs of the run (weighted-set patches cost their distinct points)
        # over the udf stage's seconds (inference + fill + blur: a lower bound)
        row["slots_per_query"] = slots / row["evaluated"]
        flops = flops_per_query(ModelConfig(), row["slots_per_query"]) * row["evaluated"]
        row["udf_gflops"] = flops / row["udf"] / 1e9 if row["udf"] > 0 else math.nan
    if not patch_only:
        row.update(_metrics(res.vertices, res.faces, gt))
    return row


def _run_peer(name: str, pts: np.ndarray, gt, timeout_s: float) -> dict:
    from pipeline.evaluation.methods import run_method

    t = time.perf_counter()
    r = run_method(name, pts, peer_timeout_s=timeout_s)
    row = {
        "total": float(r.timings.get("total", time.perf_counter() - t)),
        "normals": float(r.timings.get("normals", math.nan)),
        "surface": float(r.timings.get("surface", math.nan)),
    }
    if r.error:
        row["error"] = r.error.splitlines()[0]
    row.update(_metrics(r.vertices, r.faces, gt))
    return row


def _median(xs, *, failures_count: bool = False) -> float:
    """Median of the finite values; with ``failures_count`` an inf (a failed
    run's CD) stays in, as EVAL.md counts failures."""
    xs = [x for x in xs if x is not None and (np.isfinite(x) or (failures_count and x == math.inf))]
    return float(np.median(xs)) if xs else math.nan


def _f(x, spec: str) -> str:
    return "-" if x is None or not np.isfinite(x) else format(x, spec)


def _table(runs: list[dict], *, peers: bool, patch_only: bool) -> str:
    head = ["shape", "variant", "n", "patch s", "udf s", "extract s", "total s", "evals", "q/s"]
    head += ["slots/q", "GFLOP/s"]
    if not patch_only:
        head += ["CD", "F1"]
    if peers:
        head += ["Poisson s", "P CD", "P F1", "BPA s", "B CD", "B F1", "ours/P", "ours/B"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in runs:
        o = r["ours"]
        cells = [
            r["shape"],
            r["variant"],
            str(o.get("resolution", "-")),
            _f(o.get("patch"), ".1f"),
            _f(o.get("udf"), ".1f"),
            _f(o.get("extract"), ".1f"),
            _f(o.get("total"), ".1f"),
            f"{o['evaluated']:,}" if "evaluated" in o else "fail",
            _f(o.get("udf_qps"), ",.0f"),
            _f(o.get("slots_per_query"), ".1f"),
            _f(o.get("udf_gflops"), ".1f"),
        ]
        if not patch_only:
            cells += [_f(o.get("cd"), ".3f"), _f(o.get("f1_0.005"), ".3f")]
        if peers:
            p, b = r.get("poisson", {}), r.get("bpa", {})
            cells += [
                _f(p.get("total"), ".1f"),
                _f(p.get("cd"), ".3f"),
                _f(p.get("f1_0.005"), ".3f"),
                _f(b.get("total"), ".1f"),
                _f(b.get("cd"), ".3f"),
                _f(b.get("f1_0.005"), ".3f"),
                _f(r.get("ours_vs_poisson"), ".2f"),
                _f(r.get("ours_vs_bpa"), ".2f"),
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _noisy_clean(runs: list[dict]) -> dict[str, float]:
    by = {(r["shape"], r["variant"]): r["ours"].get("evaluated") for r in runs}
    out = {}
    for shape in dict.fromkeys(r["shape"] for r in runs):
        c, n = by.get((shape, "clean")), by.get((shape, "noisy"))
        if c and n:
            out[shape] = n / c
    return out


def _summary(runs: list[dict], *, peers: bool) -> dict:
    s: dict = {"runs": len(runs), "ours_failures": sum("error" in r["ours"] for r in runs)}
    s["median_ours_s"] = _median([r["ours"].get("total") for r in runs])
    for k in ("patch", "udf", "extract"):
        s[f"median_ours_{k}_s"] = _median([r["ours"].get(k) for r in runs])
    s["median_udf_qps"] = _median([r["ours"].get("udf_qps") for r in runs])
    s["median_udf_gflops"] = _median([r["ours"].get("udf_gflops") for r in runs])
    s["median_slots_per_query"] = _median([r["ours"].get("slots_per_query") for r in runs])
    s["median_ours_cd"] = _median([r["ours"].get("cd") for r in runs], failures_count=True)
    s["median_ours_f1"] = _median([r["ours"].get("f1_0.005") for r in runs])
    if peers:
        for p in PEERS:
            # times of the runs that gave a mesh; CD with the failures as inf
            s[f"median_{p}_s"] = _median([r[p]["total"] for r in runs if "error" not in r[p]])
            s[f"median_{p}_cd"] = _median([r[p].get("cd") for r in runs], failures_count=True)
            s[f"median_{p}_f1"] = _median([r[p].get("f1_0.005") for r in runs])
            s[f"{p}_failures"] = sum("error" in r[p] for r in runs)
            s[f"ours_over_{p}_of_medians"] = s["median_ours_s"] / s[f"median_{p}_s"]
    nc = _noisy_clean(runs)
    s["noisy_over_clean_evals"] = nc
    s["median_noisy_over_clean_evals"] = _median(list(nc.values()))
    s["max_noisy_over_clean_evals"] = max(nc.values()) if nc else math.nan
    t = {"median_total_le_20s": bool(s["median_ours_s"] <= TARGET_TOTAL_S)}
    if peers:
        t["median_le_2x_poisson"] = bool(s["ours_over_poisson_of_medians"] <= TARGET_VS_POISSON)
    if nc:
        t["noisy_evals_le_1.5x_clean_every_shape"] = bool(
            s["max_noisy_over_clean_evals"] <= TARGET_NOISY_EVALS
        )
    s["targets_met"] = t
    return s


def _print_summary(s: dict, *, peers: bool) -> None:
    print("\n## summary\n")
    print(
        f"median total ours {s['median_ours_s']:.1f} s (patch {s['median_ours_patch_s']:.1f}, "
        f"udf {s['median_ours_udf_s']:.1f}, extract {s['median_ours_extract_s']:.1f}); "
        f"CD {s['median_ours_cd']:.3f}, F1 {s['median_ours_f1']:.3f}; "
        f"UDF throughput {s['median_udf_qps']:,.0f} queries/s (median), "
        f"{s['median_udf_gflops']:.1f} GFLOP/s at {s['median_slots_per_query']:.1f} point slots "
        f"per query (floor of these 2 cores: ~{FLOOR_FP32_GFLOPS:.0f} GFLOP/s fp32 matmul); "
        f"failures {s['ours_failures']}/{s['runs']}"
    )
    if peers:
        for p, label in (("poisson", "Poisson"), ("bpa", "BPA")):
            print(
                f"median {label} {s[f'median_{p}_s']:.1f} s, CD {s[f'median_{p}_cd']:.3f}, "
                f"F1 {s[f'median_{p}_f1']:.3f}, failures {s[f'{p}_failures']}/{s['runs']}; "
                f"ratio of medians ours/{label} {s[f'ours_over_{p}_of_medians']:.2f}"
            )
    nc = s["noisy_over_clean_evals"]
    if nc:
        per = ", ".join(f"{k} {v:.2f}" for k, v in nc.items())
        print(
            f"noisy/clean evaluations: median {s['median_noisy_over_clean_evals']:.2f}, "
            f"max {s['max_noisy_over_clean_evals']:.2f} ({per})"
        )
    met = ", ".join(f"{k}: {'met' if v else 'NOT met'}" for k, v in s["targets_met"].items())
    print(f"targets (issue 15): {met}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--shapes", nargs="+", default=DEFAULT_SHAPES)
    ap.add_argument(
        "--variants",
        nargs="+",
        default=DEFAULT_VARIANTS,
        choices=["clean", "noisy", "outliers", "sparse"],
    )
    ap.add_argument("--no-peers", action="store_true", help="ours only (no Poisson, no BPA)")
    ap.add_argument("--out", type=Path, default=None, help="write every run and the summary")
    ap.add_argument("--resolution", default="auto", help='grid: "auto" (default) or n')
    ap.add_argument("--mode", default="adaptive", choices=["adaptive", "baseline"])
    ap.add_argument(
        "--baseline", action="store_true", help="also the uniform baseline (its own rows)"
    )
    ap.add_argument("--no-baseline", action="store_true", help=argparse.SUPPRESS)  # old default
    ap.add_argument(
        "--thresholds",
        nargs="+",
        default=None,
        help="adaptive refine thresholds to compare ('none' = no refinement), each its own rows",
    )
    ap.add_argument(
        "--fills",
        nargs="+",
        default=None,
        help="adaptive fill rules to compare (with each threshold)",
    )
    ap.add_argument("--iso", type=float, default=None, help="extraction iso in fine spacings")
    ap.add_argument("--peer-timeout", type=float, default=None, help="s per peer step")
    ap.add_argument("--patch-only", action="store_true", help="stub the network and extractor")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = ap.parse_args(argv)

    import torch

    from pipeline.config import ReconstructConfig
    from pipeline.evaluation.peers import PEER_TIMEOUT_S

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.patch_only:
        R._load_predictor = lambda weights, device: _ZeroUDF()
        R._extract = _stub_extract
    peers = not (args.no_peers or args.patch_only)
    timeout = args.peer_timeout or PEER_TIMEOUT_S
    res = args.resolution if args.resolution == "auto" else int(args.resolution)
    flat = {"device": args.device}
    if res != "auto":
        flat["resolution"] = res
    if args.iso is not None:
        flat["iso"] = args.iso
    configs: dict[str, ReconstructConfig] = {}
    if args.mode == "adaptive" and (args.thresholds or args.fills):
        for thr in args.thresholds or [None]:
            for fill in args.fills or [None]:
                kw = dict(flat)
                label = "adaptive"
                if thr is not None:
                    kw["refine_threshold"] = None if thr.lower() == "none" else float(thr)
                    label += f" thr={thr}"
                if fill is not None:
                    kw["fill"] = fill
                    label += f" fill={fill}"
                configs[label] = ReconstructConfig.from_flat(mode="adaptive", **kw)
    elif args.mode == "adaptive" and len(flat) == 1 and args.device == "auto":
        configs["adaptive"] = ReconstructConfig()  # the product defaults, as they are
    else:
        configs[args.mode] = ReconstructConfig.from_flat(mode=args.mode, **flat)
    if args.baseline and args.mode != "baseline":
        configs["baseline"] = ReconstructConfig.from_flat(mode="baseline", **flat)
    if args.patch_only:  # the stub mesh fails the self-check: no coarser retry
        configs = {k: c.replace(retry_coarser=False) for k, c in configs.items()}
    modes = list(configs)
    header = {
        "cpus": os.cpu_count(),
        "load_start": os.getloadavg()[0],
        "torch_threads": torch.get_num_threads(),
        "device": args.device,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "host": platform.node(),
        "resolution": args.resolution,
        "modes": modes,
        "peers": peers,
        "peer_timeout_s": timeout,
        "patch_only": args.patch_only,
    }
    print(
        f"# bench_pipeline: {len(args.shapes)} shapes x {', '.join(args.variants)}; ours "
        f"{'+'.join(modes)} at resolution {args.resolution}; peers {'on' if peers else 'off'}; "
        f"torch threads {header['torch_threads']}, cpus {header['cpus']}, "
        f"load {header['load_start']:.1f}, device {args.device}"
        + (f" ({header['cuda']})" if header["cuda"] else "")
    )
    runs: dict[str, list[dict]] = {m: [] for m in modes}
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        warmed = False
        for name in args.shapes:
            gt, _ = normalise_gt(load_gt(_mesh_path(name)))
            for variant in args.variants:
                pts = sample_input(gt, variant, seed=0)
                path = Path(tmp) / f"{name}_{variant}.npy"
                np.save(path, pts)
                if not warmed and not args.patch_only:
                    # imports, model load and first-call costs are not stage costs
                    try:
                        R.reconstruct(path, ReconstructConfig.from_flat(resolution=32))
                    except R.ReconstructionError:
                        pass
                    warmed = True
                peer_rows = {p: _run_peer(p, pts, gt, timeout) for p in PEERS} if peers else {}
                for m in modes:
                    o = _run_ours(path, gt, configs[m], patch_only=args.patch_only)
                    run = {"shape": name, "variant": variant, "points": len(pts), "ours": o}
                    run.update(peer_rows)
                    if peers:
                        for p in PEERS:
                            pt = peer_rows[p]["total"]
                            ok = pt > 0 and "error" not in peer_rows[p] and "error" not in o
                            run[f"ours_vs_{p}"] = o["total"] / pt if ok else math.nan
                    runs[m].append(run)
                    line = (
                        f"{name} {variant} [{m}]: n {o.get('resolution', '-')}, patch "
                        f"{_f(o.get('patch'), '.1f')} udf {_f(o.get('udf'), '.1f')} extract "
                        f"{_f(o.get('extract'), '.1f')} total {o['total']:.1f} s, evals "
                        f"{o.get('evaluated', 0):,} ({_f(o.get('udf_qps'), ',.0f')} q/s), "
                        f"CD {_f(o.get('cd'), '.3f')} F1 {_f(o.get('f1_0.005'), '.3f')}"
                    )
                    if o.get("error"):
                        line += f" FAILED: {o['error']}"
                    if peers:
                        line += "; " + "; ".join(
                            f"{p} {peer_rows[p]['total']:.1f} s CD "
                            f"{_f(peer_rows[p]['cd'], '.3f')} F1 "
                            f"{_f(peer_rows[p]['f1_0.005'], '.3f')}"
                            + (" FAILED" if "error" in peer_rows[p] else "")
                            for p in PEERS
                        )
                    print(line, flush=True)
    header["load_end"] = os.getloadavg()[0]
    header["wall_s"] = time.perf_counter() - t_all
    out = {"header": header, "modes": {}}
    for m in modes:
        print(f"\n## ours {m} (times in s; CD x100, F1@0.005; q/s = evaluations / udf s)\n")
        print(_table(runs[m], peers=peers, patch_only=args.patch_only))
        summary = _summary(runs[m], peers=peers and not args.patch_only)
        if args.patch_only:
            summary["targets_met"] = {}
        _print_summary(summary, peers=peers)
        out["modes"][m] = {"runs": runs[m], "summary": summary}
    print(
        f"\n# {header['wall_s'] / 60:.1f} min; load {header['load_start']:.1f} at the start, "
        f"{header['load_end']:.1f} at the end"
    )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=1, default=float))
        print(f"# wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
