"""Ablation of the adaptive mode's quality gap: one factor at a time, same process.

For each shape (EVAL.md clean sampling, 50,000 points) it runs the baseline and the
adaptive pipeline once each, keeps their UDF grids, and re-extracts variants:

``baseline``            every near-surface fine site evaluated, radius r0
``base-coarse+paper``   baseline values at the coarse sites only, paper fill
                        (the fill's effect alone: same radius, no refinement)
``base-coarse+kink``    the same with the kink-aware fill
``adaptive+paper``      the adaptive pipeline as shipped (paper fill)
``adaptive+exact``      adaptive, but every filled site given the baseline's network
                        value (what a perfect fill could reach with adaptive sites)
``adaptive+kink``       adaptive with the kink-aware fill

and reports CD x100 / F1 / NC (EVAL.md) and the mean |filled - baseline| of the
filled sites within 2 fine spacings of the surface (baseline value < 2 h), in h.

    .venv/bin/python benchmarks/diag_adaptive.py --resolution 128 --shapes fandisk spot
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline import reconstruct as R  # noqa: E402
from pipeline.fill import fill_grid  # noqa: E402
from pipeline.io import read_points  # noqa: E402
from pipeline.metrics import load_gt, mesh_metrics, normalise_gt, sample_input  # noqa: E402
from pipeline.normalise import fit_unit_cube  # noqa: E402
from pipeline.queries import Grid  # noqa: E402
from tests.paths import MESHES  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shapes", nargs="+", default=["fandisk", "spot"])
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--iso", type=float, nargs="+", default=[None])
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    import torch
    import trimesh

    torch.set_num_threads(args.threads)
    real_extract = R._extract
    captured: list[np.ndarray] = []

    def capture(udf, bounds, **kw):
        captured.append(udf.copy())
        return real_extract(udf, bounds, **kw)

    R._extract = capture
    real_fill = R.fill_grid
    evaluated_masks: list[np.ndarray] = []

    def capture_fill(udf, known, **kw):
        evaluated_masks.append(known.copy())
        return real_fill(udf, known, **kw)

    R.fill_grid = capture_fill
    grid = Grid.for_resolution(args.resolution)
    h = grid.h
    print(f"# diag_adaptive: resolution {args.resolution}, h {h:.5f}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.shapes:
            mesh_file = sorted(p for p in MESHES.iterdir() if p.stem == name)[0]
            gt, _ = normalise_gt(load_gt(mesh_file))
            path = Path(tmp) / f"{name}.npy"
            np.save(path, sample_input(gt, "clean", seed=0))
            pc = read_points(path)
            unit = fit_unit_cube(pc.points)
            captured.clear()
            R.reconstruct(
                path, R.ReconstructConfig.from_flat(mode="baseline", resolution=args.resolution)
            )
            R.reconstruct(path, R.ReconstructConfig.from_flat(resolution=args.resolution))
            base, adapt_paper = captured
            base_known = base < R.FAR
            coarse = np.zeros_like(base_known)
            coarse[::2, ::2, ::2] = True
            variants: dict[str, np.ndarray] = {"baseline": base}
            for rule in ("paper", "kink"):
                g = np.where(coarse & base_known, base, R.FAR).astype(np.float32)
                fill_grid(g, coarse & base_known, rule=rule, spacing=h)
                variants[f"base-coarse+{rule}"] = g
            variants["adaptive+paper"] = adapt_paper
            evaluated = evaluated_masks[-1]
            fill_sites = (adapt_paper < R.FAR) & ~evaluated
            variants["adaptive+exact"] = np.where(fill_sites & base_known, base, adapt_paper)
            g = np.where(evaluated, adapt_paper, R.FAR).astype(np.float32)
            fill_grid(g, evaluated.copy(), rule="kink", spacing=h)
            variants["adaptive+kink"] = g
            band = base_known & (base < 2 * h)
            print(f"\n## {name}\n")
            print("| variant | iso | CD | F1@.005 | F1@.01 | NC | mean abs err near surface / h |")
            print("|---|---|---|---|---|---|---|")
            for iso in args.iso:
                for key, g in variants.items():
                    m = band & (g < R.FAR)
                    err = float(np.abs(g[m] - base[m]).mean() / h) if m.any() else float("nan")
                    ext = real_extract(g, grid.bounds, iso=iso, cut=True, device="auto")
                    v = unit.inverse(ext.vertices, offset=pc.offset)
                    met = mesh_metrics(trimesh.Trimesh(v, ext.faces, process=False), gt)
                    print(
                        f"| {key} | {iso or 'default'} | {met['cd']:.3f} | {met['f1_0.005']:.3f} "
                        f"| {met['f1_0.01']:.3f} | {met['nc']:.3f} | {err:.3f} |"
                    )
                    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
