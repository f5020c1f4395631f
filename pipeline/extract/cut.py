"""From the shrunk double cover to one layer: shell pairing and min-cut of sausages."""

from __future__ import annotations

from dataclasses import dataclass, field

import maxflow
import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from pipeline.extract.topology import face_adjacency, face_components, face_edges


@dataclass(frozen=True)
class CutSettings:
    """Knobs of the layer separation (grid-index units).

    ``steepness`` sets the capacity exp(steepness (cos theta - 1)) * edge length
    of an arc between faces whose normals make the angle theta: a flat arc
    costs its length, the 180-degree fold along an open boundary exp(-2
    steepness) of it, so the cut runs along the fold. Seed regions are grown by
    breadth-first search over arcs smoother than ``smooth_cos`` to
    ``seed_fraction`` of a component's faces; their opposite faces (nearest
    centroid within ``partner_distance`` with normals at more than 120 degrees)
    seed the other side. A cut whose sides differ by more than ``max_imbalance``
    of the faces is retried (``retries`` times, seed region x1.5 each time).
    """

    steepness: float = 4.0
    smooth_cos: float = 0.9
    seed_fraction: float = 0.05
    partner_distance: float = 1.0
    max_imbalance: float = 0.15
    retries: int = 4
    seed: int = 0
    #: a sausage (holding at most half the cover) whose best cut is still this
    #: unbalanced was not two layers the cut could separate (a tube a few voxels
    #: across, whose inner layer the shrink collapsed onto the outer): both are
    #: kept, a double wall on the data instead of a part torn in two (None, the
    #: default: always take the best cut; 0.4 keeps the thin-pole test's pole
    #: whole with ``losf_lidar3.pt``, docs/udf.md)
    whole_imbalance: float | None = None
    #: which side of a clean cut is kept: "seed" (the source side, wherever
    #: the random seed fell), "geometry" (:func:`_which_layer`) or "data"
    #: (that, then :func:`_fewer_uncovered` when the points are given)
    layer_choice: str = "data"


@dataclass
class CutReport:
    """What the layer separation did, for ``ExtractResult.info``."""

    components: int = 0
    sausages: int = 0
    shell_pairs: int = 0
    unpaired: int = 0
    imbalance: list[float] = field(default_factory=list)
    retries: int = 0
    restored: int = 0
    whole: int = 0  #: sausages kept whole (see ``CutSettings.whole_imbalance``)
    flipped: int = 0  #: clean cuts whose other side covers more of the points


