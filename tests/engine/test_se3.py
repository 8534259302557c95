"""Rigid transforms: composition, inverse, rotations, and the pose error used by every benchmark."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aligner_engine.se3 import (
    apply_T,
    invert_T,
    make_T,
    pose_error,
    random_rotation,
    rot_x,
    rot_y,
    rot_z,
    rotate_vectors,
    rotation_angle_deg,
)


def test_basic_rotations_are_right_handed() -> None:
    x, y, z = np.eye(3)
    assert np.allclose(rot_x(90) @ y, z)
    assert np.allclose(rot_y(90) @ z, x)
    assert np.allclose(rot_z(90) @ x, y)
    for R in (rot_x(33), rot_y(-71), rot_z(200)):
        assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)


def test_make_apply_and_invert_round_trip() -> None:
    rng = np.random.default_rng(1)
    T = make_T(random_rotation(rng), np.array([10.0, -20.0, 30.0]))
    pts = rng.normal(size=(50, 3)) * 30
    assert np.allclose(apply_T(invert_T(T), apply_T(T, pts)), pts, atol=1e-12)
    assert np.allclose(invert_T(T) @ T, np.eye(4), atol=1e-12)
    assert np.allclose(apply_T(T, pts), (T @ np.c_[pts, np.ones(50)].T).T[:, :3])
    # directions ignore the translation
    assert np.allclose(rotate_vectors(T, pts), pts @ T[:3, :3].T)


@pytest.mark.parametrize("deg", [0.0, 1e-4, 0.01, 1.0, 45.0, 179.0, 180.0])
def test_rotation_angle_is_exact_from_tiny_to_half_turn(deg: float) -> None:
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    R = Rotation.from_rotvec(np.deg2rad(deg) * axis).as_matrix()
    assert rotation_angle_deg(R) == pytest.approx(deg, abs=1e-9)
    assert rotation_angle_deg(make_T(R, np.zeros(3))) == pytest.approx(deg, abs=1e-9)


def test_random_rotation_is_uniform_on_so3() -> None:
    rng = np.random.default_rng(7)
    Rs = np.array([random_rotation(rng) for _ in range(4000)])
    assert np.allclose(np.einsum("nji,njk->nik", Rs, Rs), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(Rs), 1.0)
    # Haar measure: the rotation angle has density (1 - cos t) / pi, mean pi/2 + 2/pi
    angles = np.deg2rad([rotation_angle_deg(R) for R in Rs])
    assert angles.mean() == pytest.approx(np.pi / 2 + 2 / np.pi, abs=0.03)
    # and the image of a fixed axis is uniform on the sphere: zero mean, isotropic
    z = Rs[:, :, 2]
    assert np.abs(z.mean(axis=0)).max() < 0.05
    assert np.allclose(np.cov(z.T), np.eye(3) / 3, atol=0.03)
    # deterministic from the generator
    assert np.array_equal(
        random_rotation(np.random.default_rng(3)), random_rotation(np.random.default_rng(3))
    )


def test_pose_error_measures_rotation_and_point_offsets() -> None:
    pts = np.array([[0.0, 0, 0], [10.0, 0, 0], [0, 20.0, 0]])
    T_true = make_T(rot_z(30), np.array([1.0, 2.0, 3.0]))
    assert pose_error(T_true, T_true, pts).max_point_error_mm == 0.0

    shifted = T_true.copy()
    shifted[:3, 3] += [0.0, 0.0, 0.5]
    err = pose_error(shifted, T_true, pts)
    assert err.rotation_deg == pytest.approx(0.0, abs=1e-12)
    assert err.max_point_error_mm == pytest.approx(0.5)
    assert err.mean_point_error_mm == pytest.approx(0.5)

    # 1 degree about z through the origin of the curve frame: point at radius 20 moves 2 sin(0.5)
    turned = T_true @ make_T(rot_z(1.0), np.zeros(3))
    err = pose_error(turned, T_true, pts)
    assert err.rotation_deg == pytest.approx(1.0)
    assert err.max_point_error_mm == pytest.approx(20 * 2 * np.sin(np.deg2rad(0.5)))
    assert err.mean_point_error_mm == pytest.approx(30 * 2 * np.sin(np.deg2rad(0.5)) / 3)
