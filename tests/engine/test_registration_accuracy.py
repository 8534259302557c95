"""Registration accuracy on the real scans: success rates of the robust method, and no wrong `ok`.

The sweep over all 8 scans: 104 clean and noisy cases (target >= 99 % right) and 40 cases with
a missing stretch and 2 % outliers (target >= 95 %). A pose is right when rotation < 0.5° and
the max curve-point error < 0.2 mm + 3 sigma. Whatever the pose, a wrong one must never be `ok`.
The suite runs a subset of the same cases (every scan, one clean case and each noise level;
the smallest and the largest missing stretch): 40 + 16 cases, so its rates allow no wrong pose.
The whole sweep, with the same checks: ``bench/registration_accuracy.py --test-sweep`` (which
runs this file with ``ALIGNER_FULL_SWEEP=1``).
The models are the generator's dense clouds at the lower end of the paper's sizes; the bench
(bench/registration_accuracy.py) also runs a sweep at the paper's sizes, with the paper mode.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import pytest

from aligner_engine.cases import CaseSpec, make_case
from aligner_engine.io import DentalLabels, Model
from aligner_engine.registration import register
from aligner_engine.scoring import pose_is_right
from aligner_engine.se3 import pose_error
from tests.engine.conftest import SCAN_NAMES

NOISE_LEVELS = (0.0, 0.0, 0.0, 0.0, 0.0, 0.02, 0.02, 0.03, 0.03, 0.04, 0.04, 0.05, 0.05)
MISSING_FRACTIONS = (0.05, 0.1, 0.15, 0.12, 0.08)
MODEL_POINTS = 150_000
FULL_SWEEP = os.environ.get("ALIGNER_FULL_SWEEP") == "1"
# The suite's cases, by index into the tuples above (same seeds as in the whole sweep).
NOISE_CASES = range(len(NOISE_LEVELS)) if FULL_SWEEP else (0, 5, 7, 9, 11)
DAMAGED_CASES = range(len(MISSING_FRACTIONS)) if FULL_SWEEP else (0, 2)


@dataclass(frozen=True)
class Outcome:
    case: str
    noise_sigma_mm: float
    right: bool
    status: str
    rotation_deg: float
    max_error_mm: float


def _run(
    scans: dict[str, tuple[Model, DentalLabels]], specs: list[tuple[str, CaseSpec]]
) -> list[Outcome]:
    outcomes = []
    for scan, spec in specs:
        mesh, labels = scans[scan]
        case = make_case(mesh, labels, spec, name=f"{scan}-seed{spec.seed}")
        result = register(case.model_cloud, case.curve)
        error = pose_error(
            result.T_model_curve, case.T_model_curve_true, case.curve[case.inlier_mask]
        )
        outcomes.append(
            Outcome(
                case.name,
                spec.noise_sigma_mm,
                pose_is_right(error, spec.noise_sigma_mm),
                result.status,
                error.rotation_deg,
                error.max_point_error_mm,
            )
        )
    return outcomes


def _check(outcomes: list[Outcome], min_rate: float) -> None:
    wrong = [o for o in outcomes if not o.right]
    wrong_ok = [o for o in wrong if o.status == "ok"]
    assert not wrong_ok, f"wrong poses reported ok: {wrong_ok}"
    rate = 1.0 - len(wrong) / len(outcomes)
    assert rate >= min_rate, f"success {rate:.3f} < {min_rate}: wrong {wrong}"


@pytest.mark.slow
def test_clean_and_noisy_cases_are_right_at_least_99_percent(
    dental_scans: dict[str, tuple[Model, DentalLabels]],
) -> None:
    specs = [
        (scan, CaseSpec(seed=100 + i, noise_sigma_mm=NOISE_LEVELS[i], n_model_points=MODEL_POINTS))
        for scan in SCAN_NAMES
        for i in NOISE_CASES
    ]
    assert len(specs) == (104 if FULL_SWEEP else 40)
    # every noise level on every scan
    assert {s.noise_sigma_mm for _, s in specs} == set(NOISE_LEVELS) and len(SCAN_NAMES) == 8
    outcomes = _run(dental_scans, specs)
    _check(outcomes, 0.99)
    clean = [o for o in outcomes if o.noise_sigma_mm == 0.0]
    assert len(clean) == (40 if FULL_SWEEP else 8)
    off = [o for o in clean if not (o.rotation_deg < 0.02 and o.max_error_mm < 0.01)]
    assert not off, f"clean cases beyond 0.02° / 0.01 mm: {off}"


@pytest.mark.slow
def test_cases_with_missing_stretch_and_outliers_are_right_at_least_95_percent(
    dental_scans: dict[str, tuple[Model, DentalLabels]],
) -> None:
    specs = [
        (
            scan,
            CaseSpec(
                seed=200 + i,
                noise_sigma_mm=0.03,
                missing_fraction=MISSING_FRACTIONS[i],
                outlier_fraction=0.02,
                n_model_points=MODEL_POINTS,
            ),
        )
        for scan in SCAN_NAMES
        for i in DAMAGED_CASES
    ]
    assert len(specs) == (40 if FULL_SWEEP else 16)
    outcomes = _run(dental_scans, specs)
    _check(outcomes, 0.95)
    # A trim line with a missing stretch and outliers is never clean enough to cut unseen.
    assert all(o.status != "ok" for o in outcomes)
