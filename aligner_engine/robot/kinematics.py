"""Forward and inverse kinematics of the catalogue arms, and ABB's confdata.

Both directions are py-opw-kinematics (the Rust OPW solver): ``batch_forward`` and ``reach``,
which returns all eight branches of every pose at once (the tool-rotation search asks for 36
rotations × every target of the thinned program, ~5,000 poses). They are called on the
library's compiled robot (``py_opw_kinematics._internal.Robot``, typed by the package's stub),
which takes and returns flattened 4×4 matrices: the Python wrapper round-trips every pose
through scipy's RigidTransform, whose validation costs as much as a fifth of the solve.

Branch slots follow the library: ``s = 4·wrist_flip + 2·shoulder + elbow``. Joint angles are
degrees, wrapped to [-180, 180]; J4/J6 turns beyond that are chosen by the redundancy search.
Poses are flange (tool0) frames in the robot base frame, (n, 4, 4), mm.

confdata (ABB RAPID reference, data type confdata; see ../shared/docs/abb_controller_interface.md
§5): cf1, cf4, cf6 are the quadrants of J1, J4, J6 — the quarter revolution the angle lies in,
floor(q / 90°), so 0..90° → 0, 90..180° → 1, -90..0° → -1, 360..450° → 4; cfx is the arm
configuration 0..7 = 4·(wrist centre behind axis 1) + 2·(wrist centre behind the lower arm) +
(J5 negative), the same encoding RoboDK's ABB post uses.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from py_opw_kinematics import KinematicModel
from py_opw_kinematics._internal import Robot

from aligner_engine.robot.catalogue import RobotModel

N_BRANCHES = 8
# reach() computes each branch's Jacobian conditioning (an SVD per branch, most of its
# time) except where the branch lies outside the given joint limits. The search never uses
# it, so it is given an empty window for every joint: every branch is "outside", no SVD is
# done; the joints are returned as without limits (limits are never applied to them).
_SKIP_CONDITIONING = [(1.0, -1.0)] * 6
_BLOCK_POSES = 256  # inverse_all's post-processing: 256 · 48 values (96 kB) at a time


@lru_cache(maxsize=16)
def library_robot(model: RobotModel) -> Robot:
    """The py-opw-kinematics (compiled) robot of a catalogue arm (degrees, mm)."""
    p = model.opw
    km = KinematicModel(
        a1=p.a1, a2=p.a2, b=p.b, c1=p.c1, c2=p.c2, c3=p.c3, c4=p.c4, offsets=p.offsets_deg
    )
    return Robot(km, True)


def forward(model: RobotModel, joints_deg: np.ndarray) -> np.ndarray:
    """Flange poses T_base_flange (n, 4, 4) of joints (n, 6) in degrees."""
    q = np.ascontiguousarray(np.asarray(joints_deg, dtype=np.float64).reshape(-1, 6))
    return np.asarray(library_robot(model).batch_forward(q, None)).reshape(-1, 4, 4)


def wrap_deg(angles: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-180, 180] (the nearest value modulo a turn)."""
    # In one buffer: large temporaries cost (fresh pages).
    wrapped = np.asarray(np.divide(angles, 360.0))
    np.round(wrapped, out=wrapped)
    wrapped *= 360.0
    return np.subtract(angles, wrapped, out=wrapped)


def inverse_all(model: RobotModel, T_base_flange: np.ndarray) -> np.ndarray:
    """All eight OPW branches of flange poses (n, 4, 4) -> joints (n, 8, 6) degrees.

    py-opw-kinematics ``reach``: every branch that exists in a stable slot, no continuity
    selection and no limit filtering (the redundancy search applies the limits with their
    margins and the multi-turn ranges itself). A branch that does not exist for a pose (wrist
    centre out of reach) is NaN.
    """
    T = np.ascontiguousarray(np.asarray(T_base_flange, dtype=np.float64).reshape(-1, 16))
    joints = library_robot(model).reach(T, _SKIP_CONDITIONING, None, 1)[0]
    J = np.asarray(joints, dtype=np.float64).reshape(-1, N_BRANCHES, 6)
    # Wrapped (as wrap_deg) in the library's array, block by block: a temporary as large as
    # J (MB for the search) costs more in fresh pages than the arithmetic does.
    tmp = np.empty((min(len(J), _BLOCK_POSES), N_BRANCHES, 6))
    ones = np.ones(6)
    for i in range(0, len(J), _BLOCK_POSES):
        block = J[i : i + _BLOCK_POSES]
        t = tmp[: len(block)]
        np.divide(block, 360.0, out=t)
        np.round(t, out=t)
        t *= 360.0
        np.subtract(block, t, out=block)
        # A branch with any NaN joint is NaN whole. A row's sum is NaN iff one of its joints
        # is (no inf is left: wrapping makes it NaN): cheaper than a reduction over six.
        missing = np.isnan(block @ ones)
        if missing.any():
            block[missing] = np.nan
    return J


def confdata(model: RobotModel, joints_deg: np.ndarray) -> np.ndarray:
    """ABB confdata (n, 4) int [cf1, cf4, cf6, cfx] of joints (n, 6) degrees (unwrapped)."""
    q = np.asarray(joints_deg, dtype=np.float64).reshape(-1, 6)
    p = model.opw
    raw = np.deg2rad(q - np.asarray(p.offsets_deg))
    th2, th3 = raw[:, 1], raw[:, 2]
    # Arm plane after J1: x forward, z up; J2 at (a1, c1); lower arm u, wrist centre w from J2.
    u = np.stack([np.sin(th2), np.cos(th2)], axis=1)
    psi3, kk = np.arctan2(p.a2, p.c3), np.hypot(p.a2, p.c3)
    w = p.c2 * u + kk * np.stack([np.sin(th2 + th3 + psi3), np.cos(th2 + th3 + psi3)], axis=1)
    behind_axis1 = (p.a1 + w[:, 0]) < 0.0
    behind_lower_arm = (u[:, 1] * w[:, 0] - u[:, 0] * w[:, 1]) < 0.0
    flip = q[:, 4] < 0.0
    cfx = 4 * behind_axis1.astype(int) + 2 * behind_lower_arm.astype(int) + flip.astype(int)
    quad = np.floor(q[:, [0, 3, 5]] / 90.0 + 1e-9).astype(int)
    return np.column_stack([quad, cfx])
