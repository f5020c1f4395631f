"""The one configuration of a reconstruction: every default, every rule, once.

:class:`ReconstructConfig` is frozen and nested by stage (sampling, radius,
fill, extract, runtime); a value that exists is valid, because each section
checks itself when it is built. Everything else derives from it:

- the CLI flags (``pipeline/cli/reconstruct.py`` walks :data:`OPTIONS`),
- the service's request schema and its validation (``service/api/options.py``
  builds the config from the request with :meth:`ReconstructConfig.from_flat`,
  so whatever the API accepts the pipeline runs),
- the worker and the tiler (``ReconstructConfig.from_flat(record.options)``;
  the tile overlap reads :attr:`ReconstructConfig.max_patch_radius`),
- the report (``report["options"]`` is :meth:`ReconstructConfig.to_flat`).

Options have *flat* names (``resolution``, ``r0``, ``fill`` ...): the CLI flag,
the API field and the report key. :data:`OPTIONS` maps each to its section.
A new option is one field here, with its help text and ``public=True`` when
the service should accept it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields, replace
from enum import StrEnum
from typing import Any, get_type_hints

from .device import DEVICE_HELP, check_device

__all__ = [
    "ConfigError",
    "ExtractConfig",
    "FillConfig",
    "FillRule",
    "LayerChoice",
    "Mode",
    "OPTIONS",
    "FineSupport",
    "OutlierMode",
    "RadiusConfig",
    "ReconstructConfig",
    "RuntimeConfig",
    "SamplingConfig",
    "SigmaRule",
    "SnapFit",
    "AUTO",
    "check_resolution",
    "check_voxel",
]


class ConfigError(ValueError):
    """A bad option; the message names it, the value and what is allowed."""


class Mode(StrEnum):
    """``adaptive``: the geometry-aware scheme (coarse grid, r(sigma), refinement,
    fill); ``baseline``: plain LoSF (every near-surface fine site, fixed r0)."""

    ADAPTIVE = "adaptive"
    BASELINE = "baseline"


class FillRule(StrEnum):
    """How unevaluated fine sites are filled (:mod:`pipeline.fill`)."""

    KINK = "kink"
    PAPER = "paper"


class SigmaRule(StrEnum):
    """Which surface variation sigma (:mod:`pipeline.curvature`) drives the adaptive
    radius and the refinement: the paper's plain PCA, or the one with the data's
    noise variance taken off each eigenvalue ("denoised")."""

    PAPER = "paper"
    #: refinement on the denoised sigma, radius schedule on the paper's
    DENOISED_REFINE = "denoised-refine"
    #: both on the denoised sigma
    DENOISED = "denoised"

    @property
    def refine_denoised(self) -> bool:
        return self is not SigmaRule.PAPER

    @property
    def radius_denoised(self) -> bool:
        return self is SigmaRule.DENOISED


class NoisyPadding(StrEnum):
    """How a short patch is padded on noisy data (``pipeline.scale.is_noisy``):
    the paper's rule (duplicate where sigma > its p60, else the centroid), the
    centroid everywhere (the baseline's rule), or duplicate only where the
    denoised sigma passes the refinement threshold (a real crease, not noise)."""

    PAPER = "paper"
    CENTROID = "centroid"
    DENOISED = "denoised"
    #: the centroid where the outlier step found strays (more may remain, and a
    #: duplicated patch multiplies them), else the paper's rule
    STRAYS = "strays"


class SnapFit(StrEnum):
    """The local fit the sub-voxel snap moves vertices onto (:mod:`pipeline.snap`):
    ``quadric``, a height quadric that follows the surface's curvature (also at
    creases; more points on noisy data); ``plane``, the previous rule, the
    weighted plane of 12 points, skipped where the neighbourhood is not flat."""

    QUADRIC = "quadric"
    PLANE = "plane"


class LayerChoice(StrEnum):
    """Which side of a cleanly cut sausage the extractor keeps
    (:func:`pipeline.extract.cut.one_layer`): ``seed``, wherever the cut's
    random seed fell (the previous rule; tiles sharing a part could keep
    different layers); ``geometry``, the same layer whatever the seed (facing
    a fixed direction on a sheet, the outer on a curved shell); ``data``, that
    and then the side that leaves fewer input points uncovered."""

    SEED = "seed"
    GEOMETRY = "geometry"
    DATA = "data"


class OutlierMode(StrEnum):
    """``auto`` drops stray points (:mod:`pipeline.outliers`); ``plane`` also drops
    the points far off the plane of their neighbours (``find_outliers(plane_ratio=)``:
    strays that landed near a surface); ``off`` keeps all."""

    AUTO = "auto"
    PLANE = "plane"
    OFF = "off"

    @property
    def plane_ratio(self) -> float | None:
        """The plane test's residual ratio in this mode (None: not run)."""
        return PLANE_RATIO if self is OutlierMode.PLANE else None


