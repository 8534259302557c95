r"""A planned tool path as RAPID module(s) for the cell.

What a robtarget means here. ``workpiece_on_robot`` (the paper's cell): the spindle is a
stationary tool (``tooldata`` robhold FALSE, ``tframe`` in WORLD) and the model a robot-held
work object (``wobjdata`` robhold TRUE, ``uframe`` = fixture in the wrist frame tool0,
``oframe`` = model in the fixture). RAPID then reads each robtarget as the pose of the
stationary TCP expressed in the work-object (object) frame, i.e. in MODEL coordinates, and moves
the robot so that the model comes to the spindle (RREF p.225: with a stationary tool, programmed
positions and speed refer to the work object). So the robtargets are exactly the planned TCP
poses in the model frame: position p_t, orientation of the TCP frame (z = -e1, into the work).
``tool_on_robot`` mirrors the data (tool robhold TRUE, frame in tool0; work object fixed, uframe
in WORLD); the robtargets are the same numbers, still the TCP in the object frame.

Every robtarget carries the robconf of the arm solution planned for it (aligner_engine.robot)
and configuration monitoring stays on (``ConfL \On``): the controller follows the planned
configuration or stops before moving (abb_controller_interface.md §6a).

Speeds: every cutting move runs at its planned speed (``ToolPath.speed_mm_s``): ``vTrim`` (the
feed) or, where the planner slowed the cut so that dense targets keep the controller's
interval, one ``LOCAL CONST speeddata`` per slower speed, named by its value
(``vTrim_12_5`` = 12.5 mm/s) and declared fastest first: a few names (the planner's speeds
are whole steps below the feed), the same text for the same path.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from aligner_engine.cell import CellProfile
from aligner_engine.cell import Pose as CellPose
from aligner_engine.rapid.module import RapidFile, RapidLimits, write_modules
from aligner_engine.rapid.names import sanitize_identifier
from aligner_engine.rapid.types import (
    ConfData,
    ConfL,
    Declaration,
    Instruction,
    JointTarget,
    LoadData,
    MoveAbsJ,
    MoveL,
    Orient,
    Pos,
    Pose,
    SetDO,
    SpeedData,
    ToolData,
    WaitTime,
    WObjData,
    ZoneData,
    render_number,
    robtarget_from_pose,
)
from aligner_engine.toolpath.leads import APPROACH, OVERLAP, PLUNGE, RETRACT
from aligner_engine.toolpath.planner import ToolPath

SPEED_CUT = "vTrim"
SPEED_PLUNGE = "vPlunge"
SPEED_AIR = "vAir"
ZONE_CUT = "zTrim"


def _pose(p: CellPose) -> Pose:
    return Pose(Pos(*p.xyz_mm), Orient(*p.quat_wxyz))


@lru_cache(maxsize=256)  # a program names a few speeds, once or twice per target
def cut_speed_name(speed_mm_s: float, feed_mm_s: float) -> str:
    """``vTrim`` at the feed, ``vTrim_<speed>`` below it (12.5 -> ``vTrim_12_5``)."""
    if render_number(speed_mm_s) == render_number(feed_mm_s):
        return SPEED_CUT
    return f"{SPEED_CUT}_{render_number(speed_mm_s).replace('.', '_')}"


def cell_declarations(
    cell: CellProfile, slow_speeds_mm_s: Sequence[float] = ()
) -> tuple[Declaration, ...]:
    """PERS tooldata / wobjdata for the mounting, LOCAL CONST speeds (the feed, the plunge,
    the air moves, then each of ``slow_speeds_mm_s``, fastest first) and the loop zone."""
    on_robot = cell.mounting == "workpiece_on_robot"
    tool = ToolData(
        robhold=not on_robot,
        tframe=_pose(cell.tool.frame),
        tload=LoadData(cell.tool.load_mass_kg, Pos(*cell.tool.load_cog_mm)),
    )
    wobj = WObjData(
        robhold=on_robot,
        ufprog=True,
        ufmec="",
        uframe=_pose(cell.workobject.uframe),
        oframe=_pose(cell.workobject.oframe),
    )
    p = cell.process
    return (
        Declaration("PERS", "tooldata", cell.tool.name, tool),
        Declaration("PERS", "wobjdata", cell.workobject.name, wobj),
        Declaration("LOCAL CONST", "speeddata", SPEED_CUT, SpeedData(p.feed_mm_s)),
        Declaration("LOCAL CONST", "speeddata", SPEED_PLUNGE, SpeedData(p.plunge_speed_mm_s)),
        Declaration("LOCAL CONST", "speeddata", SPEED_AIR, SpeedData(p.approach_speed_mm_s)),
        *(
            Declaration("LOCAL CONST", "speeddata", cut_speed_name(v, p.feed_mm_s), SpeedData(v))
            for v in sorted({float(render_number(v)) for v in slow_speeds_mm_s}, reverse=True)
        ),
        Declaration("LOCAL CONST", "zonedata", ZONE_CUT, ZoneData.of_size(p.loop_zone_mm)),
    )


def module_name_for(job_id: str, cell: CellProfile) -> str:
    """``TRIM_<job id>`` sanitised, short enough for the part suffix ``_P01``."""
    return sanitize_identifier(f"TRIM_{job_id}", cell.controller.max_identifier_length - 4)


def toolpath_modules(
    toolpath: ToolPath,
    cell: CellProfile,
    module_name: str,
    header: Sequence[str],
    robconf: np.ndarray,
    start_joints_deg: Sequence[float],
) -> tuple[RapidFile, ...]:
    """The program: a joint move to the approach point's planned joints (the arm takes the
    planned configuration before any linear move), the approach point, spindle on + spin-up
    wait, plunge (fine), the loop with the small zone, the overlap ending fine, retract (fine),
    spindle off.

    robconf : (k, 4) int [cf1, cf4, cf6, cfx] of every target (the arm solution);
    start_joints_deg : (6,) the solution's joints at the approach target.
    Returns the main module first (plus part modules when the program is split)."""
    tool, wobj = cell.tool.name, cell.workobject.name
    signal = cell.process.spindle_signal
    conf = np.asarray(robconf, dtype=np.int64)
    if conf.shape != (len(toolpath), 4):
        raise ValueError(f"robconf must be ({len(toolpath)}, 4), got {conf.shape}")

    def move(k: int, speed: str, zone: str) -> MoveL:
        target = robtarget_from_pose(
            toolpath.positions[k], toolpath.quaternions[k], ConfData(*(int(c) for c in conf[k]))
        )
        return MoveL(target, speed, zone, tool, wobj)

    kinds = toolpath.kinds
    last_cut = max(k for k, kind in enumerate(kinds) if kind == OVERLAP)
    feed = cell.process.feed_mm_s
    cut_speeds = [
        float(toolpath.speed_mm_s[k])
        for k, kind in enumerate(kinds)
        if kind not in (APPROACH, PLUNGE, RETRACT)
    ]
    if not all(0 < v <= feed + 1e-9 for v in cut_speeds):
        raise ValueError(f"cutting speeds must be in (0, feed {feed}] mm/s")
    slow = [v for v in cut_speeds if cut_speed_name(v, feed) != SPEED_CUT]
    q0 = tuple(float(v) for v in start_joints_deg)
    if len(q0) != 6:
        raise ValueError(f"start_joints_deg must have 6 angles, got {len(q0)}")
    setup: list[Instruction] = [ConfL(on=True)]
    body: list[Instruction] = []
    teardown: list[Instruction] = []
    for k, kind in enumerate(kinds):
        if kind == APPROACH:
            setup.append(MoveAbsJ(JointTarget(q0), SPEED_AIR, "fine", tool, wobj))
            setup.append(move(k, SPEED_AIR, "fine"))
            setup.append(SetDO(signal, 1))
            setup.append(WaitTime(cell.process.spin_up_s))
        elif kind == PLUNGE:
            setup.append(move(k, SPEED_PLUNGE, "fine"))
        elif kind == RETRACT:
            teardown.append(move(k, SPEED_AIR, "fine"))
        else:
            speed = cut_speed_name(float(toolpath.speed_mm_s[k]), feed)
            body.append(move(k, speed, "fine" if k == last_cut else ZONE_CUT))
    teardown.append(SetDO(signal, 0))
    limits = RapidLimits(
        max_lines_per_module=cell.controller.max_lines_per_module,
        max_line_length=cell.controller.max_line_length,
        max_identifier_length=cell.controller.max_identifier_length,
        module_dir=cell.controller.module_dir,
    )
    return write_modules(
        module_name, header, cell_declarations(cell, slow), setup, body, teardown, limits
    )
