"""Small offscreen previews of meshes and clouds (matplotlib Agg, shaded point splats).

A splat renderer (dense surface samples, Lambert-shaded by the face normal,
drawn far to near) stays fast on meshes of 10^5-10^6 faces where
``plot_trisurf`` takes minutes, and keeps the PNGs small.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.metrics import sample_surface

#: View direction: azimuth and elevation in degrees.
VIEW = (35.0, 20.0)
SPLATS = 20_000


def _view_basis(azim: float, elev: float, up: str = "y") -> np.ndarray:
    """Rows: screen x, screen y, towards the viewer.

    ``up="y"`` follows the OBJ convention most GT meshes use; LiDAR scans are
    z-up.
    """
    a, e = np.radians(azim), np.radians(elev)
    if up == "y":
        towards = np.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)])
        up_vec = np.array([0.0, 1.0, 0.0])
    elif up == "z":
        towards = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        up_vec = np.array([0.0, 0.0, 1.0])
    else:
        raise ValueError(f"up must be 'y' or 'z', got {up!r}")
    right = np.cross(up_vec, towards)
    right /= np.linalg.norm(right)
    up = np.cross(towards, right)
    return np.stack([right, up, towards])


def _draw(ax, points: np.ndarray, normals: np.ndarray | None, *, frame, basis) -> None:
    scr = points @ basis.T
    if normals is None:
        shade = np.full(len(points), 0.35)
    else:
        light = basis[2] + 0.5 * basis[1]
        light /= np.linalg.norm(light)
        shade = 0.15 + 0.75 * np.abs(normals @ light)  # unsigned: UDF meshes have no orientation
    order = np.argsort(scr[:, 2])
    ax.scatter(
        scr[order, 0],
        scr[order, 1],
        c=shade[order],
        s=0.6,
        cmap="gray",
        vmin=0,
        vmax=1,
        linewidths=0,
        rasterized=True,
    )
    ax.set_xlim(*frame[0])
    ax.set_ylim(*frame[1])
    ax.set_aspect("equal")
    ax.axis("off")


def render_panels(
    panels: list[tuple[str, np.ndarray | None, np.ndarray | None]],
    path: str | Path,
    *,
    points: bool = False,
    limits: tuple[float, float] | None = None,
    panel_px: int = 200,
    up: str = "y",
) -> None:
    """Write one PNG with a row of panels (title, vertices, faces).

    A panel with ``faces=None`` is drawn as a point cloud; ``vertices=None`` as
    "failed". All panels share one frame so sizes compare: ``limits`` in
    screen units, or (default) the extent of the first drawable panel.
    """
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    drawn = []
    for title, v, f in panels:
        if v is None or len(v) == 0 or (f is not None and len(f) == 0):
            drawn.append((title, None, None))
        elif f is None:
            v = np.asarray(v, dtype=np.float64)
            sel = rng.choice(len(v), size=min(SPLATS, len(v)), replace=False)
            drawn.append((title, v[sel], None))
        else:
            p, n = sample_surface(v, f, SPLATS, seed=0)
            drawn.append((title, p, n))
    basis = _view_basis(*VIEW, up=up)
    if limits is None:
        ref = next((p for _, p, _ in drawn if p is not None), np.zeros((1, 3)))
        scr = ref @ basis.T
        lo, hi = scr[:, :2].min(axis=0), scr[:, :2].max(axis=0)
        centre, half = (lo + hi) / 2, 0.53 * float((hi - lo).max() + 1e-9)
        frame = ((centre[0] - half, centre[0] + half), (centre[1] - half, centre[1] + half))
    else:
        frame = (tuple(limits), tuple(limits))
    dpi = 100
    fig, axes = plt.subplots(
        1, len(drawn), figsize=(panel_px * len(drawn) / dpi, (panel_px + 24) / dpi), dpi=dpi
    )
    axes = np.atleast_1d(axes)
    for ax, (title, p, n) in zip(axes, drawn, strict=True):
        ax.set_title(title, fontsize=7)
        if p is None:
            ax.text(0.5, 0.5, "failed", ha="center", va="center", transform=ax.transAxes)
            ax.axis("off")
        else:
            _draw(ax, p, None if points else n, frame=frame, basis=basis)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.9, wspace=0.02)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    _shrink_png(path)


def _shrink_png(path: str | Path) -> None:
    """Re-save as 8-bit greyscale: the previews are grey anyway and the repo stays light."""
    from PIL import Image

    with Image.open(path) as im:
        grey = im.convert("L")
    grey.save(path, optimize=True)