def one_layer(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    settings: CutSettings | None = None,
    adjacency: tuple[np.ndarray, np.ndarray] | None = None,
    edges: np.ndarray | None = None,
    support: np.ndarray | None = None,
    support_tolerance: float = 2.0,
) -> tuple[np.ndarray, CutReport]:
    """Choose the faces of one layer of a shrunk double cover.

    Each connected component of the cover is either one shell of a closed
    surface (its twin, the other shell, is another component lying on it with
    opposite normals: keep the larger of the two) or the "sausage" around an
    open surface (its own faces are each other's twins: min-cut it along the
    fold). Twins are found as the nearest face centroid with an opposed normal.

    Parameters
    ----------
    vertices : (v, 3) float
        Shrunk cover, grid-index coordinates.
    faces : (f, 3) int
    adjacency : (pairs, edge_ids), optional
        ``face_adjacency(faces)`` when the caller has it.
    edges : (e, 2) int, optional
        ``face_edges(faces)[0]`` (what ``edge_ids`` index), when the caller has it.
    support : (p, 3) float, optional
        The input points (grid-index coordinates). A sausage's cut is rarely
        two clean layers where parts are thinner than the cover (a chair's
        slats at 10k points): each side then misses parts the other has, and
        the side kept decides how much the restore must put back as a double
        wall. With the points, each cleanly cut sausage keeps the side that
        leaves fewer of them farther than ``support_tolerance`` from its
        vertices (:func:`_fewer_uncovered`); without them, or on a tie, the
        geometric rule of :func:`_which_layer`.

    Returns
    -------
    keep : (f,) bool
        Faces of the kept layer.
    report : CutReport
    """
    s = settings or CutSettings()
    rep = CutReport()
    nf = len(faces)
    keep = np.zeros(nf, dtype=bool)
    if nf == 0:
        return keep, rep
    tri = vertices[faces]
    cen = tri.mean(1)
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(nrm, axis=1)  # twice the area: only ratios are used
    nrm /= np.maximum(area[:, None], 1e-12)
    if adjacency is None or edges is None:
        edges, eoc, _ = face_edges(faces)
        adjacency = face_adjacency(faces, eoc) if adjacency is None else adjacency
    pairs_all, edge_ids = adjacency
    # the length of every edge once: a pair's shared edge is edge_ids' entry
    edge_len = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    comp = face_components(faces, pairs_all)
    n_comp = int(comp.max()) + 1
    rep.components = n_comp
    partner = _partners(cen, nrm, s.partner_distance)
    pcomp = np.where(partner >= 0, comp[np.maximum(partner, 0)], -1)
    # majority partner component of each component
    valid = pcomp >= 0
    counts = sparse.coo_matrix(
        (np.ones(valid.sum()), (comp[valid], pcomp[valid])), shape=(n_comp, n_comp)
    ).tocsr()
    size = np.bincount(comp, minlength=n_comp)
    kept_comp = np.zeros(n_comp, dtype=bool)
    local = np.full(nf, -1, dtype=np.int64)  # face -> index within its component
    rng = np.random.default_rng(s.seed)
    # faces and arcs grouped by component (no per-component scan of all faces)
    face_order = np.argsort(comp, kind="stable")
    face_start = np.r_[0, np.cumsum(size)]
    pair_comp = comp[pairs_all[:, 0]]
    pair_order = np.argsort(pair_comp, kind="stable")
    pair_start = np.r_[0, np.cumsum(np.bincount(pair_comp, minlength=n_comp))]
    # each component's majority twin component (-1: no twins)
    major_of = np.full(n_comp, -1, dtype=np.int64)
    has = np.diff(counts.indptr) > 0
    major_of[has] = np.asarray(counts[has].argmax(axis=1)).ravel()
    dropped: list[np.ndarray] = []
    clean_cuts: list[tuple[np.ndarray, np.ndarray]] = []  # (faces, kept side) of clean cuts
    for c in np.argsort(-size, kind="stable"):
        fidx = face_order[face_start[c] : face_start[c + 1]]
        row = counts.getrow(c)
        if row.nnz == 0 or row.sum() < 0.2 * size[c]:
            rep.unpaired += 1  # no twin found: keep as it is
            kept_comp[c] = True
            keep[fidx] = True
            continue
        major = int(row.indices[np.argmax(row.data)])
        if major != c:
            if kept_comp[major]:
                rep.shell_pairs += 1
                dropped.append(fidx)
                continue  # the twin shell is kept
            kept_comp[c] = True
            keep[fidx] = True
            continue
        rep.sausages += 1
        kept_comp[c] = True
        sel = pair_order[pair_start[c] : pair_start[c + 1]]
        # a sausage may also carry one shell of a closed part (a body with thin open
        # parts): faces whose twin lies in a shell that will be dropped as this
        # component's twin are pinned to the kept side
        pf = partner[fidx]
        pc = np.where(pf >= 0, comp[np.maximum(pf, 0)], c)
        pin = (pc != c) & (major_of[pc] == c)
        side, imb, tries = _cut_component(
            fidx, pairs_all[sel], edge_len[edge_ids[sel]], nrm, partner, s, rng, local, pin
        )
        clean = imb <= s.max_imbalance and s.layer_choice != "seed"  # by geometry, then data
        if clean and not pin.any():  # (pinned faces stay: their twin shell is dropped)
            side = _which_layer(side, area[fidx], nrm[fidx])
        rep.imbalance.append(imb)
        rep.retries += tries
        # a part, not the surface: a failed cut of most of the cover is the iso
        # retries' business (dcudf), which a kept-whole cover would hide
        part = len(fidx) <= 0.5 * nf
        if s.whole_imbalance is not None and imb >= s.whole_imbalance and part:
            side = np.ones(len(fidx), dtype=bool)
            rep.whole += 1
        elif clean:  # a sausage kept whole has no other side to swap to
            clean_cuts.append((fidx, side))
        keep[fidx[side]] = True
    if s.layer_choice == "data" and support is not None and len(support) and clean_cuts:
        for fidx in _fewer_uncovered(vertices, faces, cen, clean_cuts, support, support_tolerance):
            keep[fidx] = ~keep[fidx]
            rep.flipped += 1
    # a dropped shell's faces whose twin did not survive (its twin component was
    # cut there, or it has none) are the only cover of that part: restore them
    for fidx in dropped:
        pf = partner[fidx]
        lost = (pf < 0) | ~keep[np.maximum(pf, 0)]
        keep[fidx[lost]] = True
        rep.restored += int(lost.sum())
    return keep, rep


