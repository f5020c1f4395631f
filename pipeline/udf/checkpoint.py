"""Reading and writing the weights file the predictor ships with (and training checkpoints)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch

from .config import ModelConfig
from .model import LocalUDFNet

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "losf_lidar4.pt"
FORMAT = "geola-udf-1"


def sha256(path: str | Path) -> str:
    """Hex digest of a file, recorded in reports so a result names the exact weights."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_weights(
    model: LocalUDFNet, path: str | Path, *, name: str, meta: dict[str, Any] | None = None
) -> Path:
    """Write the weights only (fp32) with the model config, plus ``<stem>.json`` beside them."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        k: v.detach().to("cpu", torch.float32).contiguous() for k, v in model.state_dict().items()
    }
    blob = {
        "format": FORMAT,
        "name": name,
        "model": model.config.to_dict(),
        "state_dict": state,
        "meta": meta or {},
    }
    torch.save(blob, path)
    side = {
        "name": name,
        "model": model.config.to_dict(),
        "meta": meta or {},
        "sha256": sha256(path),
    }
    path.with_suffix(".json").write_text(json.dumps(side, indent=2) + "\n")
    return path


def load_weights(path: str | Path) -> tuple[LocalUDFNet, dict[str, Any]]:
    """Build the network a weights file (or a training checkpoint) describes.

    Raises
    ------
    FileNotFoundError
        The file does not exist.
    ValueError
        The file is not a geola UDF weights file or training checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"UDF weights not found: {path}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle or zip errors: say which file
        raise ValueError(f"{path}: not a readable torch weights file ({exc})") from exc
    if not isinstance(blob, dict):
        raise ValueError(f"{path}: expected a dict, got {type(blob).__name__}")
    if blob.get("format") == FORMAT:
        cfg, state = blob["model"], blob["state_dict"]
        name, meta = blob.get("name", path.stem), blob.get("meta", {})
    elif "weights" in blob and "config" in blob:  # a training checkpoint
        cfg, state = blob["config"]["model"], blob["weights"]
        name, meta = blob["config"].get("name", path.stem), {"step": blob.get("step")}
    else:
        raise ValueError(f"{path}: not a geola UDF weights file (no 'format' or 'weights' key)")
    # files from before these options had none of them
    cfg = {"geo_features": False, "geo_skip": False, "out_beta": 1.0, **cfg}
    model = LocalUDFNet(ModelConfig.from_dict(cfg))
    model.load_state_dict({k: v.float() for k, v in state.items()})
    model.eval()
    return model, {"name": name, "meta": meta}
