"""Where the shared development data lives (used by path, never copied)."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _find_shared() -> Path:
    candidates = [os.environ.get("GEOLA_SHARED", ""), REPO.parent / "shared", "/work/shared"]
    for c in candidates:
        if c and (Path(c) / "data").is_dir():
            return Path(c)
    raise RuntimeError(
        "shared data not found: set GEOLA_SHARED to the folder holding data/meshes and data/scans"
    )


SHARED = _find_shared()
MESHES = SHARED / "data" / "meshes"
SCANS = SHARED / "data" / "scans"
EXAMPLE = REPO / "examples" / "angle_pipe.ply"
