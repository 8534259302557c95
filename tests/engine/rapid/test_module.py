"""Module text from a planned path: golden files, determinism, limits, splitting, read-back.

Golden files live in golden/; after an intended change of the output, regenerate them with
``UPDATE_GOLDEN=1 pytest tests/engine/rapid/test_module.py`` and review the diff.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aligner_engine.cell import CellProfile, ControllerProfile, load_cell_profile
from aligner_engine.rapid.checker import check_module
from aligner_engine.rapid.module import RapidFile, wrap_statement
from aligner_engine.rapid.program import module_name_for
from aligner_engine.rapid.program import toolpath_modules as write_program
from aligner_engine.robot.arm import plan_arm
from aligner_engine.toolpath import ToolPath, plan_toolpath
from tests.engine.toolpath.synthetic import circle, plane_model

GOLDEN = Path(__file__).parent / "golden"
HEADER = ["golden test program", "job GOLDEN1, order O-1, created 2026-01-01T00:00:00Z"]
TOOL_ON_ROBOT = (
    Path(__file__).resolve().parents[3] / "examples" / "cells" / "irb1600_tool_on_robot.toml"
)


def cell_for(mounting: str) -> CellProfile:
    if mounting == "tool_on_robot":
        return load_cell_profile(TOOL_ON_ROBOT)
    return CellProfile()


def toolpath_modules(
    path: ToolPath, cell: CellProfile, name: str, header: list[str]
) -> tuple[RapidFile, ...]:
    """The program as the pipeline writes it: the arm's tool rotation and robconf."""
    arm = plan_arm(path, cell)
    turned = dataclasses.replace(path, quaternions=arm.quaternions)
    s = arm.solution
    return write_program(turned, cell, name, header, s.confdata, s.joints_deg[0])


@pytest.fixture(scope="module")
def small_path() -> ToolPath:
    return plan_toolpath(plane_model(), circle(radius_mm=3.0, n=60), CellProfile())


def assert_golden(name: str, text: str) -> None:
    path = GOLDEN / name
    if os.environ.get("UPDATE_GOLDEN"):
        path.write_text(text)
    assert path.exists(), f"golden file {name} missing (run with UPDATE_GOLDEN=1)"
    assert text == path.read_text()


@pytest.mark.parametrize("mounting", ["workpiece_on_robot", "tool_on_robot"])
def test_module_matches_golden_file(mounting: str) -> None:
    cell = cell_for(mounting)
    path = plan_toolpath(plane_model(), circle(radius_mm=3.0, n=60), cell)
    (module,) = toolpath_modules(path, cell, module_name_for("GOLDEN1", cell), HEADER)
    assert_golden(f"small_{mounting}.mod", module.text)
    checked = check_module(module.text)
    tool = next(d for d in checked.declarations if d.type_name == "tooldata")
    assert tool.storage == "PERS"
    robhold_tool = "FALSE" if mounting == "workpiece_on_robot" else "TRUE"
    assert f"PERS tooldata tSpindle:=[{robhold_tool}," in module.text
    robhold_wobj = "TRUE" if mounting == "workpiece_on_robot" else "FALSE"
    assert f'PERS wobjdata wModel:=[{robhold_wobj},TRUE,"",' in module.text


def test_same_input_gives_byte_identical_text(small_path: ToolPath) -> None:
    cell = CellProfile()
    again = plan_toolpath(plane_model(), circle(radius_mm=3.0, n=60), cell)
    a = toolpath_modules(small_path, cell, "TRIM_X", HEADER)
    b = toolpath_modules(again, cell, "TRIM_X", HEADER)
    assert a == b


def test_program_structure(small_path: ToolPath) -> None:
    cell = CellProfile()
    (module,) = toolpath_modules(small_path, cell, "TRIM_X", HEADER)
    checked = check_module(module.text)
    lines = module.text.splitlines()
    assert all(len(line) <= 80 for line in lines)
    body = [line.strip() for line in lines]
    i_conf = body.index("ConfL \\On;")
    assert "ConfL \\Off;" not in body
    i_on = body.index("SetDO doSpindleOn,1;")
    i_wait = body.index("WaitTime 2;")
    i_off = body.index("SetDO doSpindleOn,0;")
    assert i_conf < i_on < i_wait < i_off
    moves = checked.moves
    assert len(moves) == len(small_path)
    zones = [m.zone for m in moves]
    speeds = [m.speed for m in moves]
    # approach fine, plunge fine, loop with the small zone, last overlap fine, retract fine
    assert zones[:2] == ["fine", "fine"] and zones[-2:] == ["fine", "fine"]
    assert set(zones[2:-2]) == {"zTrim"}
    # Before any linear move, a joint move puts the arm in the planned configuration.
    arm = plan_arm(small_path, cell)
    assert body.index("ConfL \\On;") < next(
        i for i, b in enumerate(body) if b.startswith("MoveAbsJ")
    )
    assert len(checked.joint_moves) == 1
    assert np.abs(np.array(checked.joint_moves[0]) - arm.solution.joints_deg[0]).max() < 1e-4
    assert speeds[0] == "vAir" and speeds[1] == "vPlunge" and speeds[-1] == "vAir"
    # The loop at the feed; where the last overlap move is short (it ends exactly at the
    # overlap's end, a fine point) the feed ramps down into it over the last few targets.
    loop_speeds = speeds[2:-1]
    at_feed = next(i for i in range(len(loop_speeds), 0, -1) if loop_speeds[i - 1] == "vTrim")
    assert set(loop_speeds[:at_feed]) == {"vTrim"} and len(loop_speeds) - at_feed <= 3
    assert all(m.wobj == "wModel" and m.tool == "tSpindle" for m in moves)
    assert "LOCAL CONST speeddata vTrim:=[22,500,5000,1000];" in module.text


