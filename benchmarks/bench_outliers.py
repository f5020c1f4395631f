"""Ours with and without the outlier filter on EVAL.md variants: a Markdown table.

For each shape and variant the input is :func:`pipeline.metrics.sample_input`,
each run is :func:`pipeline.evaluation.methods.run_ours` (``outliers`` "off" or
"auto") and each mesh is scored by :func:`pipeline.metrics.mesh_metrics`, so the
figures are the evaluation suite's. Where the filter drops no point the cloud,
and so the run, is identical: that run is done once and shown for both.

Example::

    .venv/bin/python benchmarks/bench_outliers.py --resolution 128 \\
        --shapes spot fandisk trimesh_wallhole --threads 2 --json /tmp/bench_outliers.json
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

from pipeline.evaluation.methods import run_ours  # noqa: E402
from pipeline.metrics import load_gt, mesh_metrics, normalise_gt, sample_input  # noqa: E402
from pipeline.outliers import find_outliers  # noqa: E402

MESHES = Path("/work/shared/data/meshes")
SCANS = Path("/work/shared/data/scans")


def _components(faces: np.ndarray) -> int:
    """Edge-connected components of a mesh (the blobs strays make show up here)."""
    from pipeline.extract.topology import face_components

    return int(face_components(faces).max() + 1) if len(faces) else 0


def _run(points: np.ndarray, gt: trimesh.Trimesh, *, mode: str, res: int, outliers: str) -> dict:
    t = time.perf_counter()
    try:
        r = run_ours(points, mode=mode, resolution=res, device="cpu", outliers=outliers)
        mesh = trimesh.Trimesh(r.vertices, r.faces, process=False)
        m = mesh_metrics(mesh, gt)
        return {
            **{k: m[k] for k in ("cd", "f1_0.005", "f1_0.01", "nc")},
            "components": _components(r.faces),
            "evals": r.counts.get("queries_evaluated", 0),
            "dropped": r.counts.get("points_dropped_outliers", 0),
            "seconds": time.perf_counter() - t,
            "error": None,
        }
    except Exception as exc:  # a failure is a result (EVAL.md): counted, never dropped
        return {"error": f"{type(exc).__name__}: {exc}", "seconds": time.perf_counter() - t}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", nargs="+", default=["spot", "fandisk", "trimesh_wallhole"])
    ap.add_argument("--variants", nargs="+", default=["outliers", "noisy", "sparse"])
    ap.add_argument(
        "--modes",
        nargs="*",
        choices=("adaptive", "baseline"),
        default=["adaptive", "baseline"],
        help="none: only the filter's statistics (planted found, missed distances)",
    )
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--json", type=Path, default=None, help="append records here as they finish")
    ap.add_argument("--scans", action="store_true", help="only the kept share on data/scans")
    a = ap.parse_args(argv)
    if a.scans:
        return _scans()
    import torch

    torch.set_num_threads(a.threads)
    rows: list[dict] = []
    missed_rows: list[str] = []
    print(
        "| shape | variant | mode | filter | dropped | planted found | CD | F1@.005 | F1@.01 "
        "| NC | comps | evals | s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    gts = {s: normalise_gt(load_gt(next(MESHES.glob(s + ".*"))))[0] for s in a.shapes}
    for variant in a.variants:  # variant first: the outliers rows of every shape come first
        for shape, gt in gts.items():
            pts = sample_input(gt, variant)
            t = time.perf_counter()
            found = find_outliers(pts)
            t_filter = time.perf_counter() - t
            found_share = ""
            if variant == "outliers":  # the moved points: where outliers differs from noisy
                planted = np.any(sample_input(gt, "noisy") != pts, axis=1)
                found_share = f"{(~found.keep & planted).sum() / planted.sum():.2f}"
                missed_rows.append(_missed(shape, gt, pts, planted, found.keep, a.resolution))
            for mode in a.modes:
                off = _run(pts, gt, mode=mode, res=a.resolution, outliers="off")
                on = (
                    _run(pts, gt, mode=mode, res=a.resolution, outliers="auto")
                    if found.n_dropped
                    else {**off, "dropped": 0, "same_as_off": True}
                )
                for name, r in (("off", off), ("auto", on)):
                    rec = {
                        "shape": shape,
                        "variant": variant,
                        "mode": mode,
                        "filter": name,
                        "filter_seconds": t_filter,
                        "planted_found": found_share,
                        **r,
                    }
                    rows.append(rec)
                    if a.json:
                        with a.json.open("a") as fh:
                            fh.write(json.dumps(rec) + "\n")
                    if r.get("error"):
                        cells = ["FAILED: " + r["error"][:60]] + [""] * 6
                    else:
                        cells = [
                            f"{r['cd']:.3f}",
                            f"{r['f1_0.005']:.3f}",
                            f"{r['f1_0.01']:.3f}",
                            f"{r['nc']:.3f}",
                            str(r["components"]),
                            f"{r['evals']:,}",
                            f"{r['seconds']:.0f}" + (" (=off)" if r.get("same_as_off") else ""),
                        ]
                    dropped = found.n_dropped if name == "auto" else 0
                    print(
                        f"| {shape} | {variant} | {mode} | {name} | {dropped} | {found_share} | "
                        + " | ".join(cells)
                        + " |",
                        flush=True,
                    )
    _means(rows)
    if missed_rows:
        print(
            "\n| shape | planted | found | missed | missed: median / p90 distance to GT "
            "| missed beyond r0 |"
        )
        print("|---|---|---|---|---|---|")
        print("\n".join(missed_rows))
    return 0


def _scans() -> int:
    """Points the filter drops on every real scan (unit cube, default knobs)."""
    from pipeline.io import read_points
    from pipeline.normalise import fit_unit_cube

    print("| scan | points | dropped | % | filter s |")
    print("|---|---|---|---|---|")
    for f in sorted(SCANS.iterdir()):
        pc = read_points(f)
        pts = fit_unit_cube(pc.points).forward(pc.points)
        t = time.perf_counter()
        r = find_outliers(pts)
        dt = time.perf_counter() - t
        print(
            f"| {f.name} | {len(pts):,} | {r.n_dropped:,} | "
            f"{100 * r.n_dropped / len(pts):.2f} | {dt:.2f} |",
            flush=True,
        )
    return 0


def _missed(shape: str, gt, pts, planted, keep, resolution: int) -> str:
    """How far the planted outliers the filter kept lie from the GT surface."""
    from scipy.spatial import cKDTree

    from pipeline.metrics import sample_surface

    dense = sample_surface(gt.vertices, gt.faces, 300_000, seed=5)[0]
    missed = planted & keep
    d, _ = cKDTree(dense).query(pts[missed], workers=-1)
    r0 = 0.018 * 256 / resolution
    q50, q90 = np.quantile(d, [0.5, 0.9]) if len(d) else (0.0, 0.0)
    return (
        f"| {shape} | {planted.sum()} | {(planted & ~keep).sum()} | {missed.sum()} | "
        f"{q50:.3f} / {q90:.3f} | {(d > r0).sum()} (r0 = {r0:.3f}) |"
    )


def _means(rows: list[dict]) -> None:
    """Mean CD / F1@.01 per variant, mode and filter (failures counted apart)."""
    print("\n| variant | mode | filter | mean CD | mean F1@.005 | mean F1@.01 | failed |")
    print("|---|---|---|---|---|---|---|")
    keys = sorted({(r["variant"], r["mode"], r["filter"]) for r in rows})
    for v, m, f in keys:
        sel = [r for r in rows if (r["variant"], r["mode"], r["filter"]) == (v, m, f)]
        ok = [r for r in sel if not r.get("error")]
        if not ok:
            print(f"| {v} | {m} | {f} | - | - | - | {len(sel)} |")
            continue
        cd = np.mean([r["cd"] for r in ok])
        f5 = np.mean([r["f1_0.005"] for r in ok])
        f1 = np.mean([r["f1_0.01"] for r in ok])
        print(f"| {v} | {m} | {f} | {cd:.3f} | {f5:.3f} | {f1:.3f} | {len(sel) - len(ok)} |")


if __name__ == "__main__":
    raise SystemExit(main())
