"""Batched inference of the local-patch UDF network in world units."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..device import resolve_device
from .checkpoint import DEFAULT_WEIGHTS, load_weights, sha256
from .model import LocalUDFNet, count_params, flops_per_query, normalise_patches


class UDFPredictor:
    """Predicts the unsigned distance of queries from their K-point patches.

    Each patch is normalised on its own (centroid of ``{q} + points``, farthest at
    distance 1), run through the network and scaled back, so inputs and outputs
    are in world units and a value never depends on the other queries of a call.

    Attributes
    ----------
    info : dict
        ``name``, ``params``, ``flops_per_query``, ``weights`` (path), ``sha256``,
        ``device``, ``chunk``, ``k``; recorded in reconstruction reports.
    """

    def __init__(
        self,
        model: LocalUDFNet,
        *,
        device: str | torch.device = "auto",
        chunk: int | None = None,
        precision: str = "fp32",
        info: dict[str, Any] | None = None,
    ) -> None:
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be 'fp32' or 'bf16', got {precision!r}")
        if chunk is not None and chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}")
        self.device = resolve_device(device) if isinstance(device, str) else device
        self.model = model.to(self.device).eval()
        # None: per call, 16384 on CUDA; on CPU 512 with one torch thread (keeps the
        # (chunk * K, width) activations in cache) and 8192 with more (small chunks
        # then spend their time in thread sync: 512 -> 8192 was 512 -> 1968 q/s on
        # the loaded 2-core machine, benchmarks/bench_udf.py)
        self.chunk = chunk
        self.precision = precision
        self.k = model.config.k
        self.info: dict[str, Any] = {
            "name": "untitled",
            "params": count_params(model),
            "flops_per_query": flops_per_query(model.config),
            "weights": None,
            "sha256": None,
            **(info or {}),
            "device": str(self.device),
            "chunk": chunk or "auto",
            "precision": precision,
            "k": self.k,
        }

    def _auto_chunk(self) -> int:
        if self.device.type == "cuda":
            return 16384
        return 512 if torch.get_num_threads() == 1 else 8192

    def predict(
        self,
        queries: np.ndarray,
        patches: np.ndarray,
        *,
        progress: Callable[[float], None] | None = None,
    ) -> np.ndarray:
        """UDF at each query, in the world units of the inputs.

        Parameters
        ----------
        queries : (m, 3) float32
        patches : (m, K, 3) float32
            The K points of each query's patch (neighbours within r, resampled).
        progress : callable(fraction), optional
            Called after each chunk with the fraction done; may raise to abort.

        Returns
        -------
        (m,) float32
        """
        q = np.ascontiguousarray(queries, dtype=np.float32)
        p = np.ascontiguousarray(patches, dtype=np.float32)
        if q.ndim != 2 or q.shape[1] != 3:
            raise ValueError(f"queries must be (m, 3), got {q.shape}")
        if p.ndim != 3 or p.shape[1:] != (self.k, 3) or p.shape[0] != q.shape[0]:
            raise ValueError(
                f"patches must be (m, {self.k}, 3) with m = {q.shape[0]}, got {p.shape}"
            )
        m = q.shape[0]
        out = np.empty(m, dtype=np.float32)
        chunk = self.chunk or self._auto_chunk()
        autocast = torch.autocast(
            self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16"
        )
        with torch.inference_mode(), autocast:
            for start in range(0, m, chunk):
                stop = min(start + chunk, m)
                qt = torch.from_numpy(q[start:stop]).to(self.device)
                pt = torch.from_numpy(p[start:stop]).to(self.device)
                qn, pn, scale = normalise_patches(qt, pt)
                u = self.model(qn, pn) * scale
                out[start:stop] = u.float().cpu().numpy()
                if progress is not None:
                    progress(stop / m)
        if m == 0 and progress is not None:
            progress(1.0)
        return out


def load_predictor(
    weights: str | Path | None = None,
    *,
    device: str = "auto",
    chunk: int | None = None,
    precision: str = "fp32",
) -> UDFPredictor:
    """The predictor for a weights file; ``None`` loads the shipped checkpoint.

    Parameters
    ----------
    weights : path, optional
        A file written by :func:`pipeline.udf.checkpoint.save_weights` or a training
        checkpoint (``step-*.ckpt``).
    device : str
        ``"auto"`` (CUDA when present, else CPU), ``"cpu"`` or ``"cuda[:i]"``.
    chunk : int
        Queries per forward pass; default: 16384 on CUDA, on CPU 512 with one torch
        thread (cache-sized) and 8192 with more.
    precision : {"fp32", "bf16"}
        ``"bf16"`` runs the matrix products under bfloat16 autocast (faster on CPUs
        with bf16 units; the normalisation and the geometric fits stay fp32).
        Its accuracy cost is in ``benchmarks/bench_udf.py``.
    """
    path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
    model, meta = load_weights(path)
    info = {
        "name": meta["name"],
        "weights": str(path),
        "sha256": sha256(path),
        "trained": meta.get("meta", {}),
    }
    return UDFPredictor(model, device=device, chunk=chunk, precision=precision, info=info)
