"""Forward and inverse kinematics of the catalogue arms, and ABB's confdata.

Forward kinematics is py-opw-kinematics (``Robot.batch_forward``, the Rust OPW solver). The
inverse used inside the tool-rotation search is the same closed-form OPW solution written over
numpy arrays, all eight branches at once: the search asks for 36 rotations × every target
(about 20,000 poses), where the library's all-branch call ``Robot.reach`` (which also computes
each branch's Jacobian) takes 0.2-0.45 s on this machine against ~0.06 s here. The tests check
this solver against the library branch by branch (same slots, same angles) and every solution
through the library's forward kinematics; the planner checks the chosen solution the same way.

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
from py_opw_kinematics import KinematicModel, Robot

from aligner_engine.robot.catalogue import RobotModel

N_BRANCHES = 8


@lru_cache(maxsize=16)
def library_robot(model: RobotModel) -> Robot:
    """The py-opw-kinematics robot of a catalogue arm (degrees, mm)."""
    p = model.opw
    km = KinematicModel(
        a1=p.a1, a2=p.a2, b=p.b, c1=p.c1, c2=p.c2, c3=p.c3, c4=p.c4, offsets=p.offsets_deg
    )
    return Robot(km, degrees=True)


def forward(model: RobotModel, joints_deg: np.ndarray) -> np.ndarray:
    """Flange poses (n, 4, 4) in the base frame of joints (n, 6) in degrees."""
    q = np.ascontiguousarray(np.asarray(joints_deg, dtype=np.float64).reshape(-1, 6))
    return np.asarray(library_robot(model).batch_forward(q).as_matrix()).reshape(-1, 4, 4)


def wrap_deg(angles: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-180, 180] (the nearest value modulo a turn)."""
    return np.asarray(angles - 360.0 * np.round(angles / 360.0))


def inverse_all(model: RobotModel, T_base_flange: np.ndarray) -> np.ndarray:
    """All eight OPW branches of flange poses (n, 4, 4) -> joints (n, 8, 6) degrees.

    A branch that does not exist for a pose (wrist centre out of reach) is NaN. Limits are not
    applied here.
    """
    p = model.opw
    T = np.asarray(T_base_flange, dtype=np.float64).reshape(-1, 4, 4)
    n = len(T)
    R = T[:, :3, :3]
    C = T[:, :3, 3] - p.c4 * R[:, :, 2]  # wrist centre
    cx, cy, cz = C[:, 0], C[:, 1], C[:, 2]
    with np.errstate(invalid="ignore"):
        nx1 = np.sqrt(cx**2 + cy**2 - p.b**2) - p.a1
        t1 = np.arctan2(cy, cx)
        t2 = np.arctan2(p.b, nx1 + p.a1)
        th1_i, th1_ii = t1 - t2, t1 + t2 - np.pi
        t3 = cz - p.c1
        s1_2 = nx1**2 + t3**2
        t4 = nx1 + 2.0 * p.a1
        s2_2 = t4**2 + t3**2
        k2 = p.a2**2 + p.c3**2
        c2_2 = p.c2**2
        s1, s2 = np.sqrt(s1_2), np.sqrt(s2_2)
        A1 = np.arccos((s1_2 + c2_2 - k2) / (2.0 * s1 * p.c2))
        A2 = np.arccos((s2_2 + c2_2 - k2) / (2.0 * s2 * p.c2))
        k = 2.0 * p.c2 * np.sqrt(k2)
        B1 = np.arccos((s1_2 - c2_2 - k2) / k)
        B2 = np.arccos((s2_2 - c2_2 - k2) / k)
    g1, g2, psi3 = np.arctan2(nx1, t3), np.arctan2(t4, t3), np.arctan2(p.a2, p.c3)
    th1 = np.stack([th1_i, th1_i, th1_ii, th1_ii], axis=1)
    th2 = np.stack([-A1 + g1, A1 + g1, -A2 - g2, A2 - g2], axis=1)
    th3 = np.stack([B1 - psi3, -B1 - psi3, B2 - psi3, -B2 - psi3], axis=1)
    # Wrist: R_36 = R_03^T R with R_03 = Rz(θ1) Ry(θ2 + θ3) (OPW zero: forearm up), and
    # R_36 = Rz(θ4) Ry(θ5) Rz(θ6).
    c1, s1_ = np.cos(th1), np.sin(th1)
    c23, s23 = np.cos(th2 + th3), np.sin(th2 + th3)
    R03 = np.empty((n, 4, 3, 3))
    R03[..., 0, 0], R03[..., 0, 1], R03[..., 0, 2] = c1 * c23, -s1_, c1 * s23
    R03[..., 1, 0], R03[..., 1, 1], R03[..., 1, 2] = s1_ * c23, c1, s1_ * s23
    R03[..., 2, 0], R03[..., 2, 1], R03[..., 2, 2] = -s23, 0.0, c23
    M = np.matmul(np.swapaxes(R03, -1, -2), R[:, None])
    sb = np.sqrt(M[..., 0, 2] ** 2 + M[..., 1, 2] ** 2)
    th5 = np.arctan2(sb, M[..., 2, 2])
    th4 = np.arctan2(M[..., 1, 2], M[..., 0, 2])
    th6 = np.arctan2(M[..., 2, 1], -M[..., 2, 0])
    th4f = np.arctan2(-M[..., 1, 2], -M[..., 0, 2])
    th6f = np.arctan2(-M[..., 2, 1], M[..., 2, 0])
    J = np.empty((n, N_BRANCHES, 6))
    J[:, :4] = np.stack([th1, th2, th3, th4, th5, th6], axis=-1)
    J[:, 4:] = np.stack([th1, th2, th3, th4f, -th5, th6f], axis=-1)
    J = wrap_deg(np.rad2deg(J) + np.asarray(p.offsets_deg))
    J[np.isnan(J).any(axis=-1)] = np.nan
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