class FineSupport(StrEnum):
    """Where the adaptive field stops at the fine sites that the coarse sites'
    selection rule rejects (:func:`pipeline.queries.supported_sites`: more than
    ``min_neighbours`` points within r0 or the data's scale), as the baseline's
    does at every site: ``strays``, on clouds the outlier step dropped points
    from (the strays left near the surfaces are thin sets the fill would join
    into sheets and blobs); ``always``; ``off``, the paper's fill between
    selected coarse sites whatever lies around them."""

    STRAYS = "strays"
    ALWAYS = "always"
    OFF = "off"


#: residual / plane RMS beyond which ``outliers=plane`` drops a point: on the
#: clean and noisy EVAL clouds of the cube without bottom and the chair, 0-2 and
#: 24-33 points of 50k pass 4 (Gaussian tails), against 25-36 % of the strays
#: the spacing test keeps
PLANE_RATIO = 4.0


#: r0 is stated at this resolution and scaled by REFERENCE_RESOLUTION / resolution,
#: so the radius is the same number of voxels (about 4.4) at every resolution.
REFERENCE_RESOLUTION = 256
#: The smallest grid the pipeline runs; even sizes only (the coarse lattice is
#: every other fine site).
MIN_RESOLUTION = 8


#: The resolution value that lets the data choose the grid (:mod:`pipeline.scale`).
AUTO = "auto"


def check_resolution(
    resolution: object, *, maximum: int | None = None, allow_auto: bool = False
) -> int | str:
    """The resolution as an int (or "auto" where allowed), or ConfigError (the
    pipeline's rule: even, >= 8)."""
    if allow_auto and isinstance(resolution, str) and resolution.strip().lower() == AUTO:
        return AUTO
    if isinstance(resolution, bool) or not isinstance(resolution, int | float | str):
        raise ConfigError(f"resolution must be an even integer >= 8, got {resolution!r}")
    try:
        value = float(resolution)
    except ValueError:
        raise ConfigError(f"resolution must be an even integer >= 8, got {resolution!r}") from None
    if not math.isfinite(value) or value != int(value) or value < MIN_RESOLUTION or value % 2:
        raise ConfigError(f"resolution must be an even integer >= 8, got {resolution!r}")
    if maximum is not None and value > maximum:
        raise ConfigError(f"resolution must be at most {maximum}, got {int(value)}")
    return int(value)


