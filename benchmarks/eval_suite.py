"""Run the evaluation suite (``geola eval``) and print the summary tables.

Usage::

    .venv/bin/python benchmarks/eval_suite.py --suite dev [--resolution 128] [...]

Takes the same options as ``geola eval`` (see ``geola eval --help``); writes
``results/<suite>/`` and prints ``summary.md``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from pipeline.cli import main

if __name__ == "__main__":
    argv = sys.argv[1:]
    code = main(["eval", *argv])
    out = Path("results") / ("quick" if "--quick" in argv else "dev")
    if "--out" in argv:
        out = Path(argv[argv.index("--out") + 1])
    elif "--suite" in argv:
        out = Path("results") / argv[argv.index("--suite") + 1]
    if code == 0 and (out / "summary.md").exists():
        print((out / "summary.md").read_text())
    sys.exit(code)
