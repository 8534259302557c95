"""Scores, the curve's own noise level, gaps, and the status decision."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from aligner_engine.config import TrustConfig
from aligner_engine.scoring import (
    RegistrationScores,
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


def _closed_curve(n: int) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.c_[30 * np.cos(a), 22 * np.sin(a), 3 * np.sin(2 * a)]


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
