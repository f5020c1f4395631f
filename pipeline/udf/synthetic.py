"""Synthetic local patches with exact unsigned distances, for training and testing the network.

Families (LoSF-UDF's, plus what real scans need), each a union of one or two
height-field *sheets* ``z = f(x, y)`` in their own frames, cut to a domain:

- ``smooth``: quadrics ``z = (k1 x^2 + k2 y^2) / 2``, ``k1, k2 ~ U(-30, 40)`` (world
  units at ``r = 0.05``);
- ``sharp``: ``z = -s g(x, y)``, ``s ~ U(0.2, 5)``, with ``g`` a crease
  ``|k x - y| / sqrt(1 + k^2)``, a cone ``sqrt(x^2 + y^2)``, a corner
  ``max(|x|, |y|)`` or a saddle-like corner ``|x| - |y|`` (convex along x, concave
  along y); queries on both sides (the reference samples the convex side only);
- ``boundary``: a quadric or plane cut by a line or a circle passing within
  0.7 r of the patch centre (an open boundary);
- ``two_sheet``: two close sheets, parallel (gap ``0.1 r .. 1 r``) or crossing
  (angle 15-90 degrees), the layer-mixing case.

LiDAR-like families (issue 13/14), scenes of closed-form primitives sampled by a
simulated scanner (first hits of rays in rows: rings about the ground normal or
lines, spacing across the rows 3-10x the spacing along them, sensor 4-40 r away
so density and range noise vary within a patch, a second scan on 35 %):

- ``scan_lines``: a plane (60 %) or a quadric (``k ~ U(-20, 20)``) scanned;
- ``thin``: tubes 1-3 along-line spacings across: a pole or wire alone (any
  direction), a pipe or wire above the ground, a pole standing on it, a railing;
- ``ground_object``: the ground with a box edge or corner (height 0.3-3 r) or a
  wide cylinder (radius 0.3-3 r) standing on it;
- ``noisy_sheets``: the four sheet families with noise sigma ~ U(0.1, 0.35) r.

Range noise along the rays, sigma ~ U(0, 0.35) r at the centre's range on 60 %
of the scans, growing with the range; occlusion holes (no returns in a ball of
radius 0.15-0.5 r near the centre) on 30 %: the surface stays (it was only not
seen), so the target there is still the distance to it. The default mixture is
still the four sheet families; :data:`LIDAR_MIX` adds the new ones at 35 %.

The ground truth is the distance to the *clean* surface (noise and outliers are
applied to the points only), found per sheet by a coarse grid over the domain
(spacing r/16) and 10 levels (two moves each) of 3 x 3 local refinement in the parameter plane
(final step r/16384). It only ever accepts improvements, so it never
under-estimates the distance, and it matches closed forms (plane, cone,
half-plane, parallel planes) to < 1e-4 r (``tests/pipeline/udf/test_synthetic.py``),
two orders of magnitude below the network's error.

Patches are built as the pipeline builds them: points within r of the query,
a random or farthest-point subsample to K when there are more, padding with
the centroid or with duplicated points when fewer; then a uniform random
rotation (SO(3), from scipy) of the query and its patch.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

SHEET_FAMILIES: tuple[str, ...] = ("smooth", "sharp", "boundary", "two_sheet")
#: scanned (ray-cast) scenes, and the sheet families under heavy noise
LIDAR_FAMILIES: tuple[str, ...] = ("scan_lines", "thin", "ground_object", "noisy_sheets")
FAMILIES: tuple[str, ...] = SHEET_FAMILIES + LIDAR_FAMILIES
#: the held-out test sets (:func:`heldout_config`): every family and two harder variants
HELDOUT_FAMILIES: tuple[str, ...] = (*FAMILIES, "noisy", "wide_gap")
#: the training mixture of ``weights/losf_lidar.config.json``: the old families at 65 %, the new at 35 %
LIDAR_MIX: dict[str, float] = {
    "smooth": 0.195,
    "sharp": 0.195,
    "boundary": 0.13,
    "two_sheet": 0.13,
    "scan_lines": 0.09,
    "thin": 0.09,
    "ground_object": 0.09,
    "noisy_sheets": 0.08,
}
SHARP_KINDS: tuple[str, ...] = ("crease", "cone", "corner", "saddle")


#: the simulated scanner of the LiDAR families (lengths in units of r)
SCAN_DEFAULTS: dict[str, Any] = {
    "n_in": (16.0, 1000.0),  # log-uniform points per pi r^2 of surface facing the sensor
    "ratio": (3.0, 10.0),  # spacing across scan lines / along them
    "range": (4.0, 40.0),  # log-uniform sensor distance: density and noise vary within a patch
    "rings_p": 0.5,  # spinning about the ground normal (rings), else a line scanner
    "two_views_p": 0.35,  # a second scan from elsewhere (overlapping strips, both sides)
    "noise_p": 0.6,  # range noise along the rays, sigma ~ U(0, noise_max) r at the centre's range
    "noise_max": 0.35,
    "hole_p": 0.3,  # an occlusion hole: no returns in a ball of radius U(hole_r) r near the centre
    "hole_r": (0.15, 0.5),
}


@dataclass
class SyntheticConfig:
    """Distribution of the synthetic patches. Lengths in units of ``r`` unless noted."""

    r: float = 0.05  # world patch radius (LoSF's training radius)
    k: int = 128
    families: dict[str, float] = field(
        default_factory=lambda: {"smooth": 0.3, "sharp": 0.3, "boundary": 0.2, "two_sheet": 0.2}
    )
    n_in: tuple[float, float] = (12.0, 800.0)  # log-uniform target points in the r-ball
    noise_p: float = 0.5  # fraction of surfaces with Gaussian noise
    noise_max: float = 0.1  # sigma ~ U(0, noise_max) r
    noise_min: float = 0.0
    outlier_p: float = 0.2
    outlier_max: float = 0.1  # fraction of the K points replaced by uniform points in the ball
    nonuniform_p: float = 0.5  # density gradient or scan-line stripes
    fps_p: float = 0.5  # farthest-point (else random) subsample when > K neighbours
    centroid_pad_p: float = 0.5  # centroid (else duplicate) padding when < K neighbours
    min_points: int = 8  # fewer neighbours: the pipeline drops the query
    queries_per_surface: int = 4
    heavy_noise: tuple[float, float] = (0.1, 0.35)  # ``noisy_sheets``: sigma ~ U(lo, hi) r
    # the sheet families ``noisy_sheets`` draws its geometry from: heavy noise on two
    # sheets closer than the noise teaches the field to merge them (``two_sheet`` lost
    # 2.4 % in the lidar2 fine-tune), so a run may leave ``two_sheet`` out
    heavy_noise_bases: tuple[str, ...] = SHEET_FAMILIES
    # ``two_sheet``'s parallel gap ~ log-U(lo, hi) r. Sheets farther apart than r put
    # two partial discs in a mid-plane query's patch; without them in training the
    # heavy-noise family taught the field to read that as one thick noisy sheet
    # (losf_lidar3 closed a sparse 1.5 r thin plate, docs/udf.md)
    two_sheet_gap: tuple[float, float] = (0.1, 1.0)
    scan: dict[str, Any] = field(default_factory=lambda: dict(SCAN_DEFAULTS))  # scanned families

    def __post_init__(self) -> None:
        unknown = set(self.heavy_noise_bases) - set(SHEET_FAMILIES)
        if unknown:
            raise ValueError(f"heavy_noise_bases: {sorted(unknown)} are not sheet families")
        lo, hi = self.two_sheet_gap
        if not 0.0 < lo <= hi <= 3.0:
            raise ValueError(f"two_sheet_gap: need 0 < lo <= hi <= 3 (units of r), got {lo}, {hi}")


@dataclass
class PatchSet:
    """A batch of patches with their ground truth.

    Attributes
    ----------
    queries : (n, 3) float32
    patches : (n, K, 3) float32
    udf : (n,) float32
        Exact distance from the query to the clean surface, world units.
    family : (n,) int8
        Index into :data:`FAMILIES`.
    noise : (n,) float32
        Noise sigma in units of r.
    n_neighbours : (n,) int32
        Points within r before resampling to K.
    """

    queries: np.ndarray
    patches: np.ndarray
    udf: np.ndarray
    family: np.ndarray
    noise: np.ndarray
    n_neighbours: np.ndarray

    def __len__(self) -> int:
        return len(self.udf)

    @staticmethod
    def concat(parts: list[PatchSet]) -> PatchSet:
        return PatchSet(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))

    def take(self, idx: np.ndarray | slice) -> PatchSet:
        return PatchSet(*(getattr(self, f)[idx] for f in _FIELDS))


_FIELDS = ("queries", "patches", "udf", "family", "noise", "n_neighbours")


# ----------------------------------------------------------------------------- sheets
@dataclass
class _Sheets:
    """``n`` surfaces of ``s`` sheets each, all of one height-function kind per sheet slot."""

    kinds: list[str]  # per sheet slot
    params: np.ndarray  # (n, s, 3) per-kind parameters
    rot: np.ndarray  # (n, s, 3, 3) local-to-world rotation of each sheet
    shift: np.ndarray  # (n, s, 3) local origin in world coordinates
    radius: float  # domain disk radius in the local plane (world units)
    cut: np.ndarray  # (n, s, 5): type (0 none, 1 line, 2 circle), a, b, c, keep-sign


def _height(kind: str, prm: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``f(x, y)`` for one kind; ``prm`` broadcasts against ``x`` (parameters on the last axis)."""
    p0, p1 = prm[..., 0], prm[..., 1]
    if kind == "quadric":
        return 0.5 * (p0 * x * x + p1 * y * y)
    if kind == "crease":
        return -p0 * np.abs(p1 * x - y) / np.sqrt(1.0 + p1 * p1)
    if kind == "cone":
        return -p0 * np.sqrt(x * x + y * y)
    if kind == "corner":
        return -p0 * np.maximum(np.abs(x), np.abs(y))
    if kind == "saddle":
        return p0 * (np.abs(x) - np.abs(y))
    raise ValueError(f"unknown sheet kind {kind!r}")


