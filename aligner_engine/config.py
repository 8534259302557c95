"""Registration configuration: frozen dataclasses, every tunable number with its default.

The defaults of the paper mode come from the paper (Huang et al., Sci Rep 14, 15017, 2024,
section "Improved registration algorithm based on PCA-ICP", experiments 1-3). The defaults of
the robust mode and of the trust thresholds were chosen from the measurements written up in
``docs/registration.md`` (real scans through ``aligner_engine.cases``).

Other engines keep their own configs in their own modules; this file holds only registration.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any, Literal

from aligner_engine.errors import AlignerInputError

Method = Literal["robust", "paper"]


@dataclass(frozen=True)
class GeometryChecks:
    """What ``register()`` checks on its arrays (file-level checks live in ``aligner_engine.io``,
    whose ``InputLimits`` uses the same counts)."""

    min_curve_points: int = 20
    min_model_points: int = 1000
    # Two PCA eigenvalues closer than this relative gap cannot be told apart: the axes they
    # give are arbitrary. The robust mode only needs the occlusal (third) axis to be distinct,
    # the paper mode needs all three.
    min_pca_eigen_gap: float = 0.02


@dataclass(frozen=True)
class PaperConfig:
    """The paper's PCA-ICP with the z-layer search (defaults from the paper)."""

    # Voxel of the model downsample: the paper does not give one. 0.5 mm measured best: 0.25
    # was slower and no more accurate; at 1.0 the point-to-point ICP fails the acceptance
    # limits more often and falls back to other states (2.6x slower).
    voxel_mm: float = 0.5

    # D: a PCA initial state whose max curve-to-model nearest distance exceeds this is rejected.
    max_initial_distance_mm: float = 14.0
    # One ICP layer ranks the surviving initial states (Table 5).
    rank_icp_iterations: int = 60
    # Z-layer search: translate along the model's PCA z over -range..+range in steps.
    z_range_mm: float = 7.5
    z_step_mm: float = 0.25
    layer_icp_iterations: int = 60
    # Acceptance limits of a state's best layer; when they fail, fall back to the next state.
    accept_max_mm: float = 1.0
    accept_mean_mm: float = 0.2
    # Refine the best layer against the model surface (the paper's section 3.5).
    refine_on_surface: bool = True


@dataclass(frozen=True)
class SearchConfig:
    """Robust mode: coarse global search around the PCA pose, scored with a distance field."""

    # Distance field voxel (mm) and the distance at which a point's cost stops growing.
    field_voxel_mm: float = 1.0
    truncation_mm: float = 3.0
    # In-plane rotation about the model's PCA z (full circle) and both z signs.
    angle_step_deg: float = 6.0
    both_z_signs: bool = True
    # Offsets in the model's PCA frame: in-plane (x, y) and along z.
    offset_range_mm: float = 14.0
    offset_step_mm: float = 2.0
    z_range_mm: float = 2.0
    z_step_mm: float = 2.0
    # Curve points used to score each hypothesis (evenly spread along the curve).
    score_points: int = 32
    # ICP is started from this many distinct best hypotheses.
    n_starts: int = 8
    # Two hypotheses closer than this are one start (non-maximum suppression).
    start_separation_deg: float = 15.0
    start_separation_mm: float = 4.0


@dataclass(frozen=True)
class IcpConfig:
    """ICP against the voxel-downsampled model (KD-tree built once per registration).

    Robust mode: every start gets ``point_iterations`` of trimmed point-to-point ICP; the
    ``finalists`` best then get ``plane_iterations`` of Huber point-to-plane.
    """

    point_iterations: int = 15
    plane_iterations: int = 10
    finalists: int = 3
    # Correspondences farther than this are not used (mm); shrinks to the final value.
    max_correspondence_mm: float = 3.0
    final_correspondence_mm: float = 1.0
    huber_mm: float = 0.1
    # Stop when the update moves no curve point more than this (mm). The paper mode's ICP
    # uses it too (the paper runs 60 iterations; a converged ICP would not move anyway).
    convergence_mm: float = 1e-4
    # Curve points used for the multi-start ICP (the final refinement uses all).
    max_points: int = 100


@dataclass(frozen=True)
class RefineConfig:
    """Final refinement against the model surface (triangles, or cloud points + normals)."""

    # Iterations of each phase: first on the nearest samples' tangent planes until no point
    # moves more than coarse_convergence_mm, then on the fitted cloud surface (a mesh needs
    # only the first: it is exact).
    iterations: int = 15
    coarse_convergence_mm: float = 1e-4
    fine_iterations: int = 3
    convergence_mm: float = 1e-6
    # On a point cloud the surface near a query is fitted to this many nearest samples:
    # "normals" (mean point and normal), "plane" (weighted PCA plane) or "quadric" (quadratic
    # height field over that plane). Worst clean-case errors measured (docs/registration.md):
    # nearest sample's tangent plane 0.012 mm, plane of 8 0.012 mm, quadric of 12 0.007 mm.
    cloud_neighbours: int = 12
    cloud_fit: str = "quadric"
    # A cloud's full-resolution points in the voxels within this of the ICP result are the
    # refinement's surface (the refinement moves the curve by well under 0.5 mm).
    local_radius_mm: float = 1.0
    # Huber scale = max(huber_noise_factor * noise, huber_min_mm); points beyond
    # reject_mm from the surface get weight zero (outliers).
    huber_noise_factor: float = 2.0
    huber_min_mm: float = 0.02
    reject_mm: float = 0.5


