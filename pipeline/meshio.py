"""Writing meshes: .ply (binary, float64 vertices), .obj and .glb, chosen by suffix.

Vertices stay float64 in PLY and OBJ so UTM-sized coordinates survive to the
millimetre; glTF stores float32 only (about 0.5 m steps at a northing of 5e6), so
a GLB of a georeferenced mesh should be written relative to an offset by the caller.

``vertex_values`` (one float per vertex, e.g. the distance of each vertex to the
nearest input point) is written as a ``float distance`` vertex property in PLY
and as vertex colours (:data:`DISTANCE_COLORMAP` from 0 to the values' 95th
percentile, :func:`value_colors`) in GLB; OBJ has no per-vertex attribute and
ignores it.
"""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = [
    "save_mesh",
    "value_colors",
    "DISTANCE_COLORMAP",
    "MESH_FORMATS",
    "MESH_SUFFIXES",
    "READABLE_MESH_SUFFIXES",
]

#: Mesh formats we write (CLI output, the service's ``formats``), and their suffixes.
MESH_FORMATS = ("ply", "obj", "glb")
MESH_SUFFIXES = tuple(f".{f}" for f in MESH_FORMATS)
#: Mesh files we read (GT meshes: CLI ``--gt``, evaluation suites, the service's
#: ``gt_mesh`` upload): what :func:`pipeline.metrics.load_gt` (trimesh) loads.
READABLE_MESH_SUFFIXES = (".obj", ".off", ".ply", ".stl", ".glb", ".gltf")
#: Colour stops (position 0..1, RGB 0..255) of per-vertex values in GLB: near
#: (blue) to far (red); the dashboard's legend uses the same stops.
DISTANCE_COLORMAP = (
    (0.0, (49, 54, 149)),
    (0.25, (69, 117, 180)),
    (0.5, (254, 224, 144)),
    (0.75, (244, 109, 67)),
    (1.0, (165, 0, 38)),
)


def save_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    path: str | os.PathLike,
    *,
    vertex_values: np.ndarray | None = None,
) -> None:
    """Write a triangle mesh; the format follows the suffix (.ply, .obj, .glb).

    The file is written to a temporary name beside ``path`` and renamed, so a
    failed or interrupted write never leaves a partial mesh under ``path``.

    Parameters
    ----------
    vertices : (v, 3) float
    faces : (f, 3) int
    path : path-like
        Ends in .ply, .obj or .glb (case-insensitive).
    vertex_values : (v,) float, optional
        PLY: a ``float distance`` vertex property; GLB: vertex colours
        (:func:`value_colors`); OBJ: ignored.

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
    values = None
    if vertex_values is not None:
        values = np.asarray(vertex_values, dtype=np.float64).reshape(-1)
        if len(values) != len(v):
            raise ValueError(f"{len(values)} vertex values for {len(v)} vertices")
    data = {".ply": _ply_bytes, ".obj": _obj_bytes, ".glb": _glb_bytes}[suffix](v, f, values)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def value_colors(values: np.ndarray) -> np.ndarray:
    """(v, 4) uint8 RGBA of ``values`` on :data:`DISTANCE_COLORMAP`, from 0 to
    their 95th percentile (above it: the last colour)."""
    x = np.asarray(values, dtype=np.float64)
    x = np.where(np.isfinite(x), x, 0.0)
    top = float(np.percentile(x, 95)) if len(x) else 0.0
    t = np.clip(x / top, 0.0, 1.0) if top > 0 else np.zeros_like(x)
    pos = np.array([p for p, _ in DISTANCE_COLORMAP])
    rgb = np.array([c for _, c in DISTANCE_COLORMAP], dtype=np.float64)
    out = np.empty((len(x), 4), dtype=np.uint8)
    for ch in range(3):
        out[:, ch] = np.round(np.interp(t, pos, rgb[:, ch])).astype(np.uint8)
    out[:, 3] = 255
    return out


def _ply_bytes(v: np.ndarray, f: np.ndarray, values: np.ndarray | None = None) -> bytes:
    extra = "property float distance\n" if values is not None else ""
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment geola reconstruction\n"
        f"element vertex {len(v)}\nproperty double x\nproperty double y\nproperty double z\n"
        f"{extra}element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    rec = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"] = 3
    rec["i"] = f
    if values is None:
        verts = v.astype("<f8").tobytes()
    else:
        vrec = np.empty(len(v), dtype=[("xyz", "<f8", (3,)), ("d", "<f4")])
        vrec["xyz"], vrec["d"] = v, values
        verts = vrec.tobytes()
    return header + verts + rec.tobytes()


def _obj_bytes(v: np.ndarray, f: np.ndarray, values: np.ndarray | None = None) -> bytes:
    buf = io.BytesIO()
    buf.write(b"# geola reconstruction\n")
    np.savetxt(buf, v, fmt="v %.10g %.10g %.10g")
    np.savetxt(buf, f + 1, fmt="f %d %d %d")
    return buf.getvalue()


def _glb_bytes(v: np.ndarray, f: np.ndarray, values: np.ndarray | None = None) -> bytes:
    import trimesh

    colors = value_colors(values) if values is not None else None
    mesh = trimesh.Trimesh(v, f, vertex_colors=colors, process=False)
    return trimesh.exchange.gltf.export_glb(trimesh.Scene(mesh))
