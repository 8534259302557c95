"""ICP variants and the surface refinement, on synthetic surfaces with known poses."""

from __future__ import annotations

import numpy as np
import pytest

from aligner_engine.icp import (
    PointTarget,
    huber_weights,
    icp_point_to_plane,
    icp_point_to_point,
    icp_trimmed,
    kabsch,
    refine_on_surface,
)
from aligner_engine.se3 import apply_T, make_T, pose_error, rot_x, rot_z
from aligner_engine.surface import Surface


def _wavy_grid(step: float = 0.25) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A bumpy height field z = f(x, y) over 40 x 40 mm: points, normals and triangles."""
    x, y = np.meshgrid(np.arange(-20, 20 + step, step), np.arange(-20, 20 + step, step))
    z = 3 * np.sin(x / 4) * np.cos(y / 5) + 0.02 * x * y
    fx = 3 / 4 * np.cos(x / 4) * np.cos(y / 5) + 0.02 * y
    fy = -3 / 5 * np.sin(x / 4) * np.sin(y / 5) + 0.02 * x
    points = np.c_[x.ravel(), y.ravel(), z.ravel()]
    normals = np.c_[-fx.ravel(), -fy.ravel(), np.ones(x.size)]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    n = x.shape[1]
    i, j = np.meshgrid(np.arange(x.shape[0] - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    triangles = np.r_[np.c_[a, a + 1, a + n], np.c_[a + 1, a + n + 1, a + n]]
    return points, normals, triangles


def _curve_on(points: np.ndarray) -> np.ndarray:
    """A closed loop of surface points (every sample within a ring), ordered by angle."""
    r = np.linalg.norm(points[:, :2], axis=1)
    ring = points[(r > 12) & (r < 12.3)]
    return ring[np.argsort(np.arctan2(ring[:, 1], ring[:, 0]))]


T_SMALL = make_T(rot_z(2.0) @ rot_x(1.5), [0.6, -0.4, 0.3])


def test_kabsch_recovers_a_rigid_transform_exactly() -> None:
    rng = np.random.default_rng(0)
    source = rng.normal(size=(50, 3)) * 10
    T = make_T(rot_z(37.0) @ rot_x(-80.0), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(kabsch(source, apply_T(T, source)), T, atol=1e-12)


def test_kabsch_solves_each_stack_of_pairs_on_its_own() -> None:
    rng = np.random.default_rng(1)
    source = rng.normal(size=(3, 40, 3)) * 10
    Ts = [make_T(rot_z(10.0 * k) @ rot_x(-30.0 * k), [k, 2.0, -k]) for k in range(3)]
    target = np.stack([apply_T(T, s) for T, s in zip(Ts, source, strict=True)])
    weights = rng.uniform(0.5, 1.0, (3, 40))
    stacked = kabsch(source, target, weights)
    for k in range(3):
        np.testing.assert_allclose(stacked[k], Ts[k], atol=1e-12)
        np.testing.assert_allclose(stacked[k], kabsch(source[k], target[k], weights[k]), atol=1e-13)


@pytest.mark.parametrize("variant", ["trimmed", "point_to_plane"])
def test_icp_from_several_starts_is_each_start_run_alone(variant: str) -> None:
    points, normals, _ = _wavy_grid()
    target = PointTarget.build(points, normals)
    curve = apply_T(np.linalg.inv(T_SMALL), _curve_on(_wavy_grid(0.1)[0])[::2])
    # Starts that converge at different iterations, and one too far off to find 6 pairs.
    starts = np.stack(
        [
            np.eye(4),
            make_T(rot_z(3.0), [0.5, 0.0, 0.2]),
            make_T(np.eye(3), [0.0, 0.0, 40.0]),
            make_T(rot_x(2.0), [-1.0, 1.0, 0.0]),
        ]
    )

    def run(T_starts: np.ndarray) -> list:  # type: ignore[type-arg]
        if variant == "trimmed":
            return icp_trimmed(target, curve, T_starts, 20, 3.0, 1.0, 1e-6)
        return icp_point_to_plane(target, curve, T_starts, 20, 3.0, 0.1, 1e-6)

    together = run(starts)
    assert len({r.iterations for r in together}) > 1
    assert together[2].iterations == 1 and together[2].mean_mm == np.inf
    for start, result in zip(starts, together, strict=True):
        (alone,) = run(start[None])
        np.testing.assert_allclose(result.T_model_curve, alone.T_model_curve, atol=1e-12)
        assert (result.iterations, result.converged) == (alone.iterations, alone.converged)
        assert result.mean_mm == pytest.approx(alone.mean_mm, abs=1e-12)


def test_point_to_point_and_point_to_plane_pull_a_small_offset_back() -> None:
    points, normals, _ = _wavy_grid()
    target = PointTarget.build(points, normals)
    # Curve points between the samples (a finer grid of the same surface), in their own frame.
    curve_model = _curve_on(_wavy_grid(0.1)[0])[::2]
    T_true = T_SMALL
    curve = apply_T(np.linalg.inv(T_true), curve_model)
    start_error = pose_error(np.eye(4), T_true, curve).max_point_error_mm
    p2p = icp_point_to_point(target, curve, np.eye(4), 60, 1e-7)
    # Point-to-point snaps to samples: better than the start, not exact.
    assert pose_error(p2p.T_model_curve, T_true, curve).max_point_error_mm < start_error / 2
    (trimmed,) = icp_trimmed(target, curve, np.eye(4)[None], 20, 3.0, 1.0, 1e-6)
    (plane,) = icp_point_to_plane(target, curve, trimmed.T_model_curve[None], 20, 1.0, 0.1, 1e-7)
    assert plane.converged
    # Point-to-plane is exact on the sampled points' own tangent planes.
    assert pose_error(plane.T_model_curve, T_true, curve).max_point_error_mm < 0.02


def test_surface_refinement_ignores_outliers() -> None:
    points, normals, triangles = _wavy_grid(0.5)
    # Mesh vertices lie on the mesh exactly; the cloud test uses the same points (k = 6 plane).
    curve_model = _curve_on(points)
    rng = np.random.default_rng(5)
    outliers = rng.choice(len(curve_model), len(curve_model) // 50 + 1, replace=False)
    curve_model[outliers, 2] += 2.0  # off the height field by more than 1 mm everywhere
    curve = apply_T(np.linalg.inv(T_SMALL), curve_model)
    start = make_T(np.eye(3), [0.05, -0.05, 0.05]) @ T_SMALL
    inliers = np.setdiff1d(np.arange(len(curve)), outliers)
    for surface in (
        Surface(points, None, triangles),
        Surface(points, normals, None, 12, "quadric"),
    ):
        (result,) = refine_on_surface(surface, curve, start[None], 30, 1e-8, 0.05, 0.5)
        T, used, A = result.T_model_curve, result.iterations, result.normal_matrix
        error = pose_error(T, T_SMALL, curve[inliers])
        tolerance = 1e-4 if surface.is_mesh else 0.02
        assert error.max_point_error_mm < tolerance, (surface.is_mesh, error)
        assert used < 30 and A.shape == (6, 6)


def test_huber_weights_are_one_inside_and_fall_off_outside() -> None:
    w = huber_weights(np.array([0.0, 0.05, -0.1, 0.4, -1.0]), 0.1)
    np.testing.assert_allclose(w, [1.0, 1.0, 1.0, 0.25, 0.1])


@pytest.mark.parametrize("iterations", [1, 5])
def test_point_to_point_reports_the_iterations_it_used(iterations: int) -> None:
    points, normals, _ = _wavy_grid(0.5)
    target = PointTarget.build(points, normals)
    curve = apply_T(np.linalg.inv(T_SMALL), _curve_on(points))
    result = icp_point_to_point(target, curve, np.eye(4), iterations, 0.0)
    assert result.iterations == iterations and not result.converged


def test_point_target_neighbours_are_the_exact_nearest_within_the_limit() -> None:
    rng = np.random.default_rng(3)
    points = rng.uniform(-10, 10, (2000, 3))
    target = PointTarget.build(points)
    queries = rng.uniform(-12, 12, (300, 3))
    brute = np.linalg.norm(queries[:, None, :] - points[None, :, :], axis=2)
    order = np.argsort(brute, axis=1)[:, :5]
    d, idx = target.neighbours(queries, 5)
    np.testing.assert_array_equal(idx, order)
    np.testing.assert_allclose(d, np.take_along_axis(brute, order, axis=1), rtol=1e-12)
    # Within a limit: farther neighbours are inf with index 0; nearest() is the first column.
    d, idx = target.neighbours(queries, 5, within_mm=1.5)
    far = np.take_along_axis(brute, order, axis=1) >= 1.5
    assert far.any() and (~far).any()
    assert np.all(np.isinf(d[far])) and np.all(idx[far] == 0)
    np.testing.assert_array_equal(idx[~far], order[~far])
    nearest_d, nearest_idx = target.nearest(queries, within_mm=1.5)
    np.testing.assert_array_equal(nearest_d, d[:, 0])
    np.testing.assert_array_equal(nearest_idx, idx[:, 0])
    assert nearest_idx.dtype == np.int64 and nearest_d.shape == (300,)


def test_point_target_asked_for_more_neighbours_than_points_pads_with_inf() -> None:
    points = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    d, idx = PointTarget.build(points).neighbours(np.array([[0.9, 0.0, 0.0]]), 5)
    np.testing.assert_allclose(d[0, :3], [0.1, 0.9, 2.1])
    np.testing.assert_array_equal(idx[0], [1, 0, 2, 0, 0])
    assert np.all(np.isinf(d[0, 3:]))
