"""Per-family MAE of two UDF weights files on the same held-out synthetic patches.

Every family of :data:`pipeline.udf.synthetic.FAMILIES` (the four sheet families
clean, the LiDAR-like ones with their own range noise, no outliers) plus
``noisy`` (smooth and sharp, sigma 0.05-0.1 r) and ``wide_gap`` (two sheets 1-2 r
apart), from ``heldout_config``, at a
seed never used in training. MAE in units of r, beside the plane and quadric fits;
``change`` is new / old - 1.

Run: ``.venv/bin/python benchmarks/compare_udf_weights.py --old W1 --new W2 [--n 2000] [--seed S]``
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from pipeline.udf import load_predictor
from pipeline.udf.baseline import plane_udf, quadric_udf
from pipeline.udf.checkpoint import DEFAULT_WEIGHTS
from pipeline.udf.synthetic import HELDOUT_FAMILIES, generate, heldout_config

TABLE_FAMILIES = HELDOUT_FAMILIES


def heldout(n: int, seed: int) -> dict:
    sets = {}
    for fam in TABLE_FAMILIES:
        f, cfg = heldout_config(fam)
        sets[fam] = (generate(n, seed=seed, config=cfg, family=f or None), cfg.r)
    return sets


def mae(pred, data, r: float) -> float:
    return float(np.abs(pred.predict(data.queries, data.patches) - data.udf).mean() / r)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", default=str(DEFAULT_WEIGHTS))
    ap.add_argument("--new", required=True)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=20261214)
    ap.add_argument("--json", help="also write the rows here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.time()
    sets = heldout(args.n, args.seed)
    old = load_predictor(args.old, device="cpu")
    new = load_predictor(args.new, device="cpu")
    rows = []
    for fam, (d, r) in sets.items():
        a, b = mae(old, d, r), mae(new, d, r)
        plane = float(np.abs(plane_udf(d.queries, d.patches) - d.udf).mean() / r)
        quad = float(np.abs(quadric_udf(d.queries, d.patches) - d.udf).mean() / r)
        rows.append(
            {
                "family": fam,
                "n": len(d),
                "old": a,
                "new": b,
                "change": b / a - 1,
                "plane": plane,
                "quadric": quad,
            }
        )
    print(
        f"old {args.old}\nnew {args.new}\nn {args.n} per family, seed {args.seed}, {time.time() - t0:.0f} s"
    )
    print("| family | old | new | change | plane fit | quadric fit |\n|---|---|---|---|---|---|")
    for x in rows:
        print(
            f"| {x['family']} | {x['old']:.4f} | {x['new']:.4f} | {100 * x['change']:+.1f} % "
            f"| {x['plane']:.4f} | {x['quadric']:.4f} |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