def _inside(sheets: _Sheets, j: int, x: np.ndarray, y: np.ndarray, pad: int) -> np.ndarray:
    """Whether local (x, y) of sheet ``j`` lies in its domain; ``pad`` extra axes after n."""
    cut = sheets.cut[:, j].reshape((-1,) + (1,) * pad + (5,))
    ok = x * x + y * y <= sheets.radius**2
    typ, a, b, c, sgn = (cut[..., i] for i in range(5))
    line = (a * x + b * y - c) * sgn <= 0
    circ = ((x - a) ** 2 + (y - b) ** 2 - c * c) * sgn <= 0
    return ok & np.where(typ == 1, line, True) & np.where(typ == 2, circ, True)


def _to_local(sheets: _Sheets, j: int, pts: np.ndarray) -> np.ndarray:
    """World (n, ..., 3) -> local frame of sheet ``j``."""
    rot, shift = sheets.rot[:, j], sheets.shift[:, j]
    extra = pts.ndim - 2
    sh = shift.reshape((-1,) + (1,) * extra + (3,))
    return np.einsum("n...i,nij->n...j", pts - sh, rot)  # R^T (p - t)


def _to_world(sheets: _Sheets, j: int, loc: np.ndarray) -> np.ndarray:
    rot, shift = sheets.rot[:, j], sheets.shift[:, j]
    extra = loc.ndim - 2
    return np.einsum("nij,n...j->n...i", rot, loc) + shift.reshape((-1,) + (1,) * extra + (3,))


_COARSE_STEP = 1.0 / 16.0  # in units of r
_LEVELS = 10


def _coarse_grid(radius: float, r: float) -> np.ndarray:
    h = _COARSE_STEP * r
    t = np.arange(-radius, radius + h / 2, h)
    gx, gy = np.meshgrid(t, t, indexing="ij")
    keep = gx**2 + gy**2 <= radius**2 + 1e-12
    return np.stack([gx[keep], gy[keep]], axis=-1)  # (g, 2)


