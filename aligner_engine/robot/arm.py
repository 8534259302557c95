"""A planned tool path on the cell's arm: tool rotation, joints, timing, verdict.

``plan_arm(toolpath, cell)`` turns every program target into a flange pose for the cell's
mounting and robot base, resolves the free rotation about the tool axis (redundancy.py),
checks the chosen joints through py-opw-kinematics' forward kinematics (they must give back
the targets), and times every move by the slowest of the programmed speed and each joint's
angle over its maximum speed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from aligner_engine.cell import CellProfile
from aligner_engine.errors import AlignerError
from aligner_engine.robot.catalogue import JOINT_NAMES, RobotModel, robot_model
from aligner_engine.robot.kinematics import forward
from aligner_engine.robot.redundancy import (
    ArmSolution,
    Frames,
    RedundancyConfig,
    flange_poses,
    resolve,
)
from aligner_engine.toolpath.frames import rotations_to_quaternions
from aligner_engine.toolpath.leads import APPROACH, RETRACT
from aligner_engine.toolpath.planner import ToolPath

# Chosen joints must reproduce their targets through the library's forward kinematics.
_FK_TOLERANCE_MM = 1e-4


@dataclass(frozen=True)
class ArmTiming:
    """Move times (k - 1,) s: at the programmed speed, and as the joints allow.

    joint_limited_s : max(feed time, each joint's angle / its maximum speed) per move;
    pacing_joint : (k - 1,) index of the joint that sets the pace, -1 where the feed does.
    """

    feed_s: np.ndarray
    joint_limited_s: np.ndarray
    pacing_joint: np.ndarray


@dataclass(frozen=True)
class ArmPlan:
    """The arm's solution for a tool path and the figures reported with it."""

    model: RobotModel
    solution: ArmSolution
    quaternions: np.ndarray  # (k, 4) [w, x, y, z] of the targets after the tool rotation
    timing: ArmTiming
    fixed_time_s: float  # spin-up and other waits, the same for both cycle times

    @property
    def feed_cycle_time_s(self) -> float:
        return float(self.fixed_time_s + self.timing.feed_s.sum())

    @property
    def joint_limited_cycle_time_s(self) -> float:
        return float(self.fixed_time_s + self.timing.joint_limited_s.sum())

    def summary(self, cell: CellProfile) -> dict[str, Any]:
        """The ``robot`` section of path.json / result.json."""
        s = self.solution
        paced = np.flatnonzero(self.timing.pacing_joint >= 0)
        pacing: dict[str, int] = {}
        for j in self.timing.pacing_joint[paced]:
            pacing[JOINT_NAMES[int(j)]] = pacing.get(JOINT_NAMES[int(j)], 0) + 1
        slow = self.timing.joint_limited_s - self.timing.feed_s
        return {
            "model": self.model.name,
            "base_frame": {
                "xyz_mm": list(cell.robot.base_frame.xyz_mm),
                "quat_wxyz": list(cell.robot.base_frame.quat_wxyz),
            },
            "mounting": cell.mounting,
            "feasible": s.feasible,
            "within_margins": s.within_margins,
            "limit_margin_deg": cell.robot.limit_margin_deg,
            "singularity_margin_deg": cell.robot.singularity_margin_deg,
            "configuration": int(s.confdata[0, 3]),
            "branch": s.branch,
            "min_abs_j5_deg": round(s.min_abs_j5_deg, 2),
            "j4_travel_deg": round(float(s.travel_deg[3]), 2),
            "j6_travel_deg": round(float(s.travel_deg[5]), 2),
            "travel_deg": _per_axis(s.travel_deg),
            "min_margin_deg": _per_axis(s.margin_deg),
            "tool_rotation_deg": {
                "min": round(float(s.rotation_deg.min()), 2),
                "max": round(float(s.rotation_deg.max()), 2),
            },
            "cycle_time_feed_s": round(self.feed_cycle_time_s, 3),
            "cycle_time_joint_limited_s": round(self.joint_limited_cycle_time_s, 3),
            "joint_paced_moves": len(paced),
            "joint_paced_by": dict(sorted(pacing.items())),
            "joint_paced_targets": [int(t) + 1 for t in paced[np.argsort(-slow[paced])][:10]],
            "reasons": list(s.problems),
        }


def _per_axis(values: np.ndarray) -> dict[str, float]:
    return {n: round(float(v), 2) for n, v in zip(JOINT_NAMES, values, strict=True)}


def cell_frames(cell: CellProfile) -> Frames:
    """flange = left · target^(±1) · right for the cell's mounting (see Frames)."""
    base_inv = np.linalg.inv(cell.robot.base_frame.matrix())
    tool = cell.tool.frame.matrix()
    uframe = cell.workobject.uframe.matrix()
    oframe = cell.workobject.oframe.matrix()
    if cell.mounting == "workpiece_on_robot":
        # world: tool = flange · uframe · oframe · target  =>  flange = tool · target⁻¹ · ...
        return Frames(base_inv @ tool, np.linalg.inv(oframe) @ np.linalg.inv(uframe), True)
    # world: flange · tool = uframe · oframe · target  =>  flange = uframe · oframe · target ·
    # tool⁻¹
    return Frames(base_inv @ uframe @ oframe, np.linalg.inv(tool), False)


def _rotations(quaternions: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    q = np.asarray(quaternions)
    return np.asarray(Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix())


def plan_arm(
    toolpath: ToolPath,
    cell: CellProfile,
    config: RedundancyConfig = RedundancyConfig(),  # noqa: B008 (frozen, immutable)
) -> ArmPlan:
    """Resolve the tool rotation of every target for the cell's arm (raises ArmReachError,
    see redundancy.resolve, when the arm cannot run the path)."""
    model = robot_model(cell.robot.model)
    frames = cell_frames(cell)
    kinds = toolpath.kinds
    positions = toolpath.positions
    dist = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    feed_s = dist / toolpath.speed_mm_s[1:]
    fixed_after = np.array(
        [kinds[t] == APPROACH or kinds[t + 1] == RETRACT for t in range(len(kinds) - 1)]
    )
    solution = resolve(
        model,
        frames,
        positions,
        _rotations(toolpath.quaternions),
        fixed_after,
        feed_s,
        cell.robot.limit_margin_deg,
        cell.robot.singularity_margin_deg,
        config,
    )
    # The chosen joints, through the library's forward kinematics, must give the targets.
    expected = flange_poses(frames, positions, solution.rotations, np.zeros(1))[:, 0]
    got = forward(model, solution.joints_deg)
    err = np.abs(got - expected)
    if err[:, :3, 3].max() > _FK_TOLERANCE_MM or err[:, :3, :3].max() > 1e-6:
        raise AlignerError(
            f"robot solution does not reproduce its targets (error {err.max():.2g}): a bug"
        )
    dq = np.abs(np.diff(solution.joints_deg, axis=0)) / np.asarray(model.max_speed_deg_s)
    joint_s = dq.max(axis=1)
    timing = ArmTiming(
        feed_s=feed_s,
        joint_limited_s=np.maximum(feed_s, joint_s),
        pacing_joint=np.where(joint_s > feed_s, dq.argmax(axis=1), -1),
    )
    return ArmPlan(
        model=model,
        solution=solution,
        quaternions=rotations_to_quaternions(solution.rotations),
        timing=timing,
        fixed_time_s=cell.process.spin_up_s,
    )
