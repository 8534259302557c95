"""register(): accuracy on the real scans (cloud and mesh), the paper mode, the result's JSON,
progress, wrong poses caught, and bad geometry refused."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable

import numpy as np
import pytest
from scipy.spatial import cKDTree

from aligner_engine.cases import DentalCase
from aligner_engine.config import PaperConfig, RegistrationConfig, SearchConfig
from aligner_engine.errors import AlignerInputError
from aligner_engine.io import Model
from aligner_engine.registration import RegistrationResult, _prepare, register
from aligner_engine.scoring import pose_is_right
from aligner_engine.se3 import apply_T, pose_error


def _right(result: RegistrationResult, case: DentalCase, sigma: float = 0.0) -> bool:
    return pose_is_right(
        pose_error(result.T_model_curve, case.T_model_curve_true, case.curve), sigma
    )


def _error(result: RegistrationResult, case: DentalCase) -> tuple[float, float]:
    e = pose_error(result.T_model_curve, case.T_model_curve_true, case.curve[case.inlier_mask])
    return e.rotation_deg, e.max_point_error_mm


def test_clean_cases_on_the_dense_cloud_meet_the_clean_targets(
    dental_cases: list[DentalCase],
) -> None:
    for case in dental_cases:
        result = register(case.model_cloud, case.curve)
        rotation, max_error = _error(result, case)
        assert rotation < 0.02 and max_error < 0.01, (case.name, rotation, max_error)
        assert result.status == "ok", (case.name, result.reasons)
        np.testing.assert_allclose(
            result.registered_curve, apply_T(result.T_model_curve, case.curve)
        )


def test_clean_cases_on_the_mesh_meet_the_clean_targets(dental_cases: list[DentalCase]) -> None:
    for case in dental_cases[:4]:
        result = register(case.mesh, case.curve)
        rotation, max_error = _error(result, case)
        assert rotation < 0.02 and max_error < 0.01, (case.name, rotation, max_error)
        assert result.status == "ok"
        assert result.scores.max_mm < 0.01  # the clean curve lies on the mesh


def test_the_cloud_refined_on_is_every_point_of_the_voxels_near_the_curve(
    dental_cases: list[DentalCase],
) -> None:
    case, config = dental_cases[0], RegistrationConfig()
    prepared = _prepare(case.model_cloud, case.curve, config)
    on_model = apply_T(case.T_model_curve_true, case.curve)
    surface = prepared.surface_near(on_model, config)
    # The voxels a ball around some curve point reaches (scipy's ball query), all their points.
    radius = config.refine.local_radius_mm
    balls = cKDTree(prepared.target.points).query_ball_point(on_model, radius)
    near = np.zeros(len(prepared.target.points), dtype=bool)
    near[np.concatenate([np.asarray(b, dtype=np.int64) for b in balls])] = True
    expected = prepared.points[near[prepared.voxel_of_point]]
    assert 1000 < len(expected) < len(prepared.points) // 4
    assert surface.neighbours == config.refine.cloud_neighbours
    np.testing.assert_array_equal(surface._cloud.points, expected)


def test_a_registration_with_one_start_has_no_rival_and_says_so(
    dental_cases: list[DentalCase],
) -> None:
    case = dental_cases[0]
    one = RegistrationConfig(
        search=SearchConfig(n_starts=1),
        icp=dataclasses.replace(RegistrationConfig().icp, finalists=1),
    )
    result = register(case.model_cloud, case.curve, one)
    assert _right(result, case)
    assert result.trust.rival_score_mm is None and result.trust.ambiguity_ratio is None
    assert result.trust.n_solutions == 1 and result.status == "ok", result.reasons


def test_paper_mode_is_the_papers_z_layer_search(
    make_dental_case: Callable[..., DentalCase],
) -> None:
    case = make_dental_case("iosseg_008_upper", seed=3, n_model_points=150_000)
    seen: list[tuple[str, float]] = []
    result = register(
        case.model_cloud,
        case.curve,
        RegistrationConfig(method="paper"),
        lambda stage, f: seen.append((stage, f)),
    )
    assert result.method == "paper"
    assert result.chosen_state in {"aligned", "rot_x", "rot_y", "rot_z"}
    assert len(result.layers) == 61 and result.best_dz_mm in [x.dz_mm for x in result.layers]
    best = min(result.layers, key=lambda x: x.mean_mm)
    assert best.dz_mm == result.best_dz_mm and best.iterations <= 60
    assert any(stage == "z_layers" for stage, _ in seen)
    assert _right(result, case)
    assert result.status == "ok", (_error(result, case), result.reasons)


def test_noisy_case_is_right_and_ok(make_dental_case: Callable[..., DentalCase]) -> None:
    case = make_dental_case("iosseg_042_lower", seed=11, noise_sigma_mm=0.05)
    result = register(case.model_cloud, case.curve)
    assert pose_is_right(
        pose_error(result.T_model_curve, case.T_model_curve_true, case.curve), 0.05
    )
    assert result.status == "ok"
    assert result.trust.noise_mm == pytest.approx(0.05, rel=0.3)
    assert result.trust.residual_ratio < 1.5


def test_damaged_curve_is_right_but_goes_to_review(
    make_dental_case: Callable[..., DentalCase],
) -> None:
    case = make_dental_case(
        "iosseg_016_lower",
        seed=12,
        noise_sigma_mm=0.03,
        missing_fraction=0.12,
        outlier_fraction=0.02,
    )
    result = register(case.model_cloud, case.curve)
    rotation, max_error = _error(result, case)
    assert rotation < 0.5 and max_error < 0.2 + 3 * 0.03
    assert result.status == "needs_review"
    assert {"partial_curve", "distance_over_limit"} <= set(result.reasons)


def test_wrong_poses_from_a_crippled_search_are_never_ok(dental_cases: list[DentalCase]) -> None:
    # One upright start at the PCA pose: flipped or turned cases end in a wrong basin.
    crippled = RegistrationConfig(
        search=SearchConfig(
            angle_step_deg=90.0, offset_range_mm=2.0, z_range_mm=2.0, n_starts=1, both_z_signs=False
        )
    )
    wrong = 0
    for case in dental_cases:
        result = register(case.model_cloud, case.curve, crippled)
        if not pose_is_right(
            pose_error(result.T_model_curve, case.T_model_curve_true, case.curve), 0
        ):
            wrong += 1
            assert result.status != "ok", (case.name, result.trust)
    assert wrong >= 2  # the experiment must actually produce wrong poses


def test_result_round_trips_through_json(dental_cases: list[DentalCase]) -> None:
    case = dental_cases[3]
    result = register(case.model_cloud, case.curve)
    text = json.dumps(result.to_dict(), allow_nan=False)
    d = json.loads(text)
    for key in ("status", "reasons", "T_model_curve", "scores", "trust", "timings_s", "method"):
        assert key in d
    assert {"mean_mm", "max_mm", "p95_mm", "inlier_fraction"} <= set(d["scores"])
    assert {"ambiguity_ratio", "residual_ratio", "noise_mm", "constraint_ratio"} <= set(d["trust"])
    assert np.array(d["T_model_curve"]).shape == (4, 4)
    back = RegistrationResult.from_dict(d)
    np.testing.assert_array_equal(back.T_model_curve, result.T_model_curve)
    np.testing.assert_array_equal(back.registered_curve, result.registered_curve)
    assert back.scores == result.scores and back.trust == result.trust
    assert back.config == result.config and back.layers == result.layers
    assert back.to_dict() == d


def test_from_dict_rejects_a_broken_result() -> None:
    with pytest.raises(AlignerInputError, match="not a valid result"):
        RegistrationResult.from_dict({"status": "ok"})


def test_progress_covers_the_stages_and_nothing_is_printed(
    dental_cases: list[DentalCase], capsys: pytest.CaptureFixture[str]
) -> None:
    case = dental_cases[4]
    seen: list[tuple[str, float]] = []
    result = register(case.model_cloud, case.curve, progress=lambda s, f: seen.append((s, f)))
    stages = [s for s, _ in seen]
    for stage in ("prepare", "search", "icp", "refine", "score"):
        assert stage in stages
    assert all(0.0 <= f <= 1.0 for _, f in seen)
    assert set(result.timings_s) >= {"prepare", "search", "icp", "refine", "score", "total"}
    assert capsys.readouterr() == ("", "")


def _model(points: np.ndarray, normals: np.ndarray | None = None) -> Model:
    if normals is None:
        normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    return Model(points=points, normals=normals, triangles=None, name="model.ply")


def _with_nan(points: np.ndarray, value: float) -> np.ndarray:
    points = points.copy()
    points[3, 1] = value
    return points


BAD_INPUTS: list[tuple[Callable[[DentalCase], tuple[Model, np.ndarray]], str]] = [
    (lambda c: (_model(c.model_cloud.points[:500]), c.curve), "only 500 model points"),
    (lambda c: (c.model_cloud, c.curve[:10]), "only 10 curve points"),
    (lambda c: (c.model_cloud, _with_nan(c.curve, np.nan)), "curve points contain NaN"),
    (lambda c: (_model(_with_nan(c.model_cloud.points, np.inf)), c.curve), "NaN or infinite"),
    (lambda c: (c.model_cloud, np.linspace(0, 1, 60)[:, None] * [[30.0, 10, 1]]), "collinear"),
    (lambda c: (c.model_cloud, c.curve[:, :2]), r"must be \(n, 3\)"),
    (lambda c: (Model(c.model_cloud.points, None, None, "a.xyz"), c.curve), "needs normals"),
]


@pytest.mark.parametrize(("make_inputs", "message"), BAD_INPUTS)
def test_bad_geometry_is_refused_with_a_named_problem(
    dental_cases: list[DentalCase],
    make_inputs: Callable[[DentalCase], tuple[Model, np.ndarray]],
    message: str,
) -> None:
    model, curve = make_inputs(dental_cases[0])
    with pytest.raises(AlignerInputError, match=message):
        register(model, curve)


def test_paper_mode_refuses_a_curve_whose_in_plane_axes_are_ambiguous(
    dental_cases: list[DentalCase],
) -> None:
    a = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    circle = np.c_[25 * np.cos(a), 25 * np.sin(a), 2 * np.sin(3 * a)]
    with pytest.raises(AlignerInputError, match="first and second axes"):
        register(dental_cases[0].model_cloud, circle, RegistrationConfig(method="paper"))


def test_config_round_trips_and_rejects_bad_fields() -> None:
    config = RegistrationConfig(method="paper", paper=PaperConfig(z_step_mm=0.5))
    assert RegistrationConfig.from_dict(config.to_dict()) == config
    assert RegistrationConfig.from_dict({"search": {"n_starts": 4}}).search.n_starts == 4
    with pytest.raises(AlignerInputError, match=r"config.search.nope: unknown field"):
        RegistrationConfig.from_dict({"search": {"nope": 1}})
    with pytest.raises(AlignerInputError, match=r"config.paper.z_step_mm: must be a positive"):
        RegistrationConfig.from_dict({"paper": {"z_step_mm": 0}})
    with pytest.raises(AlignerInputError, match=r"config.icp.max_points: must be an integer"):
        RegistrationConfig.from_dict({"icp": {"max_points": 2.5}})
    with pytest.raises(AlignerInputError, match=r"config\.refine\.cloud_fit: must be"):
        RegistrationConfig.from_dict({"refine": {"cloud_fit": "spline"}})
    with pytest.raises(AlignerInputError, match=r"config\.method"):
        RegistrationConfig.from_dict({"method": "magic"})
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.method = "robust"  # type: ignore[misc]
