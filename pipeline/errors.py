"""Errors of a reconstruction that are the data's fault, not the code's.

:class:`pipeline.io.PointCloudError` (the file cannot be read) lives with the
readers; :class:`ReconstructionError` is raised by any later stage that finds
no surface, so callers (CLI exit code 1, a job's ``failed`` state) need only one.
"""

from __future__ import annotations

__all__ = ["ReconstructionError"]


class ReconstructionError(RuntimeError):
    """The cloud was read but no surface could be reconstructed from it."""