#: A fixed direction (no axis: axis-aligned sheets are common) that orients a
#: sheet's layer choice the same way in every run and every tile.
_REFERENCE = np.array([0.8, 0.5, 0.33]) / np.linalg.norm([0.8, 0.5, 0.33])
#: Above this |mean normal . _REFERENCE| a side is taken for a sheet, not a
#: curved shell (whose outer layer is the larger one).
_SHEET_ALIGNMENT = 0.3


def _which_layer(side: np.ndarray, area: np.ndarray, nrm: np.ndarray) -> np.ndarray:
    """``side`` or its complement: the same layer whatever face seeded the cut.

    The cut's source side is wherever the random seed fell, so two tiles
    sharing a part could keep different layers (a tube's inner wall in one
    and its outer one in the next), and the seam's vertices would lie a
    residual shrink offset apart. The rule: where the side's area-weighted
    mean normal points along :data:`_REFERENCE` or against it clearly (a
    sheet), keep the layer facing along it; otherwise (a tube, a curved
    shell: the mean normal nearly cancels) keep the larger layer, the outer.
    """
    a_side = float(area[side].sum())
    a_other = float(area[~side].sum())
    if a_side <= 0.0 or a_other <= 0.0:
        return side
    facing = float((area[side] * (nrm[side] @ _REFERENCE)).sum()) / a_side
    if abs(facing) > _SHEET_ALIGNMENT:
        return side if facing > 0 else ~side
    return side if a_side >= a_other else ~side


#: A side is swapped for the other only when that leaves this many fewer
#: points uncovered, and this fraction of the sausage's points: a tie (both
#: layers on the data, the usual case) keeps the geometric rule.
_FLIP_MIN_POINTS = 20
_FLIP_MIN_FRACTION = 0.01


def _fewer_uncovered(
    vertices: np.ndarray,
    faces: np.ndarray,
    cen: np.ndarray,
    cuts: list[tuple[np.ndarray, np.ndarray]],
    support: np.ndarray,
    tol: float,
) -> list[np.ndarray]:
    """The clean cuts (their face ids) whose dropped side leaves clearly fewer
    support points farther than ``tol`` from its vertices than the kept side.

    Each point is counted for the sausage of the cover face nearest to it
    (within ``tol`` + 1, else it is no sausage's); all sausages are measured
    at once against two trees, the kept sides' vertices and the dropped ones'.
    """
    sausage = np.concatenate([np.full(len(f), i) for i, (f, _) in enumerate(cuts)])
    fid = np.concatenate([f for f, _ in cuts])
    kept = np.concatenate([side for _, side in cuts])
    near = nearest_face(cen[fid], support, tol)
    mine = near >= 0
    pts, owner = support[mine], sausage[near[mine]]
    if len(pts) == 0:
        return []
    uncovered = [
        np.bincount(
            owner[points_uncovered(vertices, faces[fid[side]], pts, tol)], minlength=len(cuts)
        )
        for side in (kept, ~kept)
    ]
    n = np.bincount(owner, minlength=len(cuts))
    gain = uncovered[0] - uncovered[1]
    better = (gain >= _FLIP_MIN_POINTS) & (gain >= _FLIP_MIN_FRACTION * n)
    return [cuts[i][0] for i in np.flatnonzero(better)]


def points_uncovered(
    vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, tol: float
) -> np.ndarray:
    """Mask of the ``points`` with no vertex of ``faces`` within ``tol`` (all of
    them when there are no faces): what the cut or the clean-up left bare."""
    used = np.unique(faces.ravel()) if len(faces) else np.zeros(0, np.int64)
    if len(used) == 0:
        return np.ones(len(points), dtype=bool)
    d, _ = cKDTree(vertices[used]).query(points, k=1, distance_upper_bound=tol, workers=-1)
    return ~np.isfinite(d)


