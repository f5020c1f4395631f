"""Writing meshes: .ply (binary, float64 vertices), .obj and .glb, chosen by suffix.

Vertices stay float64 in PLY and OBJ so UTM-sized coordinates survive to the
millimetre; glTF stores float32 only (about 0.5 m steps at a northing of 5e6), so
a GLB of a georeferenced mesh should be written relative to an offset by the caller.
"""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["save_mesh", "MESH_FORMATS", "MESH_SUFFIXES", "READABLE_MESH_SUFFIXES"]

#: Mesh formats we write (CLI output, the service's ``formats``), and their suffixes.
MESH_FORMATS = ("ply", "obj", "glb")
MESH_SUFFIXES = tuple(f".{f}" for f in MESH_FORMATS)
#: Mesh files we read (GT meshes: CLI ``--gt``, evaluation suites, the service's
#: ``gt_mesh`` upload): what :func:`pipeline.metrics.load_gt` (trimesh) loads.
READABLE_MESH_SUFFIXES = (".obj", ".off", ".ply", ".stl", ".glb", ".gltf")


def save_mesh(vertices: np.ndarray, faces: np.ndarray, path: str | os.PathLike) -> None:
    """Write a triangle mesh; the format follows the suffix (.ply, .obj, .glb).

    The file is written to a temporary name beside ``path`` and renamed, so a
    failed or interrupted write never leaves a partial mesh under ``path``.

    Parameters
    ----------
    vertices : (v, 3) float
    faces : (f, 3) int
    path : path-like
        Ends in .ply, .obj or .glb (case-insensitive).

    Raises
    ------
    ValueError
        Unknown suffix, or arrays of the wrong shape / out-of-range face ids.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ValueError(
            f"{path.name}: unknown mesh format {suffix or '(none)'!r}; use one of {', '.join(MESH_SUFFIXES)}"
        )
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"face indices out of range for {len(v)} vertices")
    data = {".ply": _ply_bytes, ".obj": _obj_bytes, ".glb": _glb_bytes}[suffix](v, f)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _ply_bytes(v: np.ndarray, f: np.ndarray) -> bytes:
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment geola reconstruction\n"
        f"element vertex {len(v)}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    rec = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"] = 3
    rec["i"] = f
    return header + v.astype("<f8").tobytes() + rec.tobytes()


def _obj_bytes(v: np.ndarray, f: np.ndarray) -> bytes:
    buf = io.BytesIO()
    buf.write(b"# geola reconstruction\n")
    np.savetxt(buf, v, fmt="v %.10g %.10g %.10g")
    np.savetxt(buf, f + 1, fmt="f %d %d %d")
    return buf.getvalue()


def _glb_bytes(v: np.ndarray, f: np.ndarray) -> bytes:
    import trimesh

    mesh = trimesh.Trimesh(v, f, process=False)
    return trimesh.exchange.gltf.export_glb(trimesh.Scene(mesh))