def test_robtargets_read_back_match_the_planned_poses(small_path: ToolPath) -> None:
    (module,) = toolpath_modules(small_path, CellProfile(), "TRIM_X", HEADER)
    arm = plan_arm(small_path, CellProfile())
    moves = check_module(module.text).moves
    pos = np.array([m.position_mm for m in moves])
    quat = np.array([m.quat_wxyz for m in moves])
    assert np.abs(pos - small_path.positions).max() <= 0.0005 + 1e-9
    read = Rotation.from_quat(np.column_stack([quat[:, 1:], quat[:, 0]]))
    plan = Rotation.from_quat(np.column_stack([arm.quaternions[:, 1:], arm.quaternions[:, 0]]))
    assert np.rad2deg((read.inv() * plan).magnitude()).max() < 0.01
    # The arm only turned the targets about the cutter: the tool axis is the planned one.
    z_read = read.apply([0.0, 0.0, 1.0])
    assert np.abs(z_read + small_path.axes).max() < 1e-3
    assert [m.robconf for m in moves] == [tuple(c) for c in arm.solution.confdata.tolist()]


def test_long_program_is_split_into_parts_loaded_by_main() -> None:
    # Every planned target kept (no spacing floor, a tight chord tolerance): a long program.
    dense = dataclasses.replace(
        CellProfile(),
        controller=dataclasses.replace(ControllerProfile(), min_target_interval_s=0.0),
        process=dataclasses.replace(CellProfile().process, chord_tolerance_mm=0.001),
    )
    small_path = plan_toolpath(plane_model(), circle(radius_mm=3.0, n=60), dense)
    cell = dataclasses.replace(
        dense, controller=dataclasses.replace(dense.controller, max_lines_per_module=100)
    )
    (single,) = toolpath_modules(small_path, dense, "TRIM_X", HEADER)
    files = toolpath_modules(small_path, cell, "TRIM_X", HEADER)
    assert len(files) >= 3
    main, parts = files[0], files[1:]
    assert [p.name for p in parts] == [f"TRIM_X_P{k:02d}" for k in range(1, len(parts) + 1)]
    checked_main = check_module(main.text)
    assert checked_main.loads == tuple(f"HOME:/trim/{p.filename}" for p in parts)
    assert checked_main.late_calls == tuple(f"TRIM_X_R{k:02d}" for k in range(1, len(parts) + 1))
    all_moves = list(checked_main.moves[:2])
    for part in parts:
        assert part.text.count("\n") <= 100
        checked = check_module(part.text)
        assert checked.routines == (part.name.replace("_P", "_R"),)
        all_moves += checked.moves
    all_moves += checked_main.moves[2:]
    single_moves = check_module(single.text).moves
    assert [(m.position_mm, m.quat_wxyz, m.zone) for m in all_moves] == [
        (m.position_mm, m.quat_wxyz, m.zone) for m in single_moves
    ]
    assert_golden("split_main.mod", main.text)


def test_wrap_statement_never_breaks_strings() -> None:
    statement = 'Load \\Dynamic,"HOME:/a,b,c/' + "x" * 40 + '.mod";'
    lines = wrap_statement(statement, "    ", 70)
    assert '"HOME:/a,b,c/' in lines[-1]
    with pytest.raises(ValueError, match="cannot wrap"):
        wrap_statement('TPWrite "' + "y" * 90 + '";', "  ", 80)
    assert RapidFile("M", "").filename == "M.mod"


def test_slowed_cutting_moves_are_written_at_their_planned_speeds() -> None:
    import re

    from tests.engine.toolpath.test_planner import scalloped

    cell = CellProfile()
    # Scallops 0.6 mm wide, 0.5 mm deep: the planner keeps targets denser than the 0.88 mm
    # a target at the feed needs, and slows the cut there.
    path = plan_toolpath(plane_model(), scalloped(n_scallops=40, depth_mm=0.5), cell)
    assert path.summary["slowed_stretches"]["count"] > 0
    modules = toolpath_modules(path, cell, "TRIM_SLOW", HEADER)
    assert modules == toolpath_modules(path, cell, "TRIM_SLOW", HEADER)  # deterministic
    (module,) = modules
    checked = check_module(module.text)
    declared = {
        name: float(v)
        for name, v in re.findall(r"LOCAL CONST speeddata (\w+):=\[([0-9.]+),", module.text)
    }
    cut = [k for k, kind in enumerate(path.kinds) if kind in ("cut", "overlap")]
    written = np.array([declared[checked.moves[k].speed] for k in cut])
    assert np.array_equal(written, path.speed_mm_s[cut])
    assert any(checked.moves[k].speed.startswith("vTrim_") for k in cut)
    assert declared["vTrim_" + f"{path.speed_mm_s[cut].min():g}".replace(".", "_")] == (
        path.speed_mm_s[cut].min()
    )
    # declared once each, fastest first after the plunge and air speeds
    slow = [n for n in declared if n.startswith("vTrim_")]
    assert [declared[n] for n in slow] == sorted((declared[n] for n in slow), reverse=True)