def surface_distance(sheets: _Sheets, queries: np.ndarray, r: float) -> np.ndarray:
    """Exact (to < 1e-4 r) distance from world queries (n, m, 3) to the clean surfaces.

    Per sheet: nearest point of a coarse grid in the parameter plane, then ten
    3 x 3 refinements halving the step; a candidate replaces the current foot
    point only when it lies in the domain and is closer.
    """
    n, m, _ = queries.shape
    grid = _coarse_grid(sheets.radius, r)
    best = np.full((n, m), np.inf)
    offs = np.stack(np.meshgrid([-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0], indexing="ij"), -1).reshape(
        9, 2
    )
    for j, kind in enumerate(sheets.kinds):
        ql = _to_local(sheets, j, queries)  # (n, m, 3)
        prm = sheets.params[:, j][:, None, :]
        gz = _height(kind, prm, grid[None, :, 0], grid[None, :, 1])  # (n, g)
        ok = _inside(sheets, j, grid[None, :, 0], grid[None, :, 1], pad=1)
        gp = np.concatenate([np.broadcast_to(grid, gz.shape + (2,)), gz[..., None]], -1)
        d2 = ((ql[:, :, None, :] - gp[:, None, :, :]) ** 2).sum(-1)  # (n, m, g)
        d2 = np.where(ok[:, None, :], d2, np.inf)
        arg = d2.argmin(-1)
        cur = np.take_along_axis(d2, arg[..., None], -1)[..., 0]
        uv = grid[arg]  # (n, m, 2)
        step = _COARSE_STEP * r
        prm4 = sheets.params[:, j][:, None, None, :]
        for level in range(2 * _LEVELS):
            if level % 2 == 0:  # two moves per step size: narrow valleys need them
                step *= 0.5
            cand = uv[:, :, None, :] + step * offs  # (n, m, 9, 2)
            cz = _height(kind, prm4, cand[..., 0], cand[..., 1])
            cok = _inside(sheets, j, cand[..., 0], cand[..., 1], pad=2)
            cd2 = ((ql[:, :, None, :2] - cand) ** 2).sum(-1) + (ql[:, :, None, 2] - cz) ** 2
            cd2 = np.where(cok, cd2, np.inf)
            a = cd2.argmin(-1)
            cbest = np.take_along_axis(cd2, a[..., None], -1)[..., 0]
            better = cbest < cur
            uv = np.where(
                better[..., None], np.take_along_axis(cand, a[..., None, None], 2)[:, :, 0], uv
            )
            cur = np.where(better, cbest, cur)
        best = np.minimum(best, cur)
    return np.sqrt(best)


def _sample_points(
    sheets: _Sheets, rng: np.random.Generator, n_in: np.ndarray, cfg: SyntheticConfig, n_cand: int
) -> tuple[np.ndarray, np.ndarray]:
    """Points on the sheets (n, s * n_cand, 3) world and a validity mask, area density set by ``n_in``.

    Candidates are uniform in each sheet's parameter disk and kept with a
    probability proportional to the area element, so the density per unit area
    is ``n_in / (pi r^2)`` (capped where the surface is too steep), times an
    optional density gradient or scan-line stripe pattern.
    """
    n = sheets.params.shape[0]
    r, R = cfg.r, sheets.radius
    pts, masks = [], []
    lam_xy = n_cand / (np.pi * R * R)  # candidate density in the plane
    rho = n_in / (np.pi * r * r)  # wanted density per unit area, (n,)
    for j, kind in enumerate(sheets.kinds):
        rad = R * np.sqrt(rng.random((n, n_cand)))
        ang = rng.random((n, n_cand)) * 2 * np.pi
        x, y = rad * np.cos(ang), rad * np.sin(ang)
        prm = sheets.params[:, j][:, None, :]
        z = _height(kind, prm, x, y)
        e = 1e-6
        fx = (_height(kind, prm, x + e, y) - _height(kind, prm, x - e, y)) / (2 * e)
        fy = (_height(kind, prm, x, y + e) - _height(kind, prm, x, y - e)) / (2 * e)
        jac = np.sqrt(1 + fx * fx + fy * fy)
        p_keep = rho[:, None] * jac / lam_xy
        # non-uniform density: gradient exp(beta u.x / r) or stripes along u
        u_ang = rng.random(n)[:, None] * 2 * np.pi
        proj = (np.cos(u_ang) * x + np.sin(u_ang) * y) / r
        mode = rng.random(n)[:, None]
        nonu = rng.random(n)[:, None] < cfg.nonuniform_p
        beta = rng.uniform(0.5, 2.0, n)[:, None]
        grad = np.exp(beta * proj - beta)  # <= 1 inside the ball around the centre-ish
        pitch = rng.uniform(0.1, 0.5, n)[:, None]
        duty = rng.uniform(0.25, 0.7, n)[:, None]
        stripe = (np.mod(proj / pitch, 1.0) < duty) / duty
        factor = np.where(nonu & (mode < 0.5), grad * np.e**0.5, 1.0)
        factor = np.where(nonu & (mode >= 0.5), stripe, factor)
        keep = rng.random((n, n_cand)) < p_keep * factor
        keep &= _inside(sheets, j, x, y, pad=1)
        loc = np.stack([x, y, z], -1)
        pts.append(_to_world(sheets, j, loc))
        masks.append(keep)
    return np.concatenate(pts, 1), np.concatenate(masks, 1)


