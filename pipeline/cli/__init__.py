"""The ``geola`` command: one sub-command per module in this package."""

from __future__ import annotations

import argparse
import importlib
import sys

# Each entry is a module in ``pipeline.cli`` with ``add_parser(subparsers)``; the
# parser it adds sets ``func`` (args -> exit code). Modules are imported lazily by
# name so ``geola --help`` stays fast and a missing optional extra only breaks
# its own command.
COMMANDS: dict[str, str] = {
    "reconstruct": "Reconstruct a mesh from a point-cloud file.",
    "extract": "Extract a mesh from a UDF grid (.npy) with DCUDF.",
    "train": "Train the local-patch UDF network on synthetic patches.",
    "eval": "Run the evaluation suite (ours and peers) and write tables and plots.",
    "serve": "Start the local service stack (API, worker, and Redis/S3 if absent).",
    "keys": "Create, list or revoke the service's API keys.",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="geola",
        description="Surface reconstruction for LiDAR inspection scans (adaptive local UDF + DCUDF).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, summary in COMMANDS.items():
        try:
            module = importlib.import_module(f"pipeline.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith("pipeline.cli."):
                continue  # command not built yet
            # an optional extra is missing: show the command, fail on use
            p = sub.add_parser(name, help=summary + f" (unavailable: {exc.name} not installed)")
            p.set_defaults(func=lambda _a, e=exc: _missing(e))
            continue
        module.add_parser(sub, summary)
    return parser


def _missing(exc: ModuleNotFoundError) -> int:
    print(
        f"geola: this command needs the package {exc.name!r}; install the matching extra",
        file=sys.stderr,
    )
    return 2


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except OSError as exc:  # a file that vanished, a full disk, no permission: say so
        print(f"geola {args.command}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
