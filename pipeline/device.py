"""Compute-device names: one rule for every stage that runs torch code.

The network (:mod:`pipeline.udf.infer`), the trainer and the extractor
(:mod:`pipeline.extract`) all resolve their device here, so a name one of them
accepts is never refused by another half-way through a run. ``check_device`` is
the torch-free syntax check the edges (CLI, API schema) use before any work.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch is imported lazily: the API validates without it
    import torch

__all__ = ["DEVICE_HELP", "check_device", "resolve_device"]

#: What users may write; the message of every refusal says so.
DEVICE_HELP = "'auto' (CUDA when present), 'cpu', 'cuda' or 'cuda:N'"
_NAME = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def check_device(device: object) -> str:
    """The normalised device name, or ValueError naming the accepted ones.

    Only syntax is checked (no torch import): whether CUDA is present is
    :func:`resolve_device`'s question, asked where the work runs.
    """
    if not isinstance(device, str) or not _NAME.match(device.strip().lower()):
        raise ValueError(f"unknown device {device!r}: use {DEVICE_HELP}")
    return device.strip().lower()


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """A torch device for ``device``: "auto" is CUDA when present, else CPU.

    Raises
    ------
    ValueError
        A name outside :data:`DEVICE_HELP`, or a CUDA device where none is present.
    """
    import torch

    if isinstance(device, torch.device):
        device = str(device)
    name = check_device(device)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r} requested but CUDA is not available")
        index = int(name.split(":")[1]) if ":" in name else 0
        if index >= torch.cuda.device_count():
            raise ValueError(
                f"device {device!r} requested but only {torch.cuda.device_count()} "
                "CUDA device(s) are present"
            )
    return torch.device(name)
