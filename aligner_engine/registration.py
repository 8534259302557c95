"""Register a trim line to a dental model: ``register(model, curve, config) -> result``.

Two methods (``RegistrationConfig.method``):

- ``paper``: the paper's PCA-ICP, faithfully: voxel downsample, PCA frames, four initial
  states (reject by the max-distance threshold D, rank by one ICP layer), the z-layer search
  with point-to-point ICP from every layer, fall back to the next state when the best layer
  fails the acceptance limits; then refinement and scores against the surface.
- ``robust`` (default): PCA, a global in-plane search (rotation about the PCA z axis over the
  full circle, both z signs, in-plane and z offsets) scored with a distance field, robust ICP
  from the best few distinct starts, Huber point-to-plane / point-to-triangle refinement.

Both end with surface scores, trust figures and a status (:mod:`aligner_engine.scoring`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

from aligner_engine import __version__
from aligner_engine.config import RegistrationConfig
from aligner_engine.distance_field import DistanceField
from aligner_engine.errors import AlignerInputError
from aligner_engine.icp import (
    PointTarget,
    RefineResult,
    icp_point_to_plane,
    icp_point_to_point,
    icp_trimmed,
    refine_on_surface,
)
from aligner_engine.io import Model
from aligner_engine.pca import PcaFrame, check_distinct_axes, initial_states, pca_frame
from aligner_engine.scoring import (
    RegistrationScores,
    Status,
    TrustFigures,
    compute_scores,
    curve_noise_mm,
    decide_status,
    gap_fraction,
    inlier_threshold_mm,
    trimmed_score_mm,
)
from aligner_engine.se3 import apply_T, invert_T, pose_error
from aligner_engine.search import (
    LayerScore,
    global_search,
    max_nearest_distance,
    z_layer_search,
)
from aligner_engine.stopwatch import Stopwatch
from aligner_engine.surface import Surface, mesh_surface_of, voxel_downsample

__all__ = ["LayerScore", "RegistrationResult", "RegistrationScores", "TrustFigures", "register"]

Progress = Callable[[str, float], None]
DEFAULT_CONFIG = RegistrationConfig()
# Voxels looked for in a ball around each curve point (enough for 1 mm balls of 1 mm voxels).
_BALL_VOXELS = 16


@dataclass(frozen=True)
class RegistrationResult:
    """What a registration found and how far to trust it.

    T_model_curve : (4, 4) float64, maps curve coordinates into the model frame.
    registered_curve : (n, 3) float64, the input curve mapped into the model frame.
    chosen_state : the PCA initial state (paper) or the search hypothesis (robust) it came from.
    best_dz_mm : z offset of the best layer (paper) or of the best start (robust).
    layers : the paper's per-layer table (empty in robust mode).
    """

    status: Status
    reasons: tuple[str, ...]
    T_model_curve: np.ndarray
    registered_curve: np.ndarray
    method: Literal["robust", "paper"]
    chosen_state: str
    best_dz_mm: float
    layers: tuple[LayerScore, ...]
    scores: RegistrationScores
    trust: TrustFigures
    timings_s: Mapping[str, float]
    engine_version: str
    config: RegistrationConfig = field(default_factory=RegistrationConfig)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (nested lists for arrays)."""
        return {
            "status": self.status,
            "reasons": list(self.reasons),
            "T_model_curve": self.T_model_curve.tolist(),
            "method": self.method,
            "chosen_state": self.chosen_state,
            "best_dz_mm": self.best_dz_mm,
            "layers": [
                {
                    "dz_mm": x.dz_mm,
                    "mean_mm": x.mean_mm,
                    "max_mm": x.max_mm,
                    "iterations": x.iterations,
                }
                for x in self.layers
            ],
            "scores": dict(vars(self.scores)),
            "trust": dict(vars(self.trust)),
            "timings_s": dict(self.timings_s),
            "engine_version": self.engine_version,
            "config": self.config.to_dict(),
            "registered_curve": self.registered_curve.tolist(),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RegistrationResult:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(
                status=d["status"],
                reasons=tuple(d["reasons"]),
                T_model_curve=np.asarray(d["T_model_curve"], dtype=np.float64).reshape(4, 4),
                registered_curve=np.asarray(d["registered_curve"], dtype=np.float64).reshape(-1, 3),
                method=d["method"],
                chosen_state=str(d["chosen_state"]),
                best_dz_mm=float(d["best_dz_mm"]),
                layers=tuple(LayerScore(**x) for x in d["layers"]),
                scores=RegistrationScores(**d["scores"]),
                trust=TrustFigures(**d["trust"]),
                timings_s={str(k): float(v) for k, v in d["timings_s"].items()},
                engine_version=str(d["engine_version"]),
                config=RegistrationConfig.from_dict(d["config"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise AlignerInputError("registration result", f"not a valid result: {exc}") from None


@dataclass(frozen=True)
class _Prepared:
    """Model structures built once per registration."""

    target: PointTarget  # voxel-downsampled points + normals, KD-tree
    coarse_surface: Surface  # the same points as a surface (tangent planes): ranks rivals
    mesh_surface: Surface | None  # the whole mesh, when triangles are given
    points: np.ndarray  # (n, 3) full-resolution model points
    normals: np.ndarray  # (n, 3)
    voxel_of_point: np.ndarray  # (n,) index of each model point's voxel in target.points
    model_frame: PcaFrame
    curve_frame: PcaFrame

    def surface_near(self, curve_in_model: np.ndarray, config: RegistrationConfig) -> Surface:
        """The model surface for the final refinement and scores: the mesh, or the
        full-resolution cloud within ``refine.local_radius_mm`` of the curve (a KD-tree over
        those points only is several times cheaper to build than over the whole cloud)."""
        if self.mesh_surface is not None:
            return self.mesh_surface
        # The voxels within the radius of some curve point: a ball around every curve point,
        # as the k nearest voxels within it (a ball holds a few voxels); a ball that fills all
        # k may hold more, and then a tree over the curve is queried by every voxel instead.
        radius = config.refine.local_radius_mm
        d, idx = self.target.neighbours(curve_in_model, _BALL_VOXELS, within_mm=radius)
        near = np.zeros(len(self.target.points), dtype=bool)
        if np.isfinite(d[:, -1]).any():
            to_curve, _ = PointTarget.build(curve_in_model).nearest(self.target.points, radius)
            near = np.isfinite(to_curve)
        else:
            near[idx[np.isfinite(d)]] = True
        keep = np.flatnonzero(near[self.voxel_of_point])  # rows: a mask of (n, 3) is slower
        r = config.refine
        if len(keep) < r.cloud_neighbours:  # nothing near the curve: the scores will say so
            return Surface(self.points, self.normals, None, r.cloud_neighbours, r.cloud_fit)
        points, normals = np.take(self.points, keep, axis=0), np.take(self.normals, keep, axis=0)
        return Surface(points, normals, None, r.cloud_neighbours, r.cloud_fit)


@dataclass
class _Candidate:
    T_model_curve: np.ndarray
    score_mm: float
    label: str
    dz_mm: float


def register(
    model: Model,
    curve: np.ndarray,
    config: RegistrationConfig = DEFAULT_CONFIG,
    progress: Progress | None = None,
) -> RegistrationResult:
    """Find T_model_curve for curve (n, 3) on the model; score it and decide its status.

    Raises AlignerInputError when the geometry cannot be registered (too few or non-finite
    points, a degenerate PCA). ``progress(stage, fraction)`` is called during the stages.
    """
    start = time.perf_counter()
    watch = Stopwatch()
    report = progress or (lambda stage, fraction: None)
    curve = np.ascontiguousarray(curve, dtype=np.float64)
    _check_inputs(model, curve, config)
    prepared = _prepare(model, curve, config)
    watch.lap("prepare")
    report("prepare", 1.0)

    if config.method == "paper":
        best, candidates, layers = _paper(prepared, curve, config, report, watch)
    else:
        best, candidates = _robust(prepared, curve, config, report, watch)
        layers = ()

    noise = curve_noise_mm(curve, config.trust)
    T, A = best.T_model_curve, np.zeros((6, 6))
    surface = prepared.surface_near(apply_T(T, curve), config)
    if config.method == "robust" or config.paper.refine_on_surface:
        (refined,) = _refine(surface, curve, T[None], noise, config)
        T, A = refined.T_model_curve, refined.normal_matrix
    watch.lap("refine")
    report("refine", 1.0)

    registered = apply_T(T, curve)
    distances = surface.match(registered).distances
    scores = compute_scores(distances, noise, config.trust)
    # Best and rivals are compared on the same surface (the downsampled model's tangent
    # planes, which covers every basin); the noise floor keeps the ratio honest when the
    # best's score is down at that surface's own approximation error.
    best_score = trimmed_score_mm(prepared.coarse_surface.match(registered).distances)
    rival_score, n_solutions = _rival_score(prepared, curve, T, candidates, noise, config)
    eig = np.linalg.eigvalsh(A) if A.any() else np.zeros(6)
    trust = TrustFigures(
        ambiguity_ratio=(
            None
            if rival_score is None
            else rival_score / max(best_score, config.trust.noise_floor_mm)
        ),
        best_score_mm=best_score,
        rival_score_mm=rival_score,
        residual_ratio=scores.robust_sigma_mm / noise,
        noise_mm=noise,
        inlier_fraction=scores.inlier_fraction,
        constraint_ratio=float(eig[0] / eig[-1]) if eig[-1] > 0 else 0.0,
        gap_fraction=gap_fraction(curve),
        n_solutions=n_solutions,
    )
    status, reasons = decide_status(scores, trust, config.trust)
    if best.label == "none":
        status, reasons = "failed", ("no_initial_state", *reasons)
    watch.lap("score")
    report("score", 1.0)
    timings = dict(watch.timings)
    timings["total"] = time.perf_counter() - start
    return RegistrationResult(
        status=status,
        reasons=reasons,
        T_model_curve=T,
        registered_curve=registered,
        method=config.method,
        chosen_state=best.label,
        best_dz_mm=best.dz_mm,
        layers=layers,
        scores=scores,
        trust=trust,
        timings_s=timings,
        engine_version=__version__,
        config=config,
    )


def _check_inputs(model: Model, curve: np.ndarray, config: RegistrationConfig) -> None:
    checks = config.checks
    name = model.name or "model"
    points = np.asarray(model.points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise AlignerInputError(name, f"model points must be (n, 3), not {points.shape}")
    if curve.ndim != 2 or curve.shape[1] != 3:
        raise AlignerInputError("curve", f"curve points must be (n, 3), not {curve.shape}")
    if len(points) < checks.min_model_points:
        raise AlignerInputError(
            name, f"only {len(points)} model points; at least {checks.min_model_points} needed"
        )
    if len(curve) < checks.min_curve_points:
        raise AlignerInputError(
            "curve", f"only {len(curve)} curve points; at least {checks.min_curve_points} needed"
        )
    if not np.isfinite(points).all():
        raise AlignerInputError(name, "model points contain NaN or infinite values")
    if not np.isfinite(curve).all():
        raise AlignerInputError("curve", "curve points contain NaN or infinite values")
    if model.normals is None and model.triangles is None:
        raise AlignerInputError(name, "a point-cloud model needs normals")


def _prepare(model: Model, curve: np.ndarray, config: RegistrationConfig) -> _Prepared:
    name = model.name or "model"
    points = np.asarray(model.points, dtype=np.float64)
    normals = model.normals
    if normals is None:  # a mesh without normals: area-weighted vertex normals from the faces
        assert model.triangles is not None
        normals = _vertex_normals(points, np.asarray(model.triangles))
    paper = config.method == "paper"
    voxel_mm = config.paper.voxel_mm if paper else config.voxel_mm
    ds_points, ds_normals, voxel_of_point = voxel_downsample(points, np.asarray(normals), voxel_mm)
    model_frame = pca_frame(ds_points)
    check_distinct_axes(model_frame, name, config.checks.min_pca_eigen_gap, all_axes=paper)
    curve_frame = pca_frame(curve)
    check_distinct_axes(curve_frame, "curve", config.checks.min_pca_eigen_gap, all_axes=paper)
    target = PointTarget.build(ds_points, ds_normals)
    return _Prepared(
        target=target,
        coarse_surface=Surface.from_target(target),
        mesh_surface=None if model.triangles is None else mesh_surface_of(model),
        points=points,
        normals=np.asarray(normals, dtype=np.float64),
        voxel_of_point=voxel_of_point,
        model_frame=model_frame,
        curve_frame=curve_frame,
    )


def _vertex_normals(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    p = points[triangles]
    face = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    normals = np.zeros_like(points)
    for k in range(3):
        np.add.at(normals, triangles[:, k], face)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.where(length > 0, length, 1.0)


def _robust(
    prepared: _Prepared,
    curve: np.ndarray,
    config: RegistrationConfig,
    report: Progress,
    watch: Stopwatch,
) -> tuple[_Candidate, list[_Candidate]]:
    s, ic = config.search, config.icp
    mf, cf = prepared.model_frame, prepared.curve_frame
    T_mpca_model = invert_T(mf.T_cloud_pca)
    field_ = DistanceField.build(
        apply_T(T_mpca_model, prepared.target.points),
        s.field_voxel_mm,
        margin_mm=s.truncation_mm + s.field_voxel_mm,
    )
    T_cpca_curve = invert_T(cf.T_cloud_pca)
    hypotheses = global_search(
        field_,
        apply_T(T_cpca_curve, _subsample(curve, s.score_points)),
        mf.T_cloud_pca,
        T_cpca_curve,
        s,
        report,
    )
    watch.lap("search")
    sub = _subsample(curve, ic.max_points)
    trimmed = icp_trimmed(
        prepared.target,
        sub,
        np.array([h.T_model_curve for h in hypotheses]).reshape(-1, 4, 4),
        ic.point_iterations,
        ic.max_correspondence_mm,
        ic.final_correspondence_mm,
        ic.convergence_mm,
    )
    coarse = [
        (_target_score(prepared.target, sub, r.T_model_curve), i, r.T_model_curve)
        for i, r in enumerate(trimmed)
    ]
    report("icp", 0.7)
    coarse.sort(key=lambda x: x[0])
    finalists = coarse[: ic.finalists]
    plane_results = icp_point_to_plane(
        prepared.target,
        sub,
        np.array([T for _, _, T in finalists]).reshape(-1, 4, 4),
        ic.plane_iterations,
        ic.final_correspondence_mm,
        ic.huber_mm,
        ic.convergence_mm,
    )
    candidates: list[_Candidate] = []
    for (_, i, _), r in zip(finalists, plane_results, strict=True):
        h = hypotheses[i]
        label = f"{'flipped' if h.flipped else 'upright'} {h.angle_deg:g}deg"
        score = _target_score(prepared.target, sub, r.T_model_curve)
        candidates.append(_Candidate(r.T_model_curve, score, label, float(h.offset_mm[2])))
    report("icp", 1.0)
    # The starts that did not make the final round still count as (unrefined) rivals.
    for score, i, T in coarse[ic.finalists :]:
        candidates.append(_Candidate(T, score, f"start {i}", float(hypotheses[i].offset_mm[2])))
    watch.lap("icp")
    best = min(candidates[: ic.finalists], key=lambda c: c.score_mm)
    return best, candidates


def _subsample(curve: np.ndarray, count: int) -> np.ndarray:
    """``count`` points evenly spread along the ordered curve (all when it has fewer)."""
    return curve[np.linspace(0, len(curve) - 1, min(count, len(curve))).astype(np.int64)]


def _target_score(target: PointTarget, curve: np.ndarray, T: np.ndarray) -> float:
    """Trimmed mean tangent-plane distance to the downsampled model, each point's term capped
    at 3 mm (ranks ICP results)."""
    moved = apply_T(T, curve)
    distances, indices = target.nearest(moved, within_mm=3.0)
    assert target.normals is not None
    along = np.abs(((moved - target.points[indices]) * target.normals[indices]).sum(axis=1))
    return trimmed_score_mm(np.where(distances < 1.0, along, np.minimum(distances, 3.0)))


def _paper(
    prepared: _Prepared,
    curve: np.ndarray,
    config: RegistrationConfig,
    report: Progress,
    watch: Stopwatch,
) -> tuple[_Candidate, list[_Candidate], tuple[LayerScore, ...]]:
    p = config.paper
    target = prepared.target
    states = initial_states(prepared.curve_frame, prepared.model_frame)
    kept = {
        name: T
        for name, T in states.items()
        if max_nearest_distance(target, curve, T) <= p.max_initial_distance_mm
    }
    if not kept:
        watch.lap("search")
        T = states["aligned"]
        return _Candidate(T, float("inf"), "none", 0.0), [], ()
    ranked = []
    for name, T in kept.items():
        r = icp_point_to_point(target, curve, T, p.rank_icp_iterations, config.icp.convergence_mm)
        ranked.append((r.mean_mm, name))
    ranked.sort()
    z_axis = prepared.model_frame.axes[:, 2]
    candidates: list[_Candidate] = []
    chosen: tuple[_Candidate, tuple[LayerScore, ...]] | None = None
    for _, name in ranked:
        search = z_layer_search(
            target, curve, kept[name], z_axis, p, config.icp.convergence_mm, report
        )
        for layer, pose in zip(search.layers, search.poses, strict=True):
            candidates.append(_Candidate(pose, layer.mean_mm, name, layer.dz_mm))
        best_layer = min(search.layers, key=lambda x: x.mean_mm)
        this = _Candidate(search.T_model_curve, best_layer.mean_mm, name, search.best_dz_mm)
        if chosen is None or this.score_mm < chosen[0].score_mm:
            chosen = (this, search.layers)
        if best_layer.max_mm <= p.accept_max_mm and best_layer.mean_mm <= p.accept_mean_mm:
            chosen = (this, search.layers)
            break  # accepted; otherwise fall back to the next state
    watch.lap("search")
    assert chosen is not None
    return chosen[0], candidates, chosen[1]


def _refine(
    surface: Surface,
    curve: np.ndarray,
    T_starts: np.ndarray,
    noise: float,
    config: RegistrationConfig,
    fine: bool = True,
) -> list[RefineResult]:
    """Converge on the cheap surface first, then (``fine``) finish on the fitted one; from
    every start (k, 4, 4) at once."""
    r = config.refine
    huber_mm = max(r.huber_noise_factor * noise, r.huber_min_mm)
    reject_mm = max(r.reject_mm, inlier_threshold_mm(noise, config.trust))
    coarse = surface.coarse()
    first_tolerance = r.convergence_mm if coarse is surface else r.coarse_convergence_mm
    results = refine_on_surface(
        coarse, curve, T_starts, r.iterations, first_tolerance, huber_mm, reject_mm
    )
    if fine and coarse is not surface:
        finer = refine_on_surface(
            surface,
            curve,
            np.array([x.T_model_curve for x in results]),
            r.fine_iterations,
            r.convergence_mm,
            huber_mm,
            reject_mm,
        )
        results = [
            RefineResult(b.T_model_curve, a.iterations + b.iterations, b.normal_matrix)
            for a, b in zip(results, finer, strict=True)
        ]
    return results


def _rival_score(
    prepared: _Prepared,
    curve: np.ndarray,
    T_best: np.ndarray,
    candidates: list[_Candidate],
    noise: float,
    config: RegistrationConfig,
) -> tuple[float | None, int]:
    """Best trimmed surface score among solutions in another basin (refined like the best).

    Returns (score or None when every solution fell into the best one's basin, number of
    distinct basins found including the best).
    """
    t = config.trust
    # Basins are told apart on the ICP subsample (evenly spread: the same max displacement).
    sub = _subsample(curve, config.icp.max_points)
    basins: list[np.ndarray] = [T_best]
    for c in sorted(candidates, key=lambda c: c.score_mm):
        if all(_other_basin(c.T_model_curve, T, sub, t.basin_mm, t.basin_deg) for T in basins):
            basins.append(c.T_model_curve)
    rival_config = replace(config, refine=replace(config.refine, iterations=t.rival_iterations))
    rivals = np.array(basins[1 : 1 + t.rivals_refined]).reshape(-1, 4, 4)
    # Refined on the ICP subsample (cheap), scored on every point like the best.
    refined = _refine(prepared.coarse_surface, sub, rivals, noise, rival_config, False)
    # A rival that refinement pulled into the best basin is not a rival.
    kept = [
        x.T_model_curve
        for x in refined
        if _other_basin(x.T_model_curve, T_best, sub, t.basin_mm, t.basin_deg)
    ]
    on_rivals = apply_T(np.array(kept).reshape(-1, 4, 4), curve).reshape(-1, 3)
    distances = prepared.coarse_surface.match(on_rivals).distances.reshape(-1, len(curve))
    scores = [trimmed_score_mm(d) for d in distances]
    return (min(scores) if scores else None), len(basins)


def _other_basin(
    T_a: np.ndarray, T_b: np.ndarray, curve: np.ndarray, mm: float, deg: float
) -> bool:
    e = pose_error(T_a, T_b, curve)
    return e.max_point_error_mm > mm or e.rotation_deg > deg
