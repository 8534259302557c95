"""The arm on real scans: one configuration with margins on every scan (default cell and the
tool_on_robot example), joints that reproduce the targets, robconf = the joints' quadrants,
joints.csv, the one-line failure of an unreachable cell, the review verdict inside margins."""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import numpy as np
import pytest

from aligner_engine.cases import DentalCase
from aligner_engine.cell import CellProfile, Pose, load_cell_profile
from aligner_engine.errors import RobotReachError
from aligner_engine.pipeline import PathResult, ProgramInfo, plan_and_post
from aligner_engine.rapid.checker import check_module
from aligner_engine.robot.arm import cell_frames, plan_arm
from aligner_engine.robot.catalogue import robot_model
from aligner_engine.robot.kinematics import confdata, forward
from aligner_engine.robot.redundancy import flange_poses
from aligner_engine.toolpath import plan_toolpath
from aligner_engine.toolpath.surface import Surface
from tests.engine.conftest import SCAN_NAMES

EXAMPLES = Path(__file__).resolve().parents[3] / "examples" / "cells"
INFO = ProgramInfo("J-ARM", "O-1", "2026-01-01T00:00:00Z", {}, "test")
CELLS = {
    "default": CellProfile(),
    "tool_on_robot": load_cell_profile(EXAMPLES / "irb1600_tool_on_robot.toml"),
}


@pytest.fixture(scope="module")
def surfaces(dental_cases: list[DentalCase]) -> list[Surface]:
    return [Surface(c.mesh) for c in dental_cases]


@pytest.mark.parametrize("cell_name", list(CELLS))
@pytest.mark.parametrize("i", range(len(SCAN_NAMES)), ids=SCAN_NAMES)
def test_one_configuration_with_margins_on_every_scan(
    dental_cases: list[DentalCase], surfaces: list[Surface], cell_name: str, i: int
) -> None:
    cell = CELLS[cell_name]
    path = plan_toolpath(surfaces[i], dental_cases[i].curve_on_model, cell)
    arm = plan_arm(path, cell)
    s = arm.solution
    model = robot_model(cell.robot.model)
    lo, hi = np.asarray(model.lower_deg), np.asarray(model.upper_deg)
    q = s.joints_deg
    assert s.feasible and s.within_margins, s.problems
    assert (q >= lo + cell.robot.limit_margin_deg).all() and (
        q <= hi - cell.robot.limit_margin_deg
    ).all()
    assert np.abs(q[:, 4]).min() >= cell.robot.singularity_margin_deg
    # ONE configuration: the same cfx everywhere, no joint jumps between neighbours.
    assert len(set(s.confdata[:, 3].tolist())) == 1
    assert np.abs(np.diff(q, axis=0)).max() < 30.0
    # The joints put the TCP on every target (library FK), turned only about the cutter axis.
    flange = forward(model, q)
    expected = flange_poses(cell_frames(cell), path.positions, s.rotations, np.zeros(1))[:, 0]
    assert np.abs(flange - expected)[:, :3, 3].max() < 1e-3
    assert np.abs(s.rotations[:, :, 2] + path.axes).max() < 1e-9
    # robconf is the quadrant encoding of exactly these joints.
    assert (s.confdata == confdata(model, q)).all()
    assert (s.confdata[:, :3] == np.floor(q[:, [0, 3, 5]] / 90.0 + 1e-9)).all()


@pytest.fixture(scope="module")
def posted(dental_cases: list[DentalCase], surfaces: list[Surface]) -> PathResult:
    return plan_and_post(surfaces[2], dental_cases[2].curve_on_model, CellProfile(), INFO)


def test_module_robconf_equals_the_joints_csv_solution(posted: PathResult) -> None:
    files = {a.name: a.data for a in posted.artifacts}
    table = np.loadtxt(io.StringIO(files["joints.csv"].decode()), delimiter=",", skiprows=1)
    assert files["joints.csv"].decode().splitlines()[0] == "target,j1,j2,j3,j4,j5,j6"
    assert table[:, 0].tolist() == list(range(len(posted.toolpath)))
    moves = [m for mod in posted.modules for m in check_module(mod.text).moves]
    assert len(moves) == len(table)
    model = robot_model(CellProfile().robot.model)
    expected = confdata(model, table[:, 1:])
    assert [m.robconf for m in moves] == [tuple(c) for c in expected.tolist()]
    assert "ConfL \\On;" in posted.modules[0].text and "ConfL \\Off;" not in posted.modules[0].text
    robot = posted.summary["robot"]
    assert robot["model"] == "IRB1600-6/1.2" and robot["feasible"] is True
    assert robot["cycle_time_joint_limited_s"] >= robot["cycle_time_feed_s"] - 1e-9
    assert set(robot["min_margin_deg"]) == {"J1", "J2", "J3", "J4", "J5", "J6"}
    assert posted.status == "ok" and posted.reasons == ()
    assert files["joints.png"][:8] == b"\x89PNG\r\n\x1a\n"


def test_unreachable_cell_fails_with_one_line(
    dental_cases: list[DentalCase], surfaces: list[Surface]
) -> None:
    far = dataclasses.replace(
        CellProfile(),
        robot=dataclasses.replace(CellProfile().robot, base_frame=Pose((3000.0, 0.0, 0.0))),
    )
    with pytest.raises(RobotReachError) as err:
        plan_and_post(surfaces[0], dental_cases[0].curve_on_model, far, INFO)
    message = str(err.value)
    assert "\n" not in message
    assert (
        message
        == "target 0: out of the IRB1600-6/1.2's reach (no arm solution) for every tool rotation"
    )
    assert err.value.target == 0


def test_joint_limit_failure_names_target_and_axis(
    dental_cases: list[DentalCase], surfaces: list[Surface]
) -> None:
    # The spindle pointing up, low in front of the arm: the wrist must bend past J5's ±115°.
    high = dataclasses.replace(
        CellProfile(),
        tool=dataclasses.replace(
            CellProfile().tool, frame=Pose((600.0, 0.0, 300.0), (1.0, 0.0, 0.0, 0.0))
        ),
    )
    with pytest.raises(
        RobotReachError,
        match=r"^target \d+: J\d -?\d+\.\d° beyond [+-]\d+° for every tool rotation$",
    ):
        plan_and_post(surfaces[0], dental_cases[0].curve_on_model, high, INFO)


def test_inside_the_margins_only_needs_review(
    dental_cases: list[DentalCase], surfaces: list[Surface]
) -> None:
    # Margins no layout keeps (45° from every limit): feasible, but only inside the margins.
    strict = dataclasses.replace(
        CellProfile(), robot=dataclasses.replace(CellProfile().robot, limit_margin_deg=45.0)
    )
    out = plan_and_post(surfaces[1], dental_cases[1].curve_on_model, strict, INFO)
    assert out.status == "needs_review"
    assert "robot_margins" in out.reasons
    robot = out.summary["robot"]
    assert robot["feasible"] is True and robot["within_margins"] is False
    assert robot["reasons"] and robot["reasons"][0].startswith("target ")
