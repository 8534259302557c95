"""PCA frames (the paper's eq. 1-7), right-handedness, the four initial states, degeneracy."""

from __future__ import annotations

import numpy as np
import pytest

from aligner_engine.errors import AlignerInputError
from aligner_engine.pca import check_distinct_axes, initial_states, pca_frame
from aligner_engine.se3 import apply_T, make_T, random_rotation, rotation_angle_deg


def _ellipsoid_cloud(rng: np.random.Generator, sigmas: tuple[float, float, float]) -> np.ndarray:
    return rng.normal(size=(5000, 3)) * np.asarray(sigmas)


def test_axes_follow_the_variances_and_the_frame_is_right_handed() -> None:
    rng = np.random.default_rng(1)
    R = random_rotation(rng)
    points = apply_T(make_T(R, [5.0, -3.0, 40.0]), _ellipsoid_cloud(rng, (20.0, 10.0, 2.0)))
    frame = pca_frame(points)
    assert np.all(np.diff(frame.eigenvalues) < 0)
    assert np.linalg.det(frame.axes) == pytest.approx(1.0)
    for k in range(3):  # each axis is the rotated coordinate axis, up to sign
        assert abs(frame.axes[:, k] @ R[:, k]) > 0.999
    np.testing.assert_allclose(frame.centroid, points.mean(axis=0))


def test_aligned_state_maps_the_curve_frame_onto_the_model_frame() -> None:
    rng = np.random.default_rng(2)
    model = _ellipsoid_cloud(rng, (20.0, 10.0, 2.0))
    T_true = make_T(random_rotation(rng), rng.normal(size=3) * 30)
    curve = apply_T(np.linalg.inv(T_true), model[:800])
    states = initial_states(pca_frame(curve), pca_frame(model[:800]))
    assert set(states) == {"aligned", "rot_x", "rot_y", "rot_z"}
    # One of the four states is the true pose (PCA recovers it up to axis signs).
    errors = [rotation_angle_deg(T[:3, :3].T @ T_true[:3, :3]) for T in states.values()]
    assert min(errors) < 1e-6
    aligned = states["aligned"]
    for name in ("rot_x", "rot_y", "rot_z"):
        assert rotation_angle_deg(states[name][:3, :3] @ aligned[:3, :3].T) == pytest.approx(180.0)
        # The flips rotate about the curve's centroid, which stays on the model's centroid.
        np.testing.assert_allclose(
            apply_T(states[name], curve.mean(axis=0)[None]),
            apply_T(aligned, curve.mean(axis=0)[None]),
        )


def test_collinear_points_are_refused() -> None:
    t = np.linspace(0, 50, 100)[:, None]
    line = t * np.array([[1.0, 2.0, 0.5]])
    with pytest.raises(AlignerInputError, match="collinear"):
        check_distinct_axes(pca_frame(line), "curve", 0.02, all_axes=False)


def test_axes_that_cannot_be_told_apart_are_named() -> None:
    a = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    circle = np.c_[30 * np.cos(a), 30 * np.sin(a), 0.5 * np.sin(3 * a)]
    # The robust mode needs only the third axis: a circle is fine for it, not for the paper.
    check_distinct_axes(pca_frame(circle), "curve", 0.02, all_axes=False)
    with pytest.raises(AlignerInputError, match="first and second axes"):
        check_distinct_axes(pca_frame(circle), "curve", 0.02, all_axes=True)
    rng = np.random.default_rng(3)
    half = rng.normal(size=(1500, 3)) * np.array([20.0, 5.0, 1.0])
    # The same points turned 90° about x: the y and z variances become exactly equal.
    ball = np.r_[half, half @ np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]).T]
    with pytest.raises(AlignerInputError, match="second and third axes"):
        check_distinct_axes(pca_frame(ball), "model.ply", 0.02, all_axes=False)
