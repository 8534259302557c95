"""Kinematics of the catalogue arms: the vectorised IK against py-opw-kinematics, FK(IK(p)) = p,
the calibration (all-zero) pose against the published URDF chains, ABB's confdata."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aligner_engine.robot.catalogue import CATALOGUE, RobotModel
from aligner_engine.robot.kinematics import (
    confdata,
    forward,
    inverse_all,
    library_robot,
    wrap_deg,
)

ARMS = list(CATALOGUE.values())
IDS = [m.name for m in ARMS]

# The URDF joint origins (m) and axes of each arm as published by ROS-Industrial (the files
# named in RobotModel.sources); tool0 is link_6 turned 90° about y. An independent forward
# chain: base -> J1 (z) -> J2 (y) -> J3 (y) -> J4 (x) -> J5 (y) -> J6 (x) -> tool0.
URDF_ORIGINS = {
    "IRB1200-5/0.9": [(0, 0, 0.3991), (0, 0, 0), (0, 0, 0.448), (0, 0, 0.042), (0.451, 0, 0),
                      (0.082, 0, 0)],
    "IRB1300-10/1.15": [(0, 0, 0.544), (0.15, 0, 0), (0, 0, 0.575), (0.425, 0, 0.04), (0, 0, 0),
                        (0.09, 0, 0)],
    "IRB1600-6/1.2": [(0, 0, 0), (0.15, 0, 0.4865), (0, 0, 0.475), (0.3, 0, 0), (0.3, 0, 0),
                      (0.065, 0, 0)],
    "IRB2600-12/1.85": [(0, 0, 0.445), (0.15, 0, 0), (0, 0, 0.9), (0, 0, 0.115), (0.795, 0, 0),
                        (0.085, 0, 0)],
}  # fmt: skip
AXES = ["z", "y", "y", "x", "y", "x"]


def urdf_forward(name: str, q_deg: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    for origin, axis, q in zip(URDF_ORIGINS[name], AXES, q_deg, strict=True):
        step = np.eye(4)
        step[:3, 3] = np.asarray(origin) * 1000.0
        step[:3, :3] = Rotation.from_euler(axis, q, degrees=True).as_matrix()
        T = T @ step
    tool0 = np.eye(4)
    tool0[:3, :3] = Rotation.from_euler("y", 90, degrees=True).as_matrix()
    return T @ tool0


def random_joints(model: RobotModel, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo = np.maximum(np.asarray(model.lower_deg), -175.0)
    hi = np.minimum(np.asarray(model.upper_deg), 175.0)
    q = rng.uniform(lo, hi, (n, 6))
    q[:, 4] = np.where(np.abs(q[:, 4]) < 2.0, 2.0, q[:, 4])  # away from the wrist singularity
    return q


@pytest.mark.parametrize("model", ARMS, ids=IDS)
def test_ik_without_the_conditioning_gives_the_library_joints_without_limits(
    model: RobotModel,
) -> None:
    # inverse_all skips the library's Jacobian conditioning by an empty limit window; the
    # joints must be exactly those reach() gives without limits (limits never filter them).
    T = forward(model, random_joints(model, 300, seed=3))
    T[::7, :3, 3] *= 3.0  # some out of reach: NaN branches
    plain = library_robot(model).reach(np.ascontiguousarray(T.reshape(-1, 16)), None, None, 1)[0]
    expected = wrap_deg(np.asarray(plain).reshape(-1, 8, 6))
    expected[np.isnan(expected).any(axis=-1)] = np.nan
    got = inverse_all(model, T)
    assert np.isnan(got).any()
    assert np.array_equal(got, expected, equal_nan=True)


@pytest.mark.parametrize("model", ARMS, ids=IDS)
def test_fk_of_every_ik_solution_gives_back_the_pose(model: RobotModel) -> None:
    q = random_joints(model, 500)
    T = forward(model, q)
    J = inverse_all(model, T)
    exists = ~np.isnan(J).any(axis=-1)
    back = forward(model, np.nan_to_num(J.reshape(-1, 6))).reshape(-1, 8, 4, 4)
    err = np.abs(back - T[:, None])
    assert err[exists][:, :3, 3].max() < 1e-6  # mm
    assert err[exists][:, :3, :3].max() < 1e-9
    # The joints the pose came from are one of the solutions (angles modulo a turn).
    d = np.abs(wrap_deg(J - wrap_deg(q)[:, None])).max(axis=-1)
    assert (np.nanmin(d, axis=1) < 1e-6).all()


@pytest.mark.parametrize("model", ARMS, ids=IDS)
def test_calibration_pose_and_random_joints_against_the_published_chain(
    model: RobotModel,
) -> None:
    zero = np.zeros((1, 6))
    assert np.allclose(forward(model, zero)[0], urdf_forward(model.name, zero[0]), atol=1e-6)
    # ABB's calibration pose: the flange points forward (tool0 z = base x), x down.
    T0 = forward(model, zero)[0]
    assert np.allclose(T0[:3, 2], [1, 0, 0]) and np.allclose(T0[:3, 0], [0, 0, -1])
    for q in random_joints(model, 20, seed=2):
        assert np.allclose(forward(model, q[None])[0], urdf_forward(model.name, q), atol=1e-6)


def test_calibration_pose_figures_of_the_irb1600() -> None:
    # Wrist centre at a1 + c3 = 750 mm forward, c1 + c2 = 961.5 mm up; flange 65 mm further.
    T0 = forward(CATALOGUE["IRB1600-6/1.2"], np.zeros((1, 6)))[0]
    assert np.allclose(T0[:3, 3], [815.0, 0.0, 961.5])


def test_unreachable_pose_has_no_branch() -> None:
    T = np.eye(4)
    T[:3, 3] = [5000.0, 0.0, 0.0]
    assert np.isnan(inverse_all(CATALOGUE["IRB1600-6/1.2"], T[None])).all()


def test_confdata_quadrants_and_configuration() -> None:
    model = CATALOGUE["IRB1600-6/1.2"]
    q = np.array(
        [
            [0, 0, 0, 0, 30, 0],  # the usual pose: everything in front, J5 positive
            [0, 0, 0, 0, -30, 0],  # wrist flipped
            [95, 10, 0, -100, 30, 400],  # J1 2nd quadrant, J4 -2, J6 a turn and more
            [-0.5, 0, 0, 89.9, 30, -90.0],
        ]
    )
    c = confdata(model, q)
    assert c.tolist() == [[0, 0, 0, 0], [0, 0, 0, 1], [1, -2, 4, 0], [-1, 0, -1, 0]]


@pytest.mark.parametrize("model", ARMS, ids=IDS)
def test_the_eight_branches_are_the_eight_configurations(model: RobotModel) -> None:
    # A pose all eight branches reach: shoulder front/back × elbow × wrist = cfx 0..7.
    T = forward(model, np.array([[10.0, 20.0, -20.0, 30.0, 40.0, 50.0]]))
    J = inverse_all(model, T)[0]
    usable = ~np.isnan(J).any(axis=-1)
    cfx = confdata(model, J[usable])[:, 3]
    assert len(set(cfx.tolist())) == int(usable.sum())
    assert set(cfx.tolist()) <= set(range(8))