def _make_sheets(
    family: str, n: int, rng: np.random.Generator, cfg: SyntheticConfig
) -> tuple[list[_Sheets], np.ndarray]:
    """Surfaces of one family, split by sheet kind; and the centre of each surface (n, 3)."""
    r = cfg.r
    eye = np.broadcast_to(np.eye(3), (n, 1, 3, 3)).copy()
    zero = np.zeros((n, 1, 3))
    nocut = np.zeros((n, 1, 5))
    centre = np.zeros((n, 3))
    out: list[tuple[np.ndarray, _Sheets]] = []
    if family == "smooth":
        prm = np.zeros((n, 1, 3))
        prm[:, 0, :2] = rng.uniform(-30, 40, (n, 2))
        flat = rng.random(n) < 0.1
        prm[flat, 0, :2] = 0.0
        out.append((np.arange(n), _Sheets(["quadric"], prm, eye, zero, 2 * r, nocut)))
    elif family == "sharp":
        which = rng.integers(0, len(SHARP_KINDS), n)
        prm = np.zeros((n, 1, 3))
        prm[:, 0, 0] = rng.uniform(0.2, 5.0, n)
        prm[:, 0, 1] = rng.uniform(1e-4, 1.0, n)
        for i, kind in enumerate(SHARP_KINDS):
            idx = np.flatnonzero(which == i)
            out.append((idx, _Sheets([kind], prm[idx], eye[idx], zero[idx], 2 * r, nocut[idx])))
    elif family == "boundary":
        prm = np.zeros((n, 1, 3))
        prm[:, 0, :2] = rng.uniform(-20, 30, (n, 2))
        prm[rng.random(n) < 0.3, 0, :2] = 0.0
        cut = np.zeros((n, 1, 5))
        ang = rng.random(n) * 2 * np.pi
        off = rng.uniform(-0.7, 0.7, n) * r
        line = rng.random(n) < 0.6
        rc = rng.uniform(0.5, 2.0, n) * r
        cdist = rc + off
        cut[:, 0, 0] = np.where(line, 1, 2)
        cut[:, 0, 1] = np.where(line, np.cos(ang), cdist * np.cos(ang))
        cut[:, 0, 2] = np.where(line, np.sin(ang), cdist * np.sin(ang))
        cut[:, 0, 3] = np.where(line, off, rc)
        cut[:, 0, 4] = np.where(rng.random(n) < 0.5, 1.0, -1.0)
        out.append((np.arange(n), _Sheets(["quadric"], prm, eye, zero, 2 * r, cut)))
    elif family == "two_sheet":
        prm = np.zeros((n, 2, 3))
        prm[:, :, :2] = rng.uniform(-12, 12, (n, 2, 2))
        prm[rng.random(n) < 0.4, :, :2] = 0.0
        rot = np.broadcast_to(np.eye(3), (n, 2, 3, 3)).copy()
        shift = np.zeros((n, 2, 3))
        crossing = rng.random(n) < 0.4
        gap = r * np.exp(rng.uniform(*np.log(cfg.two_sheet_gap), n))
        theta = np.radians(rng.uniform(15, 90, n))
        tilt = np.radians(rng.uniform(0, 8, n))  # parallel sheets: nearly
        a = np.where(crossing, theta, tilt)
        c, s = np.cos(a), np.sin(a)
        rot[:, 1, 1, 1], rot[:, 1, 1, 2], rot[:, 1, 2, 1], rot[:, 1, 2, 2] = c, -s, s, c
        shift[:, 1, 2] = np.where(crossing, rng.uniform(-0.3, 0.3, n) * r, gap)
        centre[:, 2] = np.where(crossing, 0.0, gap / 2)
        cut = np.zeros((n, 2, 5))
        out.append((np.arange(n), _Sheets(["quadric", "quadric"], prm, rot, shift, 3 * r, cut)))
    else:
        raise ValueError(f"unknown family {family!r}; allowed: {FAMILIES}")
    return out, centre


# ----------------------------------------------------------------------------- patches
def _farthest_point_subsample(
    pts: np.ndarray, valid: np.ndarray, k: int, rng: np.random.Generator
) -> np.ndarray:
    """Indices (b, k) of a farthest-point subsample of the valid points of each row (>= k valid)."""
    b, n, _ = pts.shape
    idx = np.empty((b, k), dtype=np.int64)
    first = np.argmax(valid * rng.random((b, n)), axis=1)
    idx[:, 0] = first
    d = np.where(valid, np.inf, -np.inf)
    rows = np.arange(b)
    last = pts[rows, first]
    for i in range(1, k):
        d = np.minimum(d, ((pts - last[:, None]) ** 2).sum(-1))
        nxt = d.argmax(1)
        idx[:, i] = nxt
        last = pts[rows, nxt]
    return idx


