"""The one model surface: closest points, normals, distances, face ids; the voxel grid."""

from __future__ import annotations

import numpy as np
import pytest

from aligner_engine.surface import Surface, voxel_downsample, voxel_first_points


def _plane_mesh() -> tuple[np.ndarray, np.ndarray]:
    x, y = np.meshgrid(np.arange(0, 11.0), np.arange(0, 11.0))
    points = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    n = 11
    i, j = np.meshgrid(np.arange(10), np.arange(10), indexing="ij")
    a = (i * n + j).ravel()
    return points, np.r_[np.c_[a, a + 1, a + n], np.c_[a + 1, a + n + 1, a + n]]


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
    for k, fit, weights in (
        (1, "normals", "gaussian"),
        (6, "normals", "gaussian"),
        (8, "normals", "inverse_distance"),
        (8, "plane", "gaussian"),
        (12, "quadric", "gaussian"),
    ):
        surface = Surface(points, normals, None, neighbours=k, fit=fit, weights=weights)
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
    with pytest.raises(ValueError, match="weights must be one of"):
        Surface(np.zeros((10, 3)), np.zeros((10, 3)), None, 4, weights="uniform")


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


def test_mesh_match_names_the_face_and_interpolates_vertex_values() -> None:
    points, triangles = _plane_mesh()
    # Far from the origin: float64 throughout keeps the answer exact to well under a micrometre.
    offset = np.array([1000.0, -2000.0, 500.0])
    surface = Surface(points + offset, None, triangles)
    query = np.array([[5.3, 4.1, 0.25], [0.2, 9.7, -1.0]]) + offset
    match = surface.match(query)
    assert match.face_ids is not None
    for q, face in zip(query - offset, match.face_ids, strict=True):
        corners = points[triangles[face], :2]
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        assert np.all(q[:2] >= lo - 1e-9) and np.all(q[:2] <= hi + 1e-9)
    np.testing.assert_allclose(
        match.closest - offset, [[5.3, 4.1, 0.0], [0.2, 9.7, 0.0]], atol=1e-5
    )
    # Interpolating the vertex coordinates gives back the closest points.
    np.testing.assert_allclose(
        surface.interpolate(match, points), match.closest - offset, atol=1e-5
    )


def test_a_cloud_match_has_no_faces_to_interpolate() -> None:
    points, _ = _plane_mesh()
    surface = Surface(points, np.tile([0.0, 0.0, 1.0], (len(points), 1)), None)
    match = surface.match(np.array([[5.0, 5.0, 1.0]]))
    assert match.face_ids is None
    with pytest.raises(ValueError, match="only a mesh"):
        surface.interpolate(match, points)


def test_voxel_downsample_means_each_cell_and_first_points_keeps_samples() -> None:
    points = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.2, 0.1, 0.1], [0.2, 0.2, 0.2]])
    normals = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    means, mean_normals, cell = voxel_downsample(points, normals, 1.0)
    np.testing.assert_allclose(means, [[0.2, 0.2, 0.2], [1.2, 0.1, 0.1]])
    np.testing.assert_allclose(mean_normals[0], np.array([0.0, 1.0, 2.0]) / np.sqrt(5.0))
    np.testing.assert_array_equal(cell, [0, 0, 1, 0])
    np.testing.assert_array_equal(voxel_first_points(points, 1.0), points[[0, 2]])


def test_a_models_mesh_surface_is_built_once_and_answers_like_a_new_one() -> None:
    from aligner_engine.io import Model
    from aligner_engine.surface import mesh_surface_of

    points, triangles = _plane_mesh()
    model = Model(points, None, triangles, "plane")
    shared = mesh_surface_of(model)
    assert mesh_surface_of(model) is shared
    assert mesh_surface_of(Model(points, None, triangles, "plane")) is not shared
    query = np.array([[5.3, 4.1, 0.25], [12.0, 5.0, 0.0]])
    fresh = Surface(points, None, triangles).match(query)
    np.testing.assert_array_equal(shared.match(query).distances, fresh.distances)
    with pytest.raises(ValueError, match="not a mesh"):
        mesh_surface_of(Model(points, None, None, "cloud"))
