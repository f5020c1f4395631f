"""Conversion of reports to plain JSON: the one place numpy types become JSON.

Reports of plain runs, tiled runs and jobs are all built from numpy scalars,
arrays, paths and enums; :func:`jsonable` turns them into what ``json.dumps``
writes, with non-finite floats spelt as JSON allows (null, "inf", "-inf").
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["jsonable"]


def jsonable(obj: Any, *, nan: Any = None) -> Any:
    """Numpy scalars/arrays, enums and paths -> plain JSON types (recursively);
    infinities as "inf"/"-inf", NaN as ``nan`` (null by default; the evaluation
    records write "nan" and read it back)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v, nan=nan) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v, nan=nan) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist(), nan=nan)
    if isinstance(obj, np.generic):
        return jsonable(obj.item(), nan=nan)
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and not np.isfinite(obj):
        return nan if np.isnan(obj) else ("inf" if obj > 0 else "-inf")
    return obj
