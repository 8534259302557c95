"""The distance field, the paper's z-layer search and the robust global search."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from scipy.spatial import cKDTree

from aligner_engine.cases import DentalCase
from aligner_engine.config import PaperConfig, SearchConfig
from aligner_engine.distance_field import DistanceField
from aligner_engine.icp import PointTarget
from aligner_engine.pca import pca_frame
from aligner_engine.se3 import apply_T, invert_T, make_T, pose_error, rot_z
from aligner_engine.search import _best_first, global_search, z_layer_offsets, z_layer_search


def test_distance_field_matches_kdtree_distances_to_half_a_voxel() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(-10, 10, (2000, 3)) * np.array([1.0, 1.0, 0.1])
    field = DistanceField.build(points, voxel_mm=0.5, margin_mm=4.0)
    queries = rng.uniform(-12, 12, (500, 3)) * np.array([1.0, 1.0, 0.2])
    exact = cKDTree(points).query(queries)[0]
    sampled = field.sample(queries)
    # Voxel centres stand in for the points: error within one voxel diagonal's half.
    assert np.all(np.abs(sampled - exact) <= 0.5 * np.sqrt(3) * 0.5 + 1e-6)


def test_shift_windows_average_the_capped_lookups_of_shifted_points() -> None:
    rng = np.random.default_rng(1)
    points = rng.uniform(-10, 10, (3000, 3))
    field = DistanceField.build(points, voxel_mm=1.0, margin_mm=4.0)
    # Some queries near the grid's edge or beyond it, where shifts leave the grid.
    query = np.vstack([rng.uniform(-5, 5, (7, 3)), [[13.0, 0.0, 0.0], [-40.0, 2.0, 30.0]]])
    shifts = (np.array([-4, 0, 3]), np.array([-2, 0, 2]), np.array([-1, 5]))
    means = field.windows(shifts, cap_mm=3.0).mean_at(query)
    assert means.shape == (3, 3, 2)
    top = np.array(field.values.shape) - 1
    base = field.voxel_index(query)
    for a, sx in enumerate(shifts[0]):
        for b, sy in enumerate(shifts[1]):
            for c, sz in enumerate(shifts[2]):
                idx = base + np.array([sx, sy, sz])
                inside = np.all((idx >= 0) & (idx <= top), axis=1)
                # Off the grid reads as the cap (the border is at least the margin away).
                looked_up = np.where(
                    inside, field.values[tuple(np.clip(idx, 0, top).T)], np.float32(4.0)
                )
                expected = np.minimum(looked_up, 3.0).astype(np.float64).mean()
                assert means[a, b, c] == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize("head", [1, 7, 1024])
def test_best_first_yields_every_index_lowest_score_first(head: int) -> None:
    scores = np.random.default_rng(3).integers(0, 40, 300).astype(float)  # with ties
    order = list(_best_first(scores, head))
    assert sorted(order) == list(range(300))
    assert np.all(np.diff(scores[order]) >= 0)


def test_paper_z_layers_are_minus_to_plus_7_5_mm_in_0_25_mm_steps() -> None:
    offsets = z_layer_offsets(PaperConfig())
    assert len(offsets) == 61
    assert offsets[0] == -7.5 and offsets[-1] == 7.5
    np.testing.assert_allclose(np.diff(offsets), 0.25)


def test_z_layer_search_reports_every_layer_and_finds_a_z_offset() -> None:
    # A bumpy sheet and a loop on it, started 3 mm above: layers near -3 mm win.
    x, y = np.meshgrid(np.linspace(-20, 20, 161), np.linspace(-20, 20, 161))
    z = 2 * np.sin(x / 3) * np.cos(y / 4)
    sheet = np.c_[x.ravel(), y.ravel(), z.ravel()]
    a = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    loop = np.c_[12 * np.cos(a), 9 * np.sin(a), np.zeros_like(a)]
    loop[:, 2] = 2 * np.sin(loop[:, 0] / 3) * np.cos(loop[:, 1] / 4)
    start = make_T(np.eye(3), [0.0, 0.0, 3.0])
    calls: list[tuple[str, float]] = []
    config = PaperConfig(z_range_mm=4.0, z_step_mm=0.5, layer_icp_iterations=30)
    result = z_layer_search(
        PointTarget.build(sheet),
        loop,
        start,
        np.array([0.0, 0.0, 1.0]),
        config,
        1e-6,
        lambda stage, f: calls.append((stage, f)),
    )
    assert [layer.dz_mm for layer in result.layers] == list(z_layer_offsets(config))
    assert len(calls) == len(result.layers) and calls[-1] == ("z_layers", 1.0)
    assert result.best_dz_mm == pytest.approx(-3.0, abs=1.0)
    assert pose_error(result.T_model_curve, np.eye(4), loop).max_point_error_mm < 0.2


def test_global_search_finds_a_planted_in_plane_rotation_and_offset(
    dental_cases: list[DentalCase],
) -> None:
    case = dental_cases[0]
    model = case.model_cloud.points[::4]
    mf = pca_frame(model)
    T_mpca_model = invert_T(mf.T_cloud_pca)
    field = DistanceField.build(apply_T(T_mpca_model, model), 1.0, 4.0)
    # The curve frame is the model's PCA frame turned 70° and moved 9 mm sideways, so the PCA
    # pose of the curve is exactly that far off; only the search can undo it.
    T_cpca_curve = make_T(rot_z(70.0), [9.0, -5.0, 0.0]) @ T_mpca_model
    curve = case.curve_on_model
    curve_in_pca = apply_T(T_cpca_curve, curve[:: max(1, len(curve) // 32)])
    best = global_search(field, curve_in_pca, mf.T_cloud_pca, T_cpca_curve, SearchConfig())[0]
    error = pose_error(best.T_model_curve, np.eye(4), curve)
    # Within one grid step: the angle step is 6°, the offset step 2 mm.
    assert error.rotation_deg <= 6.0 and error.max_point_error_mm < 5.0, error


def test_global_search_returns_distinct_starts_best_first(dental_cases: list[DentalCase]) -> None:
    case = dental_cases[1]
    model = case.model_cloud.points[::4]
    mf = pca_frame(model)
    T_mpca_model = invert_T(mf.T_cloud_pca)
    field = DistanceField.build(apply_T(T_mpca_model, model), 1.0, 4.0)
    cf = pca_frame(case.curve)
    T_cpca_curve = invert_T(cf.T_cloud_pca)
    curve_in_pca = apply_T(T_cpca_curve, case.curve[:: max(1, len(case.curve) // 32)])
    config = SearchConfig(n_starts=6)
    starts = global_search(field, curve_in_pca, mf.T_cloud_pca, T_cpca_curve, config)
    assert len(starts) == 6
    assert [h.score_mm for h in starts] == sorted(h.score_mm for h in starts)
    for i, h in enumerate(starts):
        for g in starts[:i]:
            same_sign = h.flipped == g.flipped
            d_angle = abs((h.angle_deg - g.angle_deg + 180) % 360 - 180)
            near = d_angle < config.start_separation_deg and (
                np.linalg.norm(h.offset_mm - g.offset_mm) < config.start_separation_mm
            )
            assert not (same_sign and near)


def test_search_progress_reaches_one(
    dental_cases: list[DentalCase],
) -> None:
    case = dental_cases[2]
    model = case.model_cloud.points[::8]
    mf = pca_frame(model)
    field = DistanceField.build(apply_T(invert_T(mf.T_cloud_pca), model), 1.0, 4.0)
    T_cpca_curve = invert_T(pca_frame(case.curve).T_cloud_pca)
    seen: list[float] = []
    report: Callable[[str, float], None] = lambda stage, f: seen.append(f)  # noqa: E731
    global_search(
        field,
        apply_T(T_cpca_curve, case.curve[::20]),
        mf.T_cloud_pca,
        T_cpca_curve,
        SearchConfig(),
        report,
    )
    assert seen == sorted(seen) and seen[-1] == 1.0 and all(0 < f <= 1 for f in seen)
