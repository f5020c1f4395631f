"""``geola train``: train the local-patch UDF network on synthetic patches."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction, summary: str) -> None:
    p = subparsers.add_parser("train", help=summary, description=summary)
    p.add_argument(
        "--config",
        type=Path,
        help="JSON TrainConfig (keys of pipeline.udf.TrainConfig, "
        "'model' a preset name or dict, optional 'synthetic' block)",
    )
    p.add_argument(
        "--out", type=Path, required=True, help="run folder (checkpoints, config.json, best.pt)"
    )
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.ckpt")
    p.add_argument("--steps", type=int, help="override the config's steps")
    p.add_argument("--device", help="auto (default), cpu or cuda")
    p.add_argument("--threads", type=int, help="torch CPU threads (default from config: 1)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from pipeline.udf.config import TrainConfig
    from pipeline.udf.train import synthetic_from_dict, train

    raw: dict = {}
    if args.config:
        try:
            raw = json.loads(args.config.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            print(f"geola train: cannot read config {args.config}: {exc}", file=sys.stderr)
            return 2
    synth_raw = raw.pop("synthetic", None)
    for key in ("steps", "device", "threads"):
        if getattr(args, key) is not None:
            raw[key] = getattr(args, key)
    try:
        cfg = TrainConfig.from_dict(raw)
        synth = synthetic_from_dict(synth_raw)
    except (TypeError, ValueError) as exc:
        print(f"geola train: bad config: {exc}", file=sys.stderr)
        return 2
    bar = tqdm(total=cfg.steps, desc="train", unit="step", dynamic_ncols=True)

    def progress(step: int, stats: dict) -> None:
        bar.n = step
        bar.set_postfix(loss=f"{stats['loss']:.4f}", pool=stats["pool"], refresh=False)
        bar.refresh()

    result = train(
        cfg,
        args.out,
        resume=args.resume,
        synthetic=synth,
        progress=progress,
        log=lambda s: tqdm.write(s),
    )
    bar.close()
    print(json.dumps(result))
    return 0