@dataclass(frozen=True)
class TrustConfig:
    """Scores, trust figures and the status decision (see docs/registration.md)."""

    # A curve point within this of the surface (or of inlier_noise_factor * noise) is an inlier.
    inlier_mm: float = 0.2
    inlier_noise_factor: float = 4.0
    # Noise the data shows (curve roughness) is never taken below this floor (mm).
    noise_floor_mm: float = 0.01
    # Savitzky-Golay window (points) and order used to estimate the curve's noise.
    noise_window: int = 11
    noise_polyorder: int = 3
    # Solutions more than this far from the best are in a different basin.
    basin_mm: float = 1.0
    basin_deg: float = 2.0
    # needs_review when the best rival scores within this ratio of the best.
    min_ambiguity_ratio: float = 1.5
    # The best rivals (distinct basins) refined and scored, and their refinement iterations.
    rivals_refined: int = 2
    rival_iterations: int = 8
    # needs_review when the inlier surface residual exceeds this many times the noise.
    max_residual_ratio: float = 3.0
    # needs_review when fewer curve points than this are inliers.
    min_inlier_fraction: float = 0.9
    # needs_review when any curve point is farther than this from the surface (mm).
    max_distance_mm: float = 0.5
    # needs_review when the largest gap between consecutive curve points exceeds this
    # fraction of the curve's length (a missing stretch).
    max_gap_fraction: float = 0.03
    # failed: too few inliers, or a robust surface-distance sigma this large (mm).
    fail_inlier_fraction: float = 0.5
    fail_sigma_mm: float = 0.5


@dataclass(frozen=True)
class RegistrationConfig:
    """Everything ``register()`` needs to know; the defaults are the robust method."""

    method: Method = "robust"
    # Voxel of the model downsample (robust mode) for the PCA, the distance field's points,
    # ICP and the rival scores; the final refinement and scores use the full surface. 1.0 mm
    # was as accurate as 0.5 and 0.25 mm and the fastest (bench/registration.py
    # --voxel-sweep, docs/registration.md); the paper mode has its own (PaperConfig.voxel_mm).
    voxel_mm: float = 1.0
    checks: GeometryChecks = field(default_factory=GeometryChecks)
    paper: PaperConfig = field(default_factory=PaperConfig)
    search: SearchConfig = field(default_factory=SearchConfig)
    icp: IcpConfig = field(default_factory=IcpConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    trust: TrustConfig = field(default_factory=TrustConfig)

    def __post_init__(self) -> None:
        if self.method not in ("robust", "paper"):
            raise AlignerInputError(
                "config.method", f"must be robust or paper, not {self.method!r}"
            )
        if self.refine.cloud_fit not in ("normals", "plane", "quadric"):
            raise AlignerInputError(
                "config.refine.cloud_fit",
                f"must be normals, plane or quadric, not {self.refine.cloud_fit!r}",
            )
        _check_positive(self, "config")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready nested dict of every field."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RegistrationConfig:
        """Build from a (possibly partial) nested dict; unknown keys are an AlignerInputError."""
        return _build(cls, data, "config")


def _build(cls: type, data: Mapping[str, Any], where: str) -> Any:
    if not isinstance(data, Mapping):
        raise AlignerInputError(where, f"must be a table of fields, not {type(data).__name__}")
    known = {f.name: f for f in fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in known:
            raise AlignerInputError(f"{where}.{key}", f"unknown field (known: {', '.join(known)})")
        default = getattr(cls(), key)
        if dataclasses.is_dataclass(default):
            kwargs[key] = _build(type(default), value, f"{where}.{key}")
        else:
            kwargs[key] = _coerce(value, default, f"{where}.{key}")
    try:
        return cls(**kwargs)
    except AlignerInputError:
        raise
    except (TypeError, ValueError) as exc:
        raise AlignerInputError(where, str(exc)) from None


def _coerce(value: Any, default: Any, where: str) -> Any:
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise AlignerInputError(where, f"must be true or false, not {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise AlignerInputError(where, f"must be an integer, not {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise AlignerInputError(where, f"must be a number, not {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise AlignerInputError(where, f"must be a string, not {value!r}")
        return value
    return value


def _check_positive(obj: Any, where: str) -> None:
    """Every number in the config must be finite and > 0 (a zero step or size is a typo)."""
    for f in fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            _check_positive(value, f"{where}.{f.name}")
        elif isinstance(value, bool | str):
            continue
        elif isinstance(value, int | float) and not (value > 0 and value < float("inf")):
            raise AlignerInputError(f"{where}.{f.name}", f"must be a positive number, not {value}")
