"""Surface distances, scores, the curve's own noise level, gaps, and the status decision."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from aligner_engine.config import TrustConfig
from aligner_engine.scoring import (
    RegistrationScores,
    Surface,
    TrustFigures,
    compute_scores,
    curve_noise_mm,
    decide_status,
    gap_fraction,
    pose_is_right,
    savitzky_golay_weights,
    trimmed_score_mm,
)
from aligner_engine.se3 import PoseError


def _plane_mesh() -> tuple[np.ndarray, np.ndarray]:
    x, y = np.meshgrid(np.arange(0, 11.0), np.arange(0, 11.0))
    points = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    n = 11
    i, j = np.meshgrid(np.arange(10), np.arange(10), indexing="ij")
    a = (i * n + j).ravel()
    return points, np.r_[np.c_[a, a + 1, a + n], np.c_[a + 1, a + n + 1, a + n]]


def _closed_curve(n: int) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.c_[30 * np.cos(a), 22 * np.sin(a), 3 * np.sin(2 * a)]


def test_mesh_distance_is_the_exact_point_to_triangle_distance() -> None:
    points, triangles = _plane_mesh()
    surface = Surface(points, None, triangles)
    query = np.array([[5.3, 4.1, 0.25], [2.0, 2.0, -1.5], [12.0, 5.0, 0.0]])
    match = surface.match(query)
    np.testing.assert_allclose(match.distances, [0.25, 1.5, 2.0], atol=1e-5)
    np.testing.assert_allclose(match.closest[2], [10.0, 5.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(np.abs(match.normals[:, 2]), 1.0)


def test_cloud_distance_is_along_the_normal_over_the_samples() -> None:
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(0, 10, (20000, 2)), np.zeros(20000)]
    normals = np.tile([0.0, 0.0, 1.0], (20000, 1))
    for k, fit in ((1, "normals"), (6, "normals"), (8, "plane"), (12, "quadric")):
        surface = Surface(points, normals, None, neighbours=k, fit=fit)
        match = surface.match(np.array([[5.0, 5.0, 0.3], [5.0, 5.0, -0.01]]))
        np.testing.assert_allclose(match.distances, [0.3, 0.01], atol=1e-9)
    # Far past the edge of the samples the Euclidean distance is reported.
    far = Surface(points, normals, None).match(np.array([[14.0, 5.0, 0.0]])).distances[0]
    assert far == pytest.approx(4.0, abs=0.1)


def test_a_point_cloud_surface_needs_normals_and_a_known_fit() -> None:
    with pytest.raises(ValueError, match="normals"):
        Surface(np.zeros((10, 3)), None, None)
    with pytest.raises(ValueError, match="fit must be one of"):
        Surface(np.zeros((10, 3)), np.zeros((10, 3)), None, 4, "spline")


def test_quadric_fit_follows_a_curved_surface() -> None:
    # Samples of a sphere of radius 10: the quadric's distance is nearly exact, the nearest
    # sample's tangent plane is off by the sag between samples.
    rng = np.random.default_rng(4)
    v = rng.normal(size=(40000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    points, normals = 10 * v, v
    q = rng.normal(size=(200, 3))
    q = (10 + rng.uniform(-0.3, 0.3, (200, 1))) * q / np.linalg.norm(q, axis=1, keepdims=True)
    exact = np.abs(np.linalg.norm(q, axis=1) - 10)
    quadric = Surface(points, normals, None, 12, "quadric").match(q).distances
    nearest = Surface(points, normals, None).match(q).distances
    assert np.median(np.abs(quadric - exact)) < 0.1 * np.median(np.abs(nearest - exact))
    assert np.abs(quadric - exact).max() < 1e-3


@pytest.mark.parametrize("sigma", [0.02, 0.05])
def test_curve_noise_estimate_recovers_the_noise_put_on_the_curve(sigma: float) -> None:
    rng = np.random.default_rng(1)
    curve = _closed_curve(800) + rng.normal(0, sigma, (800, 3))
    assert curve_noise_mm(curve, TrustConfig()) == pytest.approx(sigma, rel=0.15)


def test_a_clean_curve_shows_the_noise_floor() -> None:
    assert curve_noise_mm(_closed_curve(800), TrustConfig()) == TrustConfig().noise_floor_mm


def test_gap_fraction_sees_a_missing_stretch() -> None:
    curve = _closed_curve(600)
    assert gap_fraction(curve) == pytest.approx(1 / 600, rel=0.3)
    cut = curve[60:]  # 10 % of the loop removed
    assert gap_fraction(cut) == pytest.approx(0.1, rel=0.3)


def test_scores_and_trimmed_score() -> None:
    d = np.r_[np.full(95, 0.01), np.full(5, 3.0)]
    scores = compute_scores(d, 0.01, TrustConfig())
    assert scores.max_mm == 3.0 and scores.inlier_fraction == 0.95 and scores.n_points == 100
    assert scores.inlier_rms_mm == pytest.approx(0.01)
    assert scores.robust_sigma_mm == pytest.approx(1.4826 * 0.01)
    assert trimmed_score_mm(d, 0.9) == pytest.approx(0.01)


GOOD_SCORES = RegistrationScores(
    mean_mm=0.03,
    max_mm=0.12,
    p95_mm=0.08,
    rms_mm=0.04,
    inlier_fraction=1.0,
    inlier_rms_mm=0.04,
    robust_sigma_mm=0.04,
    n_points=500,
)
GOOD_TRUST = TrustFigures(
    ambiguity_ratio=20.0,
    best_score_mm=0.03,
    rival_score_mm=0.6,
    residual_ratio=0.9,
    noise_mm=0.045,
    inlier_fraction=1.0,
    constraint_ratio=1e-6,
    gap_fraction=0.002,
    n_solutions=3,
)


@pytest.mark.parametrize(
    ("scores_change", "trust_change", "reason"),
    [
        ({}, {"ambiguity_ratio": 1.1}, "ambiguous"),
        ({}, {"residual_ratio": 5.0}, "residual_high"),
        ({}, {"gap_fraction": 0.1}, "partial_curve"),
        ({"inlier_fraction": 0.8}, {}, "low_inlier_fraction"),
        ({"max_mm": 2.0}, {}, "distance_over_limit"),
    ],
)
def test_each_limit_sends_the_result_to_review_with_its_reason(
    scores_change: dict[str, float], trust_change: dict[str, float], reason: str
) -> None:
    scores = dataclasses.replace(GOOD_SCORES, **scores_change)
    trust = dataclasses.replace(GOOD_TRUST, **trust_change)
    assert decide_status(scores, trust, TrustConfig()) == ("needs_review", (reason,))


def test_good_figures_are_ok_and_no_rival_is_not_ambiguous() -> None:
    assert decide_status(GOOD_SCORES, GOOD_TRUST, TrustConfig()) == ("ok", ())
    no_rival = dataclasses.replace(GOOD_TRUST, ambiguity_ratio=None, rival_score_mm=None)
    assert decide_status(GOOD_SCORES, no_rival, TrustConfig())[0] == "ok"


def test_no_fit_fails() -> None:
    scores = dataclasses.replace(GOOD_SCORES, inlier_fraction=0.3)
    assert decide_status(scores, GOOD_TRUST, TrustConfig()) == ("failed", ("no_fit",))
    scores = dataclasses.replace(GOOD_SCORES, robust_sigma_mm=0.9)
    assert decide_status(scores, GOOD_TRUST, TrustConfig())[0] == "failed"


def test_success_criterion_of_issue_2() -> None:
    assert pose_is_right(PoseError(0.4, 0.25, 0.1), 0.02)
    assert not pose_is_right(PoseError(0.6, 0.05, 0.01), 0.0)
    assert not pose_is_right(PoseError(0.1, 0.21, 0.1), 0.0)


@pytest.mark.parametrize(("half", "order"), [(5, 3), (3, 2), (7, 3)])
def test_savitzky_golay_weights_equal_scipys(half: int, order: int) -> None:
    from scipy.signal import savgol_coeffs

    expected = savgol_coeffs(2 * half + 1, order)
    np.testing.assert_allclose(savitzky_golay_weights(half, order), expected, atol=1e-12)
