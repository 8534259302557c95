"""Rigid transforms: 4x4 homogeneous matrices named ``T_<to>_<from>``.

``T_model_curve`` maps curve coordinates into the model frame:
``apply_T(T_model_curve, points_curve) -> points_model``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous transform from a rotation and a translation.

    R : (3, 3) float64 rotation; t : (3,) float64 translation. Returns (4, 4) float64.
    """
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, T : (4, 4) -> (4, 4) (uses R^T, exact for rigid T)."""
    R = T[:3, :3]
    t = T[:3, 3]
    return make_T(R.T, -R.T @ t)


def apply_T(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T : (..., 4, 4) to points : (..., n, 3) float64; returns (..., n, 3) float64.

    With leading dimensions, each stack of points is moved by its own transform.
    """
    points = np.asarray(points, dtype=np.float64)
    R = T[..., :3, :3]
    return points @ (R.T if R.ndim == 2 else np.swapaxes(R, -1, -2)) + T[..., None, :3, 3]


def rotate_vectors(T: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Rotate direction vectors (n, 3) by the rotation part of T : (4, 4) (no translation)."""
    return np.asarray(vectors, dtype=np.float64) @ T[:3, :3].T


def rot_x(deg: float) -> np.ndarray:
    """Rotation by ``deg`` degrees about x, (3, 3) float64 (right-handed)."""
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(deg: float) -> np.ndarray:
    """Rotation by ``deg`` degrees about y, (3, 3) float64 (right-handed)."""
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(deg: float) -> np.ndarray:
    """Rotation by ``deg`` degrees about z, (3, 3) float64 (right-handed)."""
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation drawn uniformly (Haar measure) on SO(3), (3, 3) float64."""
    from scipy.spatial.transform import Rotation  # the case generator's only: slow to import

    return np.asarray(Rotation.random(rng=rng).as_matrix(), dtype=np.float64)


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle in degrees (0..180) of the rotation R : (3, 3) (or the rotation part of a 4x4).

    Uses the rotation vector rather than arccos of the trace, so small angles stay exact.
    """
    R = np.asarray(R, dtype=np.float64)[:3, :3]
    # atan2(sin, cos) from the skew part and the trace: exact at small angles and near 180°
    # (and ~30x cheaper than scipy's Rotation.from_matrix, called per basin and per rival).
    skew = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    sin = 0.5 * float(np.sqrt(skew @ skew))
    cos = 0.5 * (float(np.trace(R)) - 1.0)
    return float(np.rad2deg(np.arctan2(sin, cos)))


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation (..., 3, 3) of rotation vectors (..., 3) (axis times angle in radians),
    Rodrigues; below 1e-12 rad, the first-order I + K."""
    w = np.asarray(rotvec, dtype=np.float64)
    # In plain floats, one vector at a time: a 3x3 is far below numpy's per-call cost.
    rows = [_rodrigues(*v) for v in w.reshape(-1, 3).tolist()]
    return np.array(rows, dtype=np.float64).reshape(*w.shape[:-1], 3, 3)


def _rodrigues(x: float, y: float, z: float) -> list[list[float]]:
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-12:
        return [[1.0, -z, y], [z, 1.0, -x], [-y, x, 1.0]]
    kx, ky, kz = x / angle, y / angle, z / angle
    c, s = math.cos(angle), math.sin(angle)
    v = 1.0 - c
    return [
        [c + kx * kx * v, kx * ky * v - kz * s, kx * kz * v + ky * s],
        [ky * kx * v + kz * s, c + ky * ky * v, ky * kz * v - kx * s],
        [kz * kx * v - ky * s, kz * ky * v + kx * s, c + kz * kz * v],
    ]


@dataclass(frozen=True)
class PoseError:
    """How far an estimated pose is from the true one.

    rotation_deg : angle of T_est^-1 T_true; max_point_error_mm / mean_point_error_mm : distances
    between the points mapped by T_est and by T_true.
    """

    rotation_deg: float
    max_point_error_mm: float
    mean_point_error_mm: float


def pose_error(T_est: np.ndarray, T_true: np.ndarray, points: np.ndarray) -> PoseError:
    """Error of T_est against T_true, both (4, 4), measured on points : (n, 3) in the source
    (curve) frame."""
    d = np.linalg.norm(apply_T(T_est, points) - apply_T(T_true, points), axis=1)
    return PoseError(
        rotation_deg=rotation_angle_deg(T_est[:3, :3].T @ T_true[:3, :3]),
        max_point_error_mm=float(d.max()),
        mean_point_error_mm=float(d.mean()),
    )