def check_voxel(voxel: object) -> float | str | None:
    """A tiled run's site spacing: a finite positive length, ``"auto"`` (from the
    point spacing) or None (not tiled); ConfigError otherwise."""
    if voxel is None or (isinstance(voxel, str) and voxel.strip() == ""):
        return None
    if isinstance(voxel, str) and voxel.strip().lower() == "auto":
        return "auto"
    if isinstance(voxel, bool):
        raise ConfigError(f"voxel must be a positive length or 'auto', got {voxel!r}")
    try:
        value = float(voxel)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ConfigError(f"voxel must be a positive length or 'auto', got {voxel!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"voxel must be a finite positive length or 'auto', got {voxel!r}")
    return value


def _opt(default: Any, help: str, *, public: bool = False, factory: Any = None) -> Any:
    """A config field with its help text; ``public`` ones the service accepts."""
    meta = {"help": help, "public": public}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def _fail(name: str, value: Any, rule: str) -> None:
    raise ConfigError(f"{name} must be {rule}, got {value!r}")


@dataclass(frozen=True)
class SamplingConfig:
    """Where the queries go and which points each one sees."""

    resolution: int | str = _opt(
        AUTO,
        "fine-grid resolution (even, >= 8: resolution - 1 sites per axis), or 'auto': the "
        "grid the scan's spacing and noise support, at most max_resolution",
        public=True,
    )
    max_resolution: int = _opt(256, "the finest grid 'auto' may pick")
    max_auto_tiles: int = _opt(
        8,
        "with resolution 'auto': when the data supports a voxel at least 1.5x finer than one "
        "max_resolution grid, reconstruct in tiles of max_resolution at the finest voxel "
        "that needs at most this many tiles (0: never tile)",
    )
    max_auto_cost: float = _opt(
        2.0,
        "automatic tiles: the voxel occupies at most this many times the voxels the points "
        "occupy on one max_resolution grid (the work grows with them)",
    )
    min_neighbours: int = _opt(5, "a query needs more than this many points within r0 (LoSF: 5)")
    fine_support: FineSupport = _opt(
        FineSupport.STRAYS,
        "adaptive: where the field stops at the fine sites with min_neighbours or fewer points "
        "within their selection radius (set far, as the baseline's unselected sites): 'strays' "
        "(on clouds the outlier step dropped points from: the strays left by it are thin sets "
        "the fill joins into blobs; EVAL outliers wallhole CD x100 0.334 -> 0.326), 'always', "
        "'off' (the paper's fill between selected coarse sites; on clouds without strays a "
        "thin region's few points are surface: sparse truck 0.378 with it off, 0.390 on)",
    )
    gather_k: int = _opt(256, "nearest points gathered per query (patches subsample them)")
    refine_threshold: float | None = _opt(
        0.05, "adaptive: coarse queries with sigma above this refine their 3x3x3 block (None: off)"
    )
    refine_near: float = _opt(
        1.5,
        "adaptive, on noisy data (noise >= 0.2 voxel) and data as sparse as its grid "
        "(spacing >= 1.9 voxels): after the fill, evaluate the filled fine sites whose "
        "value is below this many voxels (the field the extractor moves through; 0: off, "
        "the paper's fill only)",
    )
    near_pass_sites: str = _opt(
        "all",
        "which filled sites the near-zero pass evaluates: all (below refine_near), or "
        "edges (only the edge midpoints among them; face and cell centres are filled "
        "again from them: fewer evaluations)",
    )
    refine_near_always: bool = _opt(
        False,
        "run the near-zero pass (refine_near) on every cloud, not only on noisy or sparse ones",
    )
    scale_k: int = _opt(
        16,
        "patch radius at least scale_c x the distance to the k-th nearest point, so thin parts "
        "of a scan keep full patches (0: the paper's fixed r0)",
    )
    scale_c: float = _opt(1.0, "factor on the k-th neighbour distance (see scale_k)")
    scale_cap: float = _opt(3.0, "the data-scaled radius is at most this many r0")
    tile_scale_cap: float | None = _opt(
        None,
        "in tiles: the data-scaled radius at most this many r0 (None: s_max, so the overlap "
        "stays 2 x 1.35 r0; the automatic tiles of an auto grid keep scale_cap and a wider "
        "overlap, so sparse parts keep their patches as on one grid)",
    )
    outliers: OutlierMode = _opt(
        OutlierMode.AUTO, "drop stray points before patching (auto|plane|off)"
    )
    seed: int = _opt(0, "seed of the random patch subsets")

    def __post_init__(self) -> None:
        object.__setattr__(self, "resolution", check_resolution(self.resolution, allow_auto=True))
        object.__setattr__(self, "max_resolution", check_resolution(self.max_resolution))
        m = self.max_auto_tiles
        if isinstance(m, bool) or not isinstance(m, int) or m < 0:
            _fail("max_auto_tiles", m, "an integer >= 0 (0: never tile)")
        c = self.max_auto_cost
        if isinstance(c, bool) or not isinstance(c, int | float) or not (1 <= c < math.inf):
            _fail("max_auto_cost", c, "a finite number >= 1")
        if not isinstance(self.min_neighbours, int) or self.min_neighbours < 0:
            _fail("min_neighbours", self.min_neighbours, "an integer >= 0")
        if not isinstance(self.gather_k, int) or self.gather_k < self.min_neighbours + 1:
            _fail("gather_k", self.gather_k, "an integer > min_neighbours")
        t = self.refine_threshold
        if t is not None and not (isinstance(t, int | float) and math.isfinite(t) and t >= 0):
            _fail("refine_threshold", t, "a finite number >= 0 or None")
        rn = self.refine_near
        if isinstance(rn, bool) or not isinstance(rn, int | float) or not 0 <= rn < math.inf:
            _fail("refine_near", rn, "a finite number >= 0 (0: off)")
        object.__setattr__(self, "outliers", _enum(OutlierMode, "outliers", self.outliers))
        object.__setattr__(
            self, "fine_support", _enum(FineSupport, "fine_support", self.fine_support)
        )
        if self.near_pass_sites not in ("all", "edges"):
            _fail("near_pass_sites", self.near_pass_sites, "all or edges")
        if not isinstance(self.refine_near_always, bool):
            _fail("refine_near_always", self.refine_near_always, "true or false")
        if isinstance(self.scale_k, bool) or not isinstance(self.scale_k, int) or self.scale_k < 0:
            _fail("scale_k", self.scale_k, "an integer >= 0 (0: off)")
        for name in ("scale_c", "scale_cap", "tile_scale_cap"):
            v = getattr(self, name)
            if v is None and name == "tile_scale_cap":
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not (0 < v < math.inf):
                _fail(name, v, "a finite number > 0" + (" or None" if name[0] == "t" else ""))
        if not isinstance(self.seed, int):
            _fail("seed", self.seed, "an integer")


@dataclass(frozen=True)
class RadiusConfig:
    """The patch radius r(sigma) = r0 s(sigma) (:mod:`pipeline.radius`)."""

    r0: float = _opt(0.018, "base patch radius at resolution 256, unit-cube units (LoSF)")
    s_max: float = _opt(1.35, "largest radius factor (flattest 10 % of queries)")
    s_min: float = _opt(2.0 / 3.0, "smallest radius factor (most curved 10 %)")
    alpha: float = _opt(0.5, "shape of s(sigma) between p10 and p40")
    beta: float = _opt(1.5, "shape of s(sigma) between p60 and p90")
    sigma_percentiles: tuple[float, float, float, float] | None = _opt(
        None, "fixed (p10, p40, p60, p90) of sigma instead of the cloud's own (tiles share them)"
    )
    noise_ratio: float = _opt(
        0.0,
        "the radius never falls below the data's noise / this (0.1: the largest noise-to-"
        "radius ratio the shipped weights were trained on); 0 (default): no floor, the "
        "paper's rule (on a cloud that is no surface, e.g. uniform noise, the floor's wide "
        "patches mesh a foam that passes the self-check)",
    )
    sigma_rule: SigmaRule = _opt(
        SigmaRule.DENOISED_REFINE,
        "surface variation sigma: 'denoised-refine' (default: the refinement test on sigma "
        "with the data's noise variance taken off each covariance eigenvalue, so noise does "
        "not trigger refinement; the radius schedule on the paper's), 'denoised' (both), "
        "'paper' (plain PCA for both)",
    )
    uniform_when_noisy: bool = _opt(
        True,
        "on noisy data (noise >= 0.2 voxel) the radius is r0 (s = 1) instead of the paper's "
        "r0 s(sigma): there sigma ranks the noise, and s_min patches hold more noise than the "
        "network was trained on; false: the paper's s(sigma) always",
    )
    shrink_only_sparse: bool = _opt(
        True,
        "the paper's smaller radius on curved patches (s < 1, down to s_min) only on clouds "
        "as sparse as their grid (spacing >= 1.9 voxels, pipeline.scale.is_sparse) and at the "
        "edge of a scan (edge_offset); elsewhere on denser clouds s >= 1 (16 EVAL clean "
        "clouds: the truck 0.284 -> 0.279, the dress 0.208 -> 0.205, docs/adaptive.md session "
        "12); false: the paper's s(sigma) everywhere",
    )
    edge_offset: float | None = _opt(
        0.9,
        "with shrink_only_sparse: a dense cloud's curved queries whose points' centroid lies "
        "more than this many radii from the query along the surface (past the edge of a scan, "
        "pipeline.curvature.tangential_offset) keep the paper's shrink, so the surface stops "
        "at the last points (Autzen tile: 3.6 m past them, as the paper's rule, against 21.9 m "
        "with None: no shrink on any of them)",
    )
    noisy_padding: NoisyPadding = _opt(
        NoisyPadding.STRAYS,
        "padding of short patches on noisy data (noise >= 0.2 voxel): 'strays' (the "
        "centroid where the outlier step dropped points, else the paper's rule: on every "
        "EVAL outliers cloud tried it wins, docs/adaptive.md session 8), 'paper' (duplicate "
        "the points where sigma > p60, else the centroid), 'centroid' (everywhere, the "
        "baseline's rule: there sigma ranks the noise, so the paper's rule picks at random), "
        "'denoised' (duplicate where the denoised sigma is above refine_threshold)",
    )
    robust_sigma: bool = _opt(
        False,
        "sigma refit without points beyond 2.5 sqrt(l0) of the first plane (stray points "
        "do not read as curvature; off by default: it also drops the far side of a pole "
        "thinner than the radius, whose cut then fails); false: the paper's plain PCA",
    )

    def __post_init__(self) -> None:
        for name in ("r0", "s_max", "s_min", "alpha", "beta", "noise_ratio"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                _fail(name, v, "a finite number")
        object.__setattr__(self, "sigma_rule", _enum(SigmaRule, "sigma_rule", self.sigma_rule))
        if not isinstance(self.uniform_when_noisy, bool):
            _fail("uniform_when_noisy", self.uniform_when_noisy, "true or false")
        if not isinstance(self.shrink_only_sparse, bool):
            _fail("shrink_only_sparse", self.shrink_only_sparse, "true or false")
        e = self.edge_offset
        if e is not None and (
            isinstance(e, bool) or not isinstance(e, int | float) or not 0 <= e < math.inf
        ):
            _fail("edge_offset", e, "a finite number >= 0 or None")
        object.__setattr__(
            self, "noisy_padding", _enum(NoisyPadding, "noisy_padding", self.noisy_padding)
        )
        if not 0 <= self.noise_ratio <= 1:
            _fail("noise_ratio", self.noise_ratio, "in [0, 1]")
        if not self.r0 > 0:
            _fail("r0", self.r0, "> 0")
        if not 0 < self.s_min <= 1 <= self.s_max:
            raise ConfigError(f"need 0 < s_min <= 1 <= s_max, got {self.s_min}, {self.s_max}")
        if self.sigma_percentiles is not None:
            try:
                p = tuple(float(v) for v in self.sigma_percentiles)
            except (TypeError, ValueError):
                p = ()
            if len(p) != 4 or not 0 <= p[0] <= p[1] <= p[2] <= p[3] <= 1 / 3:
                _fail("sigma_percentiles", self.sigma_percentiles, "4 ascending values in [0, 1/3]")
            object.__setattr__(self, "sigma_percentiles", p)

    def noise_floor(self, noise: float) -> float:
        """The smallest patch radius for data of this noise (unit-cube units): the
        network has never seen noise above ``noise_ratio`` of its radius, and a patch
        that small no longer averages the noise it holds."""
        return noise / self.noise_ratio if self.noise_ratio > 0 else 0.0

    def r0_at(self, resolution: int) -> float:
        """r0 at ``resolution`` (the same number of voxels at every resolution)."""
        return self.r0 * REFERENCE_RESOLUTION / resolution

    @property
    def max_factor(self) -> float:
        """The largest s(sigma): patches never reach beyond r0 * max_factor."""
        return max(self.s_max, 1.0)


@dataclass(frozen=True)
class FillConfig:
    """Filling of the fine sites the adaptive mode did not evaluate."""

    fill: FillRule = _opt(
        FillRule.KINK, "rule for unevaluated fine sites: kink-aware (default) or the paper's means"
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "fill", _enum(FillRule, "fill", self.fill))


@dataclass(frozen=True)
class ExtractConfig:
    """DCUDF mesh extraction (:mod:`pipeline.extract`)."""

    iso: float | None = _opt(
        None, "iso-value in grid spacings (None: 1.2 h, retried at 1.6/2.0 h when the cut fails)"
    )
    cut: bool = _opt(True, "min-cut the double cover to one layer (open surfaces)")
    whole_imbalance: float | None = _opt(
        None,
        "keep both layers of a sausage whose best cut is still this unbalanced (a tube a "
        "few voxels across: a double wall instead of a torn part; None: take the best cut)",
    )
    layer_choice: LayerChoice = _opt(
        LayerChoice.DATA,
        "which side of a clean cut is kept: data (the one leaving fewer points uncovered, "
        "default), geometry (the same layer whatever the cut's seed) or seed (the old rule)",
    )
    trim: float | None = _opt(
        1.5,
        "remove faces farther than this many max(spacing, voxel) from every input point: gaps "
        "up to twice that close, wider ones stay open (none: keep all)",
    )
    restore_tolerance: float | None = _opt(
        1.0,
        "after the cut, dropped cover faces come back next to input points farther than this "
        "many voxels from the kept ones (at most the self-check's tolerance, 2 x max(spacing, "
        "voxel)): the far side of a plate a few voxels thick (16 EVAL sparse clouds, mean CD "
        "x100 / F1 with 1.5: adaptive 0.2531 / 0.9309 -> 0.2521 / 0.9318, baseline 0.2547 -> "
        "0.2540); None: the self-check's tolerance (the previous rule)",
    )
    snap: bool = _opt(True, "move vertices onto local fits of the input points (sub-voxel)")
    snap_reach: float = _opt(
        3.0,
        "the snap moves a vertex at most one voxel, or up to this many where the field at the "
        "vertex is at least half the move (it was left off the surface: the two estimates "
        "agree); 1: the one-voxel cap everywhere (the previous rule)",
    )
    snap_fit: SnapFit = _opt(
        SnapFit.QUADRIC,
        "the snap's local fit: quadric (follows curvature, default) or plane (the previous "
        "rule: flat neighbourhoods only)",
    )
    retry_coarser: bool = _opt(
        True, "when the self-check fails, retry once on a grid half as fine and keep the better"
    )
    smooth: float = _opt(
        1.6,
        "blur the field before extraction by a Gaussian of this x noise / voxel voxels (at most "
        "0.8; a clean cloud is not blurred; 0: off, DCUDF on the raw field)",
    )

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "layer_choice", _enum(LayerChoice, "layer_choice", self.layer_choice)
        )
        object.__setattr__(self, "snap_fit", _enum(SnapFit, "snap_fit", self.snap_fit))
        wi = self.whole_imbalance
        if wi is not None and (
            isinstance(wi, bool) or not isinstance(wi, int | float) or not 0 < wi <= 1
        ):
            _fail("whole_imbalance", wi, "a number in (0, 1] or null")
        sr = self.snap_reach
        if isinstance(sr, bool) or not isinstance(sr, int | float) or not 1 <= sr < math.inf:
            _fail("snap_reach", sr, "a finite number >= 1")
        sm = self.smooth
        if isinstance(sm, bool) or not isinstance(sm, int | float) or not 0 <= sm < math.inf:
            _fail("smooth", sm, "a finite number >= 0")
        if self.iso is not None and not (
            isinstance(self.iso, int | float) and math.isfinite(self.iso) and self.iso > 0
        ):
            _fail("iso", self.iso, "a finite number > 0 or None")
        for name in ("trim", "restore_tolerance"):
            t = getattr(self, name)
            if t is not None and not (
                isinstance(t, int | float) and not isinstance(t, bool) and 0 < t < math.inf
            ):
                _fail(name, t, "a finite number > 0 or None")
        for name in ("cut", "snap", "retry_coarser"):
            if not isinstance(getattr(self, name), bool):
                _fail(name, getattr(self, name), "true or false")


@dataclass(frozen=True)
class RuntimeConfig:
    """Where the work runs and with which network."""

    device: str = _opt("auto", f"compute device: {DEVICE_HELP}")
    weights: str | None = _opt(None, "network weights (None: the shipped checkpoint)")

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "device", check_device(self.device))
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        if self.weights is not None and not isinstance(self.weights, str):
            object.__setattr__(self, "weights", str(self.weights))


