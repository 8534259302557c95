"""The result's scores, its trust figures and its status.

Distances come from :class:`aligner_engine.surface.Surface` (the mesh when triangles are
given, otherwise the full-resolution cloud with its normals). Thresholds live in
:class:`TrustConfig`; how their defaults were measured is in ``docs/registration.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from aligner_engine.config import TrustConfig
from aligner_engine.se3 import PoseError

Status = Literal["ok", "needs_review", "failed"]


@dataclass(frozen=True)
class RegistrationScores:
    """Distances (mm) from the registered curve points to the model surface."""

    mean_mm: float
    max_mm: float
    p95_mm: float
    rms_mm: float
    inlier_fraction: float
    inlier_rms_mm: float
    robust_sigma_mm: float
    n_points: int


@dataclass(frozen=True)
class TrustFigures:
    """How far the result can be trusted (docs/registration.md explains each figure).

    ambiguity_ratio : best rival score in another basin / best score (None: no rival found).
    residual_ratio : robust sigma of the surface distances (1.4826 median) / noise_mm.
    noise_mm : noise the curve itself shows (robust Savitzky-Golay residual), floored.
    constraint_ratio : min / max eigenvalue of the point-to-plane normal matrix (reported only).
    gap_fraction : largest gap between consecutive curve points / curve length.
    """

    ambiguity_ratio: float | None
    best_score_mm: float
    rival_score_mm: float | None
    residual_ratio: float
    noise_mm: float
    inlier_fraction: float
    constraint_ratio: float
    gap_fraction: float
    n_solutions: int


def inlier_threshold_mm(noise_mm: float, config: TrustConfig) -> float:
    """Distance under which a curve point counts as on the surface."""
    return max(config.inlier_mm, config.inlier_noise_factor * noise_mm)


def compute_scores(
    distances: np.ndarray, noise_mm: float, config: TrustConfig
) -> RegistrationScores:
    """distances : (n,) surface distances of the registered curve points."""
    inliers = distances <= inlier_threshold_mm(noise_mm, config)
    inlier_d = distances[inliers]
    return RegistrationScores(
        mean_mm=float(distances.mean()),
        max_mm=float(distances.max()),
        p95_mm=float(np.percentile(distances, 95)),
        rms_mm=float(np.sqrt((distances**2).mean())),
        inlier_fraction=float(inliers.mean()),
        inlier_rms_mm=float(np.sqrt((inlier_d**2).mean()))
        if len(inlier_d)
        else float(distances.mean()),
        # 1.4826 x median |d| estimates the noise sigma across the surface when the pose is
        # right; outliers and a missing stretch barely move it, a wrong pose inflates it.
        robust_sigma_mm=1.4826 * float(np.median(distances)),
        n_points=len(distances),
    )


def trimmed_score_mm(distances: np.ndarray, keep: float = 0.9) -> float:
    """Mean of the smallest ``keep`` fraction of distances: outliers do not decide rankings."""
    k = max(1, round(keep * len(distances)))
    return float(np.partition(distances, k - 1)[:k].mean())


def curve_noise_mm(curve: np.ndarray, config: TrustConfig) -> float:
    """Per-axis noise sigma the curve shows: robust residual of a local cubic along the loop.

    curve : (n, 3) ordered closed polyline. The residual of a Savitzky-Golay fit has variance
    sigma² (1 - c0) for white noise (c0 = the filter's centre weight), which is undone here.
    """
    half = max(1, min(config.noise_window, len(curve) - 1) // 2)
    order = min(config.noise_polyorder, 2 * half - 1)
    weights = savitzky_golay_weights(half, order)
    offsets = np.arange(-half, half + 1)
    neighbours = curve[(np.arange(len(curve))[:, None] + offsets[None, :]) % len(curve)]
    smooth = np.einsum("k,nkd->nd", weights, neighbours)
    c0 = float(weights[half])
    residual = (curve - smooth).ravel()
    sigma = 1.4826 * float(np.median(np.abs(residual))) / np.sqrt(max(1.0 - c0, 1e-6))
    return max(sigma, config.noise_floor_mm)


def savitzky_golay_weights(half: int, order: int) -> np.ndarray:
    """Centre-point weights (2 half + 1,) of a least-squares polynomial of ``order``.

    The same numbers as scipy.signal.savgol_coeffs(2 half + 1, order) (a test checks it);
    written out because importing scipy.signal alone costs about a second of CLI start-up.
    """
    x = np.arange(-half, half + 1, dtype=np.float64)
    vandermonde = x[:, None] ** np.arange(order + 1)[None, :]
    return np.linalg.pinv(vandermonde)[0]


def gap_fraction(curve: np.ndarray) -> float:
    """Largest step between consecutive points of the closed loop / the loop's length."""
    steps = np.linalg.norm(np.roll(curve, -1, axis=0) - curve, axis=1)
    total = float(steps.sum())
    return float(steps.max()) / total if total > 0 else 0.0


def decide_status(
    scores: RegistrationScores, trust: TrustFigures, config: TrustConfig
) -> tuple[Status, tuple[str, ...]]:
    """ok only when every figure is inside its limit; reasons name each limit that is not."""
    if scores.inlier_fraction < config.fail_inlier_fraction or (
        scores.robust_sigma_mm > config.fail_sigma_mm
    ):
        return "failed", ("no_fit",)
    reasons: list[str] = []
    if trust.ambiguity_ratio is not None and trust.ambiguity_ratio < config.min_ambiguity_ratio:
        reasons.append("ambiguous")
    if trust.residual_ratio > config.max_residual_ratio:
        reasons.append("residual_high")
    if trust.gap_fraction > config.max_gap_fraction:
        reasons.append("partial_curve")
    if scores.inlier_fraction < config.min_inlier_fraction:
        reasons.append("low_inlier_fraction")
    if scores.max_mm > config.max_distance_mm:
        reasons.append("distance_over_limit")
    return ("needs_review" if reasons else "ok"), tuple(reasons)


def pose_is_right(error: PoseError, noise_sigma_mm: float) -> bool:
    """The success criterion against ground truth: rotation < 0.5° and max curve-point
    error < 0.2 mm + 3 sigma (sigma: the noise put on the curve)."""
    return error.rotation_deg < 0.5 and error.max_point_error_mm < 0.2 + 3.0 * noise_sigma_mm