def nearest_face(cen: np.ndarray, points: np.ndarray, tol: float) -> np.ndarray:
    """Per point, the index of the nearest face centroid within ``tol`` + 1 voxel
    (the cover lies up to about a voxel off the data), -1 beyond."""
    d, i = cKDTree(cen).query(points, k=1, distance_upper_bound=tol + 1.0, workers=-1)
    return np.where(np.isfinite(d), i, -1)


def _partners(cen: np.ndarray, nrm: np.ndarray, radius: float) -> np.ndarray:
    """Index of the nearest face with an opposed normal (cos < -0.5) within ``radius``, or -1.

    The shrunk layers nearly coincide, so the twin is mostly among the two
    nearest centroids: those are asked first, the eight nearest only for the rest.
    """
    c32 = cen.astype(np.float32)
    n32 = nrm.astype(np.float32)
    tree = cKDTree(c32)
    out = np.full(len(cen), -1, dtype=np.int64)
    todo = np.arange(len(cen))
    for k in (2, 8):
        k = min(k, len(cen))
        if len(todo) == 0:
            break
        _, idx = tree.query(c32[todo], k=k, distance_upper_bound=radius, workers=-1)
        idx = idx.reshape(len(todo), k)
        ok = idx < len(cen)
        safe = np.where(ok, idx, 0)
        opposed = ok & (np.einsum("mkc,mc->mk", n32[safe], n32[todo]) < -0.5)
        first = np.argmax(opposed, axis=1)
        rows = np.arange(len(todo))
        found = opposed[rows, first]
        out[todo[found]] = safe[rows, first][found]
        todo = todo[~found]
    return out


def _cut_component(
    fidx: np.ndarray,
    pairs: np.ndarray,
    shared: np.ndarray,
    nrm: np.ndarray,
    partner: np.ndarray,
    s: CutSettings,
    rng: np.random.Generator,
    local: np.ndarray | None = None,
    pin: np.ndarray | None = None,
) -> tuple[np.ndarray, float, int]:
    """Min-cut one sausage into its two layers; returns the source side (local mask).
    ``shared`` is the length of each pair's shared edge."""
    n = len(fidx)
    local = np.full(len(nrm), -1, dtype=np.int64) if local is None else local
    local[fidx] = np.arange(n)
    try:
        if pin is None:
            pin = np.zeros(n, dtype=bool)
        return _cut_layers(fidx, pairs, shared, local, nrm, partner, s, rng, pin)
    finally:
        local[fidx] = -1


def _cut_layers(
    fidx: np.ndarray,
    pairs: np.ndarray,
    shared: np.ndarray,
    local: np.ndarray,
    nrm: np.ndarray,
    partner: np.ndarray,
    s: CutSettings,
    rng: np.random.Generator,
    pin: np.ndarray,
) -> tuple[np.ndarray, float, int]:
    n = len(fidx)
    a, b = local[pairs[:, 0]], local[pairs[:, 1]]
    cos = (nrm[pairs[:, 0]] * nrm[pairs[:, 1]]).sum(1)
    cap = shared * np.exp(s.steepness * (np.clip(cos, -1, 1) - 1.0)) + 1e-9
    smooth = cos > s.smooth_cos
    graph = sparse.coo_matrix(
        (np.ones(smooth.sum(), dtype=np.int8), (a[smooth], b[smooth])), shape=(n, n)
    ).tocsr()
    lp = np.where(partner[fidx] >= 0, local[np.maximum(partner[fidx], 0)], -1)
    candidates = np.nonzero(lp >= 0)[0]
    inf = float(cap.sum()) * 10.0 + 1.0
    best: tuple[float, np.ndarray] | None = None
    fraction = s.seed_fraction
    tries = -1
    for _attempt in range(s.retries + 1):
        tries += 1
        seed = int(rng.choice(candidates)) if len(candidates) else 0
        order = csgraph.breadth_first_order(graph, seed, directed=False, return_predecessors=False)
        region = order[: max(1, int(fraction * n))]
        in_region = np.zeros(n, dtype=bool)
        in_region[region] = True
        sink = lp[region]
        sink = np.unique(sink[sink >= 0])
        sink = sink[~in_region[sink]]
        sink = sink[~pin[sink]]
        if len(sink) == 0:  # no twin to pull the other way (or all pinned here)
            fraction *= 1.5
            continue
        in_region[lp[in_region & (lp >= 0)]] = False  # never pin both twins to one side
        in_region |= pin
        in_region[sink] = False
        g = maxflow.Graph[float](n, len(a))
        nodes = g.add_nodes(n)
        g.add_edges(nodes[a], nodes[b], cap, cap)
        src = np.nonzero(in_region)[0]
        g.add_grid_tedges(nodes[src], np.full(len(src), inf), np.zeros(len(src)))
        g.add_grid_tedges(nodes[sink], np.zeros(len(sink)), np.full(len(sink), inf))
        g.maxflow()
        side = ~g.get_grid_segments(nodes)
        # balance over the faces with a twin here (pinned shell faces all go one way)
        paired = lp >= 0
        m = max(int(paired.sum()), 1)
        imb = abs(2 * int(side[paired].sum()) - m) / m
        if best is None or imb < best[0]:
            best = (imb, side)
        if imb <= s.max_imbalance:
            break
        fraction *= 1.5
    if best is None:
        return np.ones(n, dtype=bool), 1.0, tries
    return best[1], best[0], tries