def _enum(kind: type[StrEnum], name: str, value: Any) -> Any:
    try:
        return kind(value)
    except ValueError:
        allowed = ", ".join(m.value for m in kind)
        raise ConfigError(f"{name} must be one of {allowed}, got {value!r}") from None


_SECTIONS: dict[str, type] = {
    "sampling": SamplingConfig,
    "radius": RadiusConfig,
    "fill": FillConfig,
    "extract": ExtractConfig,
    "runtime": RuntimeConfig,
}


@dataclass(frozen=True)
class Option:
    """One flat option: its name, its section, default, type and help text."""

    name: str
    section: str | None  # None: top-level (mode)
    default: Any
    type: Any
    help: str
    public: bool


def _options() -> dict[str, Option]:
    out = {
        "mode": Option(
            "mode", None, Mode.ADAPTIVE, Mode, "adaptive scheme or the uniform LoSF baseline", True
        )
    }
    for section, cls in _SECTIONS.items():
        hints = get_type_hints(cls)
        for f in fields(cls):
            default = f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]
            out[f.name] = Option(
                f.name, section, default, hints[f.name], f.metadata["help"], f.metadata["public"]
            )
    return out


@dataclass(frozen=True)
class ReconstructConfig:
    """Every knob of :func:`pipeline.reconstruct.reconstruct`, frozen and valid.

    Build one with the defaults (``ReconstructConfig()``), from flat options
    (``ReconstructConfig.from_flat({"resolution": 128})``), or change one
    (``cfg.replace(mode="baseline")``). Derived values are properties, so no
    caller recomputes them with its own copy of a default.
    """

    mode: Mode = Mode.ADAPTIVE
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    radius: RadiusConfig = field(default_factory=RadiusConfig)
    fill: FillConfig = field(default_factory=FillConfig)
    extract: ExtractConfig = field(default_factory=ExtractConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", _enum(Mode, "mode", self.mode))

    # -- derived values -------------------------------------------------------
    @property
    def resolution(self) -> int:
        """The grid's resolution; with "auto", the finest the run may pick (what
        a tile plan or an overlap must allow for). :attr:`auto_resolution` tells."""
        r = self.sampling.resolution
        return self.sampling.max_resolution if r == AUTO else int(r)

    @property
    def auto_resolution(self) -> bool:
        return self.sampling.resolution == AUTO

    @property
    def r0(self) -> float:
        """r0 at this config's resolution, unit-cube units."""
        return self.radius.r0_at(self.resolution)

    @property
    def max_patch_radius(self) -> float:
        """The largest patch radius any query may use (unit-cube units): what a
        tile's overlap and the neighbour gathering must cover."""
        factor = 1.0 if self.mode is Mode.BASELINE else self.radius.max_factor
        if self.sampling.scale_k:  # the data-scaled radius may exceed r0 s_max
            factor = max(factor, self.sampling.scale_cap)
        return self.r0 * factor

    # -- flat views -------------------------------------------------------------
    @classmethod
    def from_flat(cls, values: Mapping[str, Any] | None = None, **more: Any) -> ReconstructConfig:
        """A config from flat option names (``OPTIONS``); ConfigError names an
        unknown option or a bad value."""
        merged = {**(values or {}), **more}
        unknown = sorted(set(merged) - set(OPTIONS))
        if unknown:
            raise ConfigError(f"unknown option(s) {unknown}; known: {sorted(OPTIONS)}")
        parts: dict[str, dict[str, Any]] = {name: {} for name in _SECTIONS}
        top: dict[str, Any] = {}
        for name, value in merged.items():
            opt = OPTIONS[name]
            (top if opt.section is None else parts[opt.section])[name] = value
        try:
            return cls(**top, **{s: _SECTIONS[s](**kw) for s, kw in parts.items()})
        except TypeError as exc:  # a wrong type deep in a comparison
            raise ConfigError(f"bad option value: {exc}") from None

    def replace(self, **flat: Any) -> ReconstructConfig:
        """A copy with some flat options changed (validated again)."""
        by_section: dict[str, dict[str, Any]] = {}
        top: dict[str, Any] = {}
        for name, value in flat.items():
            if name not in OPTIONS:
                raise ConfigError(f"unknown option {name!r}; known: {sorted(OPTIONS)}")
            s = OPTIONS[name].section
            (top if s is None else by_section.setdefault(s, {}))[name] = value
        sections = {s: replace(getattr(self, s), **kw) for s, kw in by_section.items()}
        return replace(self, **top, **sections)

    def to_flat(self) -> dict[str, Any]:
        """Flat option name -> JSON-ready value (the report's ``options``)."""
        out: dict[str, Any] = {}
        for name, opt in OPTIONS.items():
            v = self.mode if opt.section is None else getattr(getattr(self, opt.section), name)
            if isinstance(v, StrEnum):
                v = v.value
            elif isinstance(v, tuple):
                v = list(v)
            out[name] = v
        return out


#: Flat option name -> :class:`Option`, in a stable order (CLI, schema, report).
OPTIONS: dict[str, Option] = _options()
