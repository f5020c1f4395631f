"""A/B of the sub-voxel snap's local fit on the same extracted meshes (EVAL.md inputs and metrics).

The snap is the last geometric step of ``reconstruct`` (only the trim's face
removal and the self-check follow it), so one reconstruction with the snap
off per (shape, variant) is scored under every fit: no snap, the plane
(the previous default), the quadric at the default points per fit (12, or
24 where the 12-point fits say the points are noisy: ``pipeline.snap``) and
the quadric at a fixed 12 and 24; with ``--shifts`` the default quadric with
a larger cap on every move, with ``--reach`` the default quadric whose longer
moves need the extraction field's agreement (``snap_reach``; the field at the
vertices is kept with the mesh, read from the grid handed to the extractor,
not for automatically tiled runs). Same mesh under every column, so the
differences are the snap's alone. Prints one row per (shape, variant) and per-variant means;
``--out`` appends JSON lines; ``--cache`` keeps the unsnapped meshes (a second
run with the same folder only re-scores).

    .venv/bin/python benchmarks/ab_snap.py --shapes libigl_truck spot --variants sparse noisy \\
        --threads 1 --out results/ab_snap_fit.jsonl
    .venv/bin/python benchmarks/ab_snap.py --shapes fandisk --variants clean --modes adaptive \\
        baseline --fits none quadric --reach 3 --threads 1
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pipeline.reconstruct as R  # noqa: E402
from pipeline.cli.eval import _shared_data  # noqa: E402
from pipeline.config import ReconstructConfig  # noqa: E402
from pipeline.io import PointCloud  # noqa: E402
from pipeline.metrics import load_gt, mesh_metrics, normalise_gt, sample_input  # noqa: E402
from pipeline.queries import Grid  # noqa: E402
from pipeline.scale import is_noisy  # noqa: E402
from pipeline.snap import snap_to_points  # noqa: E402

FITS = {
    "none": None,
    "plane": {"fit": "plane"},
    "quadric": {"fit": "quadric"},  # k chosen by the fits: the default
    "quadric12": {"fit": "quadric", "k": 12},
    "quadric24": {"fit": "quadric", "k": 24},
}


def unsnapped(
    stem: str, variant: str, cache: Path | None, mode: str = "adaptive"
) -> tuple[dict, trimesh.Trimesh]:
    """The default reconstruction with the snap off (vertices, faces, input, voxel, noise)."""
    tag = "" if mode == "adaptive" else f"_{mode}"
    path = cache / f"{stem}_{variant}{tag}.npz" if cache else None
    meshes = _shared_data() / "meshes"
    gt_path = next(p for p in sorted(meshes.iterdir()) if p.stem == stem or p.name == stem)
    gt, _ = normalise_gt(load_gt(gt_path))
    if path is not None and path.exists():
        z = np.load(path)
        data = {k: z[k] for k in ("v", "f", "pts", "h", "noise")}
        data["fv"] = z["fv"] if "fv" in z else np.full(len(data["v"]), np.nan)
        return data, gt
    pts = sample_input(gt, variant)
    seen: dict = {}
    extract = R._extract

    def keep_field(udf: np.ndarray, bounds: np.ndarray, **kw):  # the grid the snap reads
        seen.update(udf=udf, bounds=np.asarray(bounds))
        return extract(udf, bounds, **kw)

    R._extract = keep_field
    try:
        res = R.reconstruct(
            PointCloud.from_array(pts), ReconstructConfig.from_flat({"snap": False, "mode": mode})
        )
    finally:
        R._extract = extract
    rep = res.report
    fv = np.full(len(res.vertices), np.nan)
    if seen and not rep["grid"].get("tiled"):
        unit = rep["stages"]["unit_cube"]
        lo, hi = seen["bounds"][0, 0], seen["bounds"][1, 0]
        grid = Grid(n=seen["udf"].shape[0], lo=float(lo), hi=float(hi))
        u = (res.vertices - np.asarray(unit["centre"])) * unit["scale"]
        fv = R._field_at(seen["udf"], grid, u) / unit["scale"]  # input units, as h
    data = {
        "v": res.vertices,
        "f": res.faces,
        "pts": pts,
        "h": rep["grid"]["voxel"],  # in the input units, also for tiled runs
        "noise": rep["grid"]["noise"],
        "fv": fv,
    }
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **data)
    return data, gt


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--shapes", nargs="+", required=True)
    ap.add_argument("--variants", nargs="+", default=["clean", "noisy", "outliers", "sparse"])
    ap.add_argument("--out", default=None, help="JSON lines file (appended)")
    ap.add_argument("--cache", type=Path, default=None, help="folder for the unsnapped meshes")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--modes", nargs="+", default=["adaptive"], help="adaptive and/or baseline")
    ap.add_argument(
        "--shifts", nargs="*", type=float, default=[],
        help="also score the default quadric with these caps on the move (voxels; default 1)",
    )  # fmt: skip
    ap.add_argument(
        "--reach", nargs="*", type=float, default=[],
        help="also score the default quadric with these snap_reach values (field-gated)",
    )  # fmt: skip
    ap.add_argument("--fits", nargs="*", default=list(FITS), help=f"subset of {list(FITS)}")
    a = ap.parse_args()
    fits = {name: (FITS[name], 1.0, 1.0) for name in a.fits}
    fits.update({f"quadric_x{s:g}": (FITS["quadric"], s, 1.0) for s in a.shifts})
    fits.update({f"quadric_reach{r:g}": (FITS["quadric"], 1.0, r) for r in a.reach})
    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    rows = []
    for stem, variant, mode in ((s, v, m) for s in a.shapes for v in a.variants for m in a.modes):
        data, gt = unsnapped(stem, variant, a.cache, mode)
        h, pts = float(data["h"]), data["pts"]
        noisy = is_noisy(float(data["noise"]), h)
        tree = cKDTree(pts)
        cells = []
        for name, (opts, shift, reach) in fits.items():
            v = data["v"]
            if opts is not None:
                v, info = snap_to_points(
                    v, pts, max_shift=shift * h, fit=opts["fit"], k=opts.get("k"), tree=tree,
                    field=data["fv"], reach=reach,
                )  # fmt: skip
            m = mesh_metrics(trimesh.Trimesh(v, data["f"], process=False), gt)
            row = {"shape": stem, "variant": variant, "mode": mode, "fit": name, "noisy": noisy,
                   "k": None if opts is None else info["k"],
                   "cd": m["cd"], "f1": m["f1_0.005"], "nc": m["nc"]}  # fmt: skip
            rows.append(row)
            cells.append(f"{name} {m['cd']:.4f}/{m['f1_0.005']:.3f}")
            if a.out:
                with open(a.out, "a") as fh:
                    fh.write(json.dumps(row) + "\n")
        print(f"{stem:36s} {variant:8s} {mode:8s} " + "  ".join(cells), flush=True)
    print("\n| variant | mode | fit | runs | mean CD x100 | mean F1@0.005 | mean NC |")
    print("|---|---|---|---|---|---|---|")
    for variant, mode, name in ((v, m, f) for v in a.variants for m in a.modes for f in fits):
        r = [x for x in rows if (x["fit"], x["variant"], x["mode"]) == (name, variant, mode)]
        if r:
            print(
                f"| {variant} | {mode} | {name} | {len(r)} | {np.mean([x['cd'] for x in r]):.4f} | "
                f"{np.mean([x['f1'] for x in r]):.4f} | {np.mean([x['nc'] for x in r]):.3f} |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