def peel_flaps(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    passes: int = 8,
    rings: int = 3,
    sliver_ratio: float = 0.1,
    min_cos: float = 0.5,
    edge_of_corner: np.ndarray | None = None,
    pairs: np.ndarray | None = None,
) -> np.ndarray:
    """Remove strips of the other layer left along an open boundary by the cut.

    The cut may pass a little beyond the fold crest, leaving a narrow strip of
    the opposite layer folded back under the boundary, and faces of the
    collapsed end of the cover standing across the surface. Their normals turn
    away (cosine below ``min_cos``) from the area-weighted mean normal of their
    ``rings``-ring neighbourhood, which the kept layer dominates; faces on the
    boundary that do are removed, pass after pass, until none is left. So are boundary slivers (twice the area
    below ``sliver_ratio`` times the longest edge squared): the collapsed
    end of the cover, whose three vertices all lie on the boundary curve.

    ``edge_of_corner`` gives each face side's edge id (``face_edges``'s, of
    these faces or of a mesh they are a subset of) when the caller has it, and
    ``pairs`` these faces' ``face_adjacency`` pairs.

    Returns
    -------
    keep : (f,) bool
    """
    keep = np.ones(len(faces), dtype=bool)
    if len(faces) == 0:
        return keep
    # connectivity once; each pass only updates the kept-face mask
    eoc = face_edges(faces)[1] if edge_of_corner is None else edge_of_corner
    if pairs is None:
        pairs, _ = face_adjacency(faces, eoc)
    m = len(faces)
    adj = sparse.coo_matrix(
        (
            np.ones(2 * len(pairs)),
            (np.r_[pairs[:, 0], pairs[:, 1]], np.r_[pairs[:, 1], pairs[:, 0]]),
        ),
        shape=(m, m),
    ).tocsr()
    tri = vertices[faces]
    an = 0.5 * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # area-weighted normal
    area2 = 2 * np.linalg.norm(an, axis=1)
    longest = np.max(
        [np.sum((tri[:, a] - tri[:, b]) ** 2, axis=1) for a, b in ((0, 1), (1, 2), (2, 0))], axis=0
    )
    sliver = area2 < sliver_ratio * np.maximum(longest, 1e-30)
    n_edges = int(eoc.max()) + 1
    for _ in range(passes):
        counts = np.bincount(eoc[keep].ravel(), minlength=n_edges)
        on_boundary = keep & (counts[eoc] == 1).any(1)
        if not on_boundary.any():
            break
        avg = an * keep[:, None]
        for _ in range(rings):
            avg = avg + (adj @ avg) * keep[:, None]
        cos = (an * avg).sum(1) / np.maximum(area2 / 2 * np.linalg.norm(avg, axis=1), 1e-30)
        flap = on_boundary & ((cos < min_cos) | sliver)
        if not flap.any():
            break
        keep[flap] = False
    return keep