def resample_patch(
    points: np.ndarray,
    valid: np.ndarray,
    rng: np.random.Generator,
    *,
    k: int = 128,
    fps: np.ndarray | None = None,
    centroid_pad: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Resample each row's valid points to exactly ``k``, as the pipeline does.

    More than ``k``: random subset, or farthest-point subsample (of a random
    subset of ``4 k``) where ``fps``; fewer: the rest filled with the centroid of
    the valid points where ``centroid_pad``, else with random duplicates.

    Parameters
    ----------
    points : (b, n, 3) float
    valid : (b, n) bool
        At least one valid point per row.
    fps, centroid_pad : (b,) bool, optional
        Per-row choice (default: random subset, duplicate padding).

    Returns
    -------
    patches : (b, k, 3) float
    count : (b,) int
        Valid points of each row before resampling.
    """
    b, n, _ = points.shape
    count = valid.sum(1)
    if np.any(count == 0):
        raise ValueError("every row needs at least one valid point")
    fps = np.zeros(b, bool) if fps is None else fps
    centroid_pad = np.zeros(b, bool) if centroid_pad is None else centroid_pad
    keys = np.where(valid, rng.random((b, n)), np.inf)
    pre = min(n, 4 * k)
    order = np.argsort(keys, axis=1)[:, :pre]  # random order, valid first
    pts = np.take_along_axis(points, order[..., None], 1)
    out = pts[:, :k].copy() if pre >= k else np.concatenate([pts, np.zeros((b, k - pre, 3))], 1)
    rows = np.flatnonzero(fps & (count > k))
    if rows.size:
        pv = np.arange(pre)[None, :] < count[rows, None]
        sel = _farthest_point_subsample(pts[rows], pv, k, rng)
        out[rows] = np.take_along_axis(pts[rows], sel[..., None], 1)
    short = count < k
    if np.any(short):
        slot = np.arange(k)[None, :]
        cnt = np.minimum(count, pre)[:, None]
        centre = np.where((np.arange(pre)[None, :] < cnt)[..., None], pts, 0).sum(1) / cnt  # (b, 3)
        dup_idx = (rng.random((b, k)) * cnt).astype(np.int64)
        dup = np.take_along_axis(pts, dup_idx[..., None], 1)
        fill = np.where(centroid_pad[:, None, None], centre[:, None, :], dup)
        out = np.where((slot >= cnt)[..., None], fill, out)
    return out, count


def generate(
    n: int, *, seed: int = 0, config: SyntheticConfig | None = None, family: str | None = None
) -> PatchSet:
    """``n`` patches with exact UDFs, deterministic from ``seed``.

    Parameters
    ----------
    n : int
    seed : int
    config : SyntheticConfig, optional
    family : str, optional
        Only this family (one of :data:`FAMILIES`); default: the config's mixture.
    """
    cfg = config or SyntheticConfig()
    if family is not None and family not in FAMILIES:
        raise ValueError(f"unknown family {family!r}; allowed: {FAMILIES}")
    rng = np.random.default_rng(seed)
    names = [family] if family else list(cfg.families)
    weights = np.array([1.0] if family else [cfg.families[f] for f in names], float)
    weights /= weights.sum()
    parts: list[PatchSet] = []
    have = 0
    while have < n:
        need = n - have
        counts = rng.multinomial(max(64, int(need * 1.3)), weights)
        for name, c in zip(names, counts, strict=True):
            if c:
                part = _generate_family(name, int(c), rng, cfg)
                parts.append(part)
                have += len(part)
    out = PatchSet.concat(parts)
    perm = rng.permutation(len(out))[:n]
    return out.take(perm)


def _generate_family(
    name: str, n_patches: int, rng: np.random.Generator, cfg: SyntheticConfig
) -> PatchSet:
    """Up to ``n_patches`` patches of one family (fewer when queries see < min_points)."""
    m = cfg.queries_per_surface
    n_surf = max(1, -(-n_patches // m))
    fam = FAMILIES.index(name)
    parts = []
    if name in LIDAR_FAMILIES[:3]:
        for s0 in range(0, n_surf, 32):
            parts.append(_lidar_patches(name, min(32, n_surf - s0), fam, rng, cfg))
        return PatchSet.concat(parts)
    block = 128
    for s0 in range(0, n_surf, block):
        nb = min(block, n_surf - s0)
        base = name
        if name == "noisy_sheets":  # the sheet geometry of one family, heavy noise
            bases = cfg.heavy_noise_bases
            base = bases[rng.integers(0, len(bases))]
        groups, centre = _make_sheets(base, nb, rng, cfg)
        qs = _sample_queries(centre, rng, cfg, m)  # (nb, m, 3)
        n_in = np.exp(rng.uniform(*np.log(cfg.n_in), nb))
        sigma = np.where(
            rng.random(nb) < cfg.noise_p, rng.uniform(cfg.noise_min, cfg.noise_max, nb), 0.0
        )
        if name == "noisy_sheets":
            sigma = rng.uniform(*cfg.heavy_noise, nb)
        for idx, sheets in groups:
            if idx.size == 0:
                continue
            parts.append(_patches_for(sheets, qs[idx], n_in[idx], sigma[idx], fam, rng, cfg))
    return PatchSet.concat(parts)


def _sample_queries(
    centre: np.ndarray, rng: np.random.Generator, cfg: SyntheticConfig, m: int
) -> np.ndarray:
    """Queries anywhere in the r-ball around each surface centre, denser near it."""
    n = centre.shape[0]
    d = rng.normal(size=(n, m, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    near = rng.random((n, m)) < 0.5
    t = np.where(
        near, np.minimum(np.abs(rng.normal(0, 0.3, (n, m))), 1.0), rng.random((n, m)) ** (1 / 3)
    )
    return centre[:, None, :] + d * (t * cfg.r)[..., None]


def _patches_for(
    sheets: _Sheets,
    qs: np.ndarray,
    n_in: np.ndarray,
    sigma: np.ndarray,
    fam: int,
    rng: np.random.Generator,
    cfg: SyntheticConfig,
) -> PatchSet:
    r = cfg.r
    area_ratio = (sheets.radius / r) ** 2
    n_cand = int(np.ceil(cfg.n_in[1] * area_ratio * 1.2))
    pts, keep = _sample_points(sheets, rng, n_in, cfg, n_cand)
    pts = pts + rng.normal(size=pts.shape) * (sigma * r)[:, None, None]
    udf = surface_distance(sheets, qs, r)  # (n, m)
    return _assemble(pts, keep, qs, udf, sigma, fam, rng, cfg)


def _assemble(
    pts: np.ndarray,
    keep: np.ndarray,
    qs: np.ndarray,
    udf: np.ndarray,
    sigma: np.ndarray,
    fam: int,
    rng: np.random.Generator,
    cfg: SyntheticConfig,
) -> PatchSet:
    """Patches from (already noisy) points (n, c, 3) with a mask, queries (n, m, 3) and their UDFs.

    The points within r of each query, resampled to K, outliers, a uniform rotation;
    queries seeing fewer than ``min_points`` are dropped.
    """
    r, k = cfg.r, cfg.k
    d2 = ((pts[:, None, :, :] - qs[:, :, None, :]) ** 2).sum(-1)  # (n, m, c)
    inball = (d2 <= r * r) & keep[:, None, :]
    cnt = inball.sum(-1)
    ok = cnt >= cfg.min_points
    si, qi = np.nonzero(ok)
    if si.size == 0:
        return _empty(k)
    rows = len(si)
    # gather up to a cap of in-ball points per row (random ones when more)
    cap = min(pts.shape[1], 4 * k)
    keys = np.where(inball[si, qi], rng.random((rows, pts.shape[1])), np.inf)
    order = (
        np.argpartition(keys, cap - 1, axis=1)[:, :cap]
        if cap < pts.shape[1]
        else np.argsort(keys, 1)
    )
    valid = np.take_along_axis(inball[si, qi], order, 1)
    cand = pts[si[:, None], order]
    fps = rng.random(rows) < cfg.fps_p
    cpad = rng.random(rows) < cfg.centroid_pad_p
    patch, _ = resample_patch(cand, valid, rng, k=k, fps=fps, centroid_pad=cpad)
    q = qs[si, qi]
    # outliers: uniform points in the query's ball replace a fraction of the slots
    has_out = rng.random(rows) < cfg.outlier_p
    frac = rng.uniform(0, cfg.outlier_max, rows) * has_out
    repl = rng.random((rows, k)) < frac[:, None]
    u = rng.normal(size=(rows, k, 3))
    u *= (rng.random((rows, k, 1)) ** (1 / 3)) * r / np.linalg.norm(u, axis=-1, keepdims=True)
    patch = np.where(repl[..., None], q[:, None, :] + u, patch)
    rot = Rotation.random(rows, random_state=rng).as_matrix()  # uniform over SO(3)
    q = np.einsum("bij,bj->bi", rot, q)
    patch = np.einsum("bij,bkj->bki", rot, patch)
    return PatchSet(
        queries=q.astype(np.float32),
        patches=patch.astype(np.float32),
        udf=udf[si, qi].astype(np.float32),
        family=np.full(rows, fam, np.int8),
        noise=(sigma[si]).astype(np.float32),
        n_neighbours=cnt[si, qi].astype(np.int32),
    )


def _empty(k: int) -> PatchSet:
    return PatchSet(
        np.zeros((0, 3), np.float32),
        np.zeros((0, k, 3), np.float32),
        np.zeros(0, np.float32),
        np.zeros(0, np.int8),
        np.zeros(0, np.float32),
        np.zeros(0, np.int32),
    )


def heldout_config(family: str) -> tuple[str, SyntheticConfig]:
    """The fixed held-out set of a test family: any of :data:`HELDOUT_FAMILIES`.

    ``noisy`` = smooth and sharp surfaces with noise sigma in [0.05, 0.1] r;
    ``wide_gap`` = ``two_sheet`` with parallel gaps of 1-2 r (a thin plate at a
    patch radius below its thickness: the field must not close it); the
    sheet families are noise- and outlier-free so that each isolates its geometry;
    the LiDAR families keep their own range noise (and ``noisy_sheets`` its heavy
    noise), without outliers.
    """
    clean = replace(SyntheticConfig(), noise_p=0.0, outlier_p=0.0)
    if family == "noisy":
        cfg = replace(
            clean,
            noise_p=1.0,
            noise_min=0.05,
            noise_max=0.1,
            families={"smooth": 0.5, "sharp": 0.5},
        )
        return "", cfg
    if family == "wide_gap":
        return "two_sheet", replace(clean, two_sheet_gap=(1.0, 2.0))
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r}; allowed: {HELDOUT_FAMILIES}")
    return family, clean


# ----------------------------------------------------------------------------- LiDAR-like scenes
# Scenes of planes, rectangles, tubes and a quadric in a local frame (z up for
# the ground), sampled by casting the rays of a simulated scanner (rows of
# azimuth steps, the rows ``ratio`` times farther apart than the steps along
# them), so that scan lines, rings, range-dependent density, grazing angles and
# the shadows of objects come from the geometry. Every primitive has a closed-form
# distance (the quadric uses :func:`surface_distance`), so the ground truth is exact.


class _Rect:
    """Axis-aligned rectangle, a degenerate box ``lo <= x <= hi`` (``lo[axis] == hi[axis]``)."""

    def __init__(self, lo, hi) -> None:
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        self.axis = int(np.argmin(self.hi - self.lo))

    def dist(self, q: np.ndarray) -> np.ndarray:
        return np.linalg.norm(q - np.clip(q, self.lo, self.hi), axis=-1)

    def hit(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        a = self.axis
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.lo[a] - o[a]) / d[:, a]
        p = o + t[:, None] * d
        ok = np.all((p >= self.lo - 1e-12) & (p <= self.hi + 1e-12), axis=1) & (t > 0)
        return np.where(ok, t, np.inf)


class _Tube:
    """Open cylinder of radius ``rho`` around the axis ``a + t u``, ``t0 <= t <= t1``."""

    def __init__(self, a, u, rho: float, t0: float, t1: float) -> None:
        self.a, self.u = np.asarray(a, float), np.asarray(u, float) / np.linalg.norm(u)
        self.rho, self.t0, self.t1 = rho, t0, t1

    def dist(self, q: np.ndarray) -> np.ndarray:
        w = q - self.a
        t = w @ self.u
        perp = np.linalg.norm(w - t[..., None] * self.u, axis=-1)
        dt = np.maximum(np.maximum(self.t0 - t, t - self.t1), 0.0)
        return np.hypot(perp - self.rho, dt)

    def hit(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        u = self.u
        w = o - self.a
        dp = d - (d @ u)[:, None] * u
        wp = w - (w @ u) * u
        qa, qb, qc = (dp * dp).sum(1), 2 * dp @ wp, wp @ wp - self.rho**2
        disc = qb * qb - 4 * qa * qc
        best = np.full(len(d), np.inf)
        with np.errstate(invalid="ignore", divide="ignore"):
            sq = np.sqrt(np.maximum(disc, 0))
            for sgn in (1.0, -1.0):  # the far root first, so the near one wins
                t = (-qb - sgn * sq) / (2 * qa)
                ax = w @ u + t * (d @ u)
                ok = (disc >= 0) & (t > 0) & (ax >= self.t0) & (ax <= self.t1)
                best = np.where(ok & (t < best), t, best)
        return best


class _HoledPlane:
    """The plane z = 0 within ``|x|, |y| <= ext`` without the disc of radius ``rho`` around (cx, cy)."""

    def __init__(self, cx: float, cy: float, rho: float, ext: float) -> None:
        self.c, self.rho, self.ext = np.array([cx, cy]), rho, ext

    def dist(self, q: np.ndarray) -> np.ndarray:  # queries within ext - r of the origin
        perp = np.linalg.norm(q[..., :2] - self.c, axis=-1)
        return np.where(perp >= self.rho, np.abs(q[..., 2]), np.hypot(self.rho - perp, q[..., 2]))

    def hit(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[2] / d[:, 2]
        p = o[:2] + t[:, None] * d[:, :2]
        ok = (t > 0) & np.all(np.abs(p) <= self.ext, 1)
        ok &= np.linalg.norm(p - self.c, axis=1) >= self.rho
        return np.where(ok, t, np.inf)


class _Quadric:
    """``z = (k1 x^2 + k2 y^2) / 2`` over the disc of radius ``radius``."""

    def __init__(self, k1: float, k2: float, radius: float, r: float) -> None:
        self.k1, self.k2, self.radius, self.r = k1, k2, radius, r

    def dist(self, q: np.ndarray) -> np.ndarray:
        sh = _Sheets(
            ["quadric"],
            np.array([[[self.k1, self.k2, 0.0]]]),
            np.eye(3)[None, None],
            np.zeros((1, 1, 3)),
            self.radius,
            np.zeros((1, 1, 5)),
        )
        return surface_distance(sh, q.reshape(1, -1, 3), self.r).reshape(q.shape[:-1])

    def hit(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        k1, k2 = self.k1, self.k2
        qa = 0.5 * (k1 * d[:, 0] ** 2 + k2 * d[:, 1] ** 2)
        qb = k1 * o[0] * d[:, 0] + k2 * o[1] * d[:, 1] - d[:, 2]
        qc = 0.5 * (k1 * o[0] ** 2 + k2 * o[1] ** 2) - o[2]
        best = np.full(len(d), np.inf)
        with np.errstate(invalid="ignore", divide="ignore"):
            lin = np.abs(qa) < 1e-12
            disc = qb * qb - 4 * qa * qc
            sq = np.sqrt(np.maximum(disc, 0))
            roots = [(-qb - sq) / (2 * qa), (-qb + sq) / (2 * qa), -qc / qb]
            for i, t in enumerate(roots):
                valid = lin if i == 2 else (~lin & (disc >= 0))
                p = o[:2] + t[:, None] * d[:, :2]
                ok = valid & (t > 0) & ((p**2).sum(1) <= self.radius**2)
                best = np.where(ok & (t < best), t, best)
        return best


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _scan(
    prims: list,
    sensor: np.ndarray,
    centre: np.ndarray,
    axis: np.ndarray,
    s: float,
    ratio: float,
    r: float,
    rng: np.random.Generator,
    max_rays: int = 20_000,
) -> tuple[np.ndarray, np.ndarray]:
    """First hits (h, 3) and ranges (h,) of a scanner at ``sensor`` spinning about ``axis``.

    Rows of constant elevation about ``axis`` (rings on a plane normal to it),
    spaced ``ratio * s`` at the range of ``centre``; along a row, azimuth steps
    of ``s`` there. Only the rays towards the 2.3 r ball around ``centre``.
    """
    f = centre - sensor
    dist = np.linalg.norm(f)
    f = f / dist
    e1 = _unit(f - (f @ axis) * axis)
    e2 = np.cross(axis, e1)
    th_c = np.arcsin(np.clip(f @ axis, -1, 1))
    alpha = min(np.arcsin(min(1.0, 2.3 * r / dist)), np.pi / 2)
    d_th = ratio * s / dist
    d_ph = s / (dist * max(np.cos(th_c), 1e-3))
    cos_edge = max(np.cos(min(abs(th_c) + alpha, np.pi / 2 - 1e-3)), 1e-3)
    ph_half = min(np.pi, alpha / cos_edge)
    n_rays = (2 * alpha / d_th) * (2 * ph_half / d_ph)
    if n_rays > max_rays:  # too dense for the budget: coarser, same ratio
        grow = np.sqrt(n_rays / max_rays)
        d_th, d_ph = d_th * grow, d_ph * grow
    th = th_c + (np.arange(-np.ceil(alpha / d_th), np.ceil(alpha / d_th) + 1) + rng.random()) * d_th
    ph = (np.arange(-np.ceil(ph_half / d_ph), np.ceil(ph_half / d_ph) + 1) + rng.random()) * d_ph
    th = th[np.abs(th) < np.pi / 2]
    tt, pp = np.meshgrid(th, ph, indexing="ij")
    tt, pp = tt.ravel(), pp.ravel()
    dirs = (
        (np.cos(tt) * np.cos(pp))[:, None] * e1
        + (np.cos(tt) * np.sin(pp))[:, None] * e2
        + np.sin(tt)[:, None] * axis
    )
    t = np.min([p.hit(sensor, dirs) for p in prims], axis=0)
    ok = np.isfinite(t)
    return sensor + t[ok, None] * dirs[ok], t[ok]


def _view(
    rng: np.random.Generator, elev: tuple[float, float], az: tuple[float, float]
) -> np.ndarray:
    """Unit vector from the scene towards a sensor, elevation and azimuth in degrees."""
    e, a = np.radians(rng.uniform(*elev)), np.radians(rng.uniform(*az))
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def _lidar_scene(
    name: str, s: float, rng: np.random.Generator, r: float
) -> tuple[list, np.ndarray, tuple, tuple, bool]:
    """Primitives, scene centre, sensor elevation and azimuth ranges (deg), whether z is 'up'.

    ``s`` is the along-line spacing: thin parts are 1-3 spacings across.
    """
    big = 8 * r
    up = True
    elev, az = (3.0, 75.0), (0.0, 360.0)
    if name == "scan_lines":
        if rng.random() < 0.6:
            prims = [_Rect([-big, -big, 0], [big, big, 0])]
        else:  # curved: car bodies, terrain, tree trunks seen closely
            k = rng.uniform(-20, 20, 2)
            prims = [_Quadric(k[0], k[1], 3 * r, r)]
        centre = np.zeros(3)
    elif name == "thin":
        rho = max(rng.uniform(0.5, 1.5) * s, 0.01 * r)
        kind = rng.integers(0, 4)
        ground = [_HoledPlane(0, 0, 0, big)]
        if kind == 0:  # pole or wire alone, any direction
            prims, centre, up = (
                [_Tube([0, 0, 0], rng.normal(size=3), rho, -big, big)],
                np.zeros(3),
                False,
            )
            elev = (-90.0, 90.0)
        elif kind == 1:  # pipe or wire above the ground
            h = rho + rng.uniform(0.05, 1.2) * r
            prims = ground + [_Tube([0, 0, h], [1, 0, 0], rho, -big, big)]
            centre = np.array([0, 0, h * rng.uniform(0.3, 1.0)])
        elif kind == 2:  # pole standing on the ground
            prims = [_HoledPlane(0, 0, rho, big), _Tube([0, 0, 0], [0, 0, 1], rho, 0, big)]
            centre = np.array([rho, 0, rng.uniform(0, 0.8) * r])
        else:  # railing: two bars, the lower 0.3-0.8 r below, ground in reach or not
            h = rng.uniform(0.3, 1.5) * r
            h2 = h - rng.uniform(0.3, 0.8) * r
            prims = [_Tube([0, 0, h], [1, 0, 0], rho, -big, big)]
            if h2 > rho:
                prims.append(_Tube([0, 0, h2], [1, 0, 0], rho * rng.uniform(0.7, 1.0), -big, big))
            prims += ground
            centre = np.array([0, 0, 0.5 * (h + max(h2, 0))])
    elif name == "ground_object":
        kind = rng.integers(0, 3)
        hgt = rng.uniform(0.3, 3.0) * r
        z0 = rng.uniform(0, min(hgt, 0.8 * r))
        if kind == 0:  # box edge: footprint x >= 0
            prims = [
                _Rect([-big, -big, 0], [0, big, 0]),
                _Rect([0, -big, 0], [0, big, hgt]),
                _Rect([0, -big, hgt], [big, big, hgt]),
            ]
            az = (100.0, 260.0)
        elif kind == 1:  # box corner: footprint x, y >= 0
            prims = [
                _Rect([-big, -big, 0], [0, big, 0]),
                _Rect([0, -big, 0], [big, 0, 0]),
                _Rect([0, 0, 0], [0, big, hgt]),
                _Rect([0, 0, 0], [big, 0, hgt]),
                _Rect([0, 0, hgt], [big, big, hgt]),
            ]
            az = (100.0, 350.0)
        else:  # a wide cylinder (tank, pillar, trunk) standing on the ground, touching x = 0
            rho = rng.uniform(0.3, 3.0) * r
            prims = [_HoledPlane(rho, 0, rho, big), _Tube([rho, 0, 0], [0, 0, 1], rho, 0, big)]
            az = (100.0, 260.0)
            z0 = rng.uniform(0, 0.8) * r
        centre = np.array([0, 0, z0])
    else:
        raise ValueError(f"unknown LiDAR family {name!r}")
    return prims, centre, elev, az, up


def _lidar_patches(
    name: str, n_surf: int, fam: int, rng: np.random.Generator, cfg: SyntheticConfig
) -> PatchSet:
    """Patches of one scanned family: 1-2 scanners, range noise, occlusion holes, exact UDF."""
    r, m = cfg.r, cfg.queries_per_surface
    sc = cfg.scan
    pts_l, qs_l, udf_l, sig_l = [], [], [], []
    for _ in range(n_surf):
        n_in = np.exp(rng.uniform(*np.log(sc["n_in"])))
        ratio = rng.uniform(*sc["ratio"])
        s = r * np.sqrt(np.pi / (n_in * ratio))  # along-line spacing: n_in points in pi r^2
        prims, centre, elev, az, up = _lidar_scene(name, s, rng, r)
        noisy = rng.random() < sc["noise_p"]
        sigma = rng.uniform(0, sc["noise_max"]) * r if noisy else 0.0
        views = 2 if rng.random() < sc["two_views_p"] else 1
        hits = []
        for _v in range(views):
            dist = r * np.exp(rng.uniform(*np.log(sc["range"])))
            sensor = centre + dist * _view(rng, elev, az)
            if up and rng.random() < sc["rings_p"]:
                axis = np.array([0.0, 0.0, 1.0])  # spinning LiDAR: rings on the ground
            else:  # a line scanner: axis across the view
                f = _unit(centre - sensor)
                axis = _unit(np.cross(f, rng.normal(size=3)))
            p, rng_t = _scan(
                prims,
                sensor,
                centre,
                axis,
                s * (1 if _v == 0 else rng.uniform(0.7, 1.5)),
                ratio,
                r,
                rng,
            )
            # range noise along the ray, growing with the range (sigma at the centre's range)
            ray = (p - sensor) / np.maximum(rng_t, 1e-12)[:, None]
            p = p + ray * (rng.normal(size=len(p)) * sigma * rng_t / dist)[:, None]
            hits.append(p)
        p = np.concatenate(hits) if hits else np.zeros((0, 3))
        if rng.random() < sc["hole_p"]:  # occlusion: a disc of the surface with no returns
            hc = centre + rng.uniform(-0.5, 0.5, 3) * r
            p = p[np.linalg.norm(p - hc, axis=1) > rng.uniform(*sc["hole_r"]) * r]
        q = _sample_queries(centre[None], rng, cfg, m)[0]
        u = np.min([pr.dist(q) for pr in prims], axis=0)
        pts_l.append(p)
        qs_l.append(q)
        udf_l.append(u)
        sig_l.append(sigma / r)
    c = max(1, max(len(p) for p in pts_l))
    pts = np.zeros((n_surf, c, 3))
    keep = np.zeros((n_surf, c), bool)
    for i, p in enumerate(pts_l):
        pts[i, : len(p)] = p
        keep[i, : len(p)] = True
    return _assemble(pts, keep, np.stack(qs_l), np.stack(udf_l), np.array(sig_l), fam, rng, cfg)
