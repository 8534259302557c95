"""The machining cell: how the robot, the spindle and the model fixture are arranged.

A cell profile is a TOML file (documented example: ``examples/cells/default.toml``). Every
field is required in the file, so a profile says everything about the cell it describes; the
defaults of the dataclasses below are the paper's cell (Huang et al., Sci Rep 14, 15017) and
equal the example file.

Mountings
---------
``workpiece_on_robot`` (the paper's cell, the default): the robot holds the dental model on its
fixture, the spindle stands still. In RAPID the spindle is a stationary tool (``tooldata``
robhold FALSE, ``tframe`` in the WORLD frame) and the model is a robot-held work object
(``wobjdata`` robhold TRUE, ``uframe`` = fixture in the wrist/tool0 frame, ``oframe`` = model in
the fixture frame). ``tool_on_robot`` is the mirror: spindle on the flange (robhold TRUE,
``tframe`` in tool0), model on a fixed table (robhold FALSE, ``uframe`` in WORLD).

Poses are ``xyz_mm`` (3 numbers) and ``quat_wxyz`` (4 numbers, scalar first, unit length).
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy.spatial.transform import Rotation

from aligner_engine.errors import AlignerInputError
from aligner_engine.io import read_text
from aligner_engine.robot.catalogue import CATALOGUE

Mounting = Literal["workpiece_on_robot", "tool_on_robot"]
MOUNTINGS: tuple[str, ...] = ("workpiece_on_robot", "tool_on_robot")
_SIGNAL_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,31}$")


@dataclass(frozen=True)
class Pose:
    """A frame: position in mm and orientation as a unit quaternion [w, x, y, z]."""

    xyz_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        """The pose as a (4, 4) float64 homogeneous transform."""
        w, x, y, z = self.quat_wxyz
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
        T[:3, 3] = self.xyz_mm
        return T


@dataclass(frozen=True)
class ControllerProfile:
    """The controller the program is for and the limits its modules must respect.

    Identifier, line and module-size limits are UNVERIFIED for real controllers
    (abb_controller_interface.md §5), hence configurable; the defaults are conservative.
    """

    name: str = "IRC5_TRIM_1"
    task: str = "T_ROB1"
    # Controller directory the main module loads split part modules from (UNVERIFIED path).
    module_dir: str = "HOME:/trim"
    max_lines_per_module: int = 5000  # RoboDK's MAX_LINES_X_PROG
    max_line_length: int = 80
    max_identifier_length: int = 32
    # Shortest time between consecutive cutting targets at the feed. Denser targets stop the
    # program with event 50078 "too many closely spaced positions"; the threshold depends on
    # speed and zones and is not documented (abb_controller_interface.md §6a): UNVERIFIED.
    # 0.04 s (25 targets/s, 0.88 mm at 22 mm/s) is almost half the 0.5 mm / 44 targets/s
    # posted before and keeps the chord error of the scans' trim lines within the chord
    # tolerance (docs/robot_kinematics.md); raise it if a controller still reports 50078.
    min_target_interval_s: float = 0.04


@dataclass(frozen=True)
class RobotProfile:
    """The arm that runs the cell's programs, and how close to its limits it may go.

    model : a catalogue name (aligner_engine.robot.catalogue, e.g. ``IRB1600-6/1.2``).
    base_frame : the robot base frame in WORLD (ABB's base frame: z up along axis 1).
    limit_margin_deg : a program is ``ok`` only if every joint stays this far inside its
        limits; closer (but inside) it needs an operator's review.
    singularity_margin_deg : the same for |J5| (the wrist singularity at J5 = 0).
    """

    model: str = "IRB1600-6/1.2"
    base_frame: Pose = Pose()
    limit_margin_deg: float = 5.0
    singularity_margin_deg: float = 10.0


@dataclass(frozen=True)
class ToolProfile:
    """The spindle as RAPID ``tooldata``.

    frame : the TCP (cutter tip centre, z along the cutter axis pointing out of the spindle).
        In WORLD for ``workpiece_on_robot``, in tool0 for ``tool_on_robot``.
    load_mass_kg / load_cog_mm : ``tload``. With a stationary tool (workpiece_on_robot) this is
        the load the robot carries: fixture plus model (RREF p.225-226).
    """

    name: str = "tSpindle"
    # Spindle down at [750, 0, 1000]: where the default arm (IRB 1600-6/1.2 at the origin)
    # reaches every reference arch with margins (docs/robot_kinematics.md).
    frame: Pose = Pose(xyz_mm=(750.0, 0.0, 1000.0), quat_wxyz=(0.0, 0.0, 1.0, 0.0))
    load_mass_kg: float = 0.5
    load_cog_mm: tuple[float, float, float] = (0.0, 0.0, 40.0)


@dataclass(frozen=True)
class WorkObjectProfile:
    """The model fixture as RAPID ``wobjdata``.

    uframe : fixture (user frame). In tool0 for ``workpiece_on_robot``, in WORLD for
        ``tool_on_robot``.
    oframe : the model's machining frame in the fixture frame; robtargets are model coordinates.
    """

    name: str = "wModel"
    uframe: Pose = Pose(xyz_mm=(0.0, 0.0, 60.0))
    oframe: Pose = Pose()


@dataclass(frozen=True)
class CutterProfile:
    """Cutter and holder: two coaxial cylinders along the tool axis, from the tip up.

    The cutter is a flat-bottom tungsten-carbide single-edge mill (paper); ``cut_depth_mm`` is
    how deep its tip goes below the outer surface of the sheet (paper: 2 mm).
    """

    kind: str = "flat-bottom tungsten carbide single-edge"
    diameter_mm: float = 1.5
    flute_length_mm: float = 6.0
    holder_diameter_mm: float = 6.0
    holder_length_mm: float = 30.0
    cut_depth_mm: float = 2.0


@dataclass(frozen=True)
class ProcessProfile:
    """Cutting parameters (paper: 35,000 rpm, 1320 mm/min = 22 mm/s average feed).

    offset_normal_mm / offset_lateral_mm : the TCP is p_t = p_h + x·n + y·m, n the outward
        surface normal, m = n × tangent (in the surface, across the path). The default x puts the
        tip ``cut_depth_mm`` below the sheet's outer surface: x = sheet - cut depth.
    """

    feed_mm_s: float = 22.0
    spindle_rpm: float = 35000.0
    spindle_signal: str = "doSpindleOn"
    spin_up_s: float = 2.0
    approach_mm: float = 10.0
    retract_mm: float = 10.0
    approach_speed_mm_s: float = 100.0
    plunge_speed_mm_s: float = 10.0
    overlap_mm: float = 3.0
    loop_zone_mm: float = 0.3  # corner zone on the loop (z0 size); plunge and retract are fine
    offset_normal_mm: float = -1.25
    offset_lateral_mm: float = 0.0
    # Largest distance the programmed (straight) moves may leave the planned cutting line
    # when targets are thinned out to the controller's spacing. 0.07 mm keeps the p95 of the
    # cut's deviation from smooth designs within 0.05 mm; 0.1 mm is an 8 % shorter cycle at
    # a p95 of 0.065 mm (docs/toolpath_and_rapid.md).
    chord_tolerance_mm: float = 0.07


@dataclass(frozen=True)
class CellProfile:
    """One machining cell; defaults are the paper's cell and equal examples/cells/default.toml."""

    name: str = "default"
    mounting: Mounting = "workpiece_on_robot"
    sheet_thickness_mm: float = 0.75
    controller: ControllerProfile = ControllerProfile()
    robot: RobotProfile = RobotProfile()
    tool: ToolProfile = ToolProfile()
    workobject: WorkObjectProfile = WorkObjectProfile()
    cutter: CutterProfile = CutterProfile()
    process: ProcessProfile = ProcessProfile()


# ----------------------------------------------------------------------------------------------
# Loading and validation


def load_cell_profile(path: str | Path) -> CellProfile:
    """Read and validate a cell profile TOML file.

    Raises AlignerInputError naming the first bad field, e.g.
    ``cell.cutter.diameter_mm: must be > 0``.
    """
    text = read_text(path, "cell profile", (".toml",))
    return parse_cell_profile(text, source=str(path))


def parse_cell_profile(text: str, source: str = "cell") -> CellProfile:
    """Validate cell profile TOML text (see load_cell_profile)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise AlignerInputError(source, f"not valid TOML ({exc})") from exc
    except RecursionError:  # tomllib parses nested arrays and inline tables recursively
        raise AlignerInputError(
            source, "not a cell profile: arrays or tables nested too deeply to read"
        ) from None
    cell = _build(CellProfile, data, "cell")
    _check_cell(cell)
    return cell


def _build(cls: Any, data: Any, prefix: str) -> Any:
    if not isinstance(data, Mapping):
        raise AlignerInputError(prefix, "must be a table")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise AlignerInputError(f"{prefix}.{unknown[0]}", "unknown field")
    values: dict[str, Any] = {}
    defaults = cls()
    for f in fields(cls):
        name = f"{prefix}.{f.name}"
        if f.name not in data:
            raise AlignerInputError(name, "missing")
        default = getattr(defaults, f.name)
        values[f.name] = _value(default, data[f.name], name)
    return cls(**values)


def _value(default: Any, value: Any, name: str) -> Any:
    if is_dataclass(default):
        return _build(type(default), value, name)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise AlignerInputError(name, "must be true or false")
        return value
    if isinstance(default, int) and not isinstance(default, bool):
        if not isinstance(value, int) or isinstance(value, bool):
            raise AlignerInputError(name, "must be an integer")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise AlignerInputError(name, "must be a number")
        if not math.isfinite(value):
            raise AlignerInputError(name, "must be finite")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise AlignerInputError(name, "must be a string")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, list) or len(value) != len(default):
            raise AlignerInputError(name, f"must be a list of {len(default)} numbers")
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise AlignerInputError(name, f"must be a list of {len(default)} finite numbers")
            out.append(float(v))
        return tuple(out)
    raise TypeError(f"unsupported field type at {name}")  # a programming error, not input


def _positive(value: float, name: str) -> None:
    if not value > 0:
        raise AlignerInputError(name, "must be > 0")


def _identifier(value: str, name: str, limit: int) -> None:
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", value) or len(value) > limit:
        raise AlignerInputError(
            name,
            f"must be a RAPID identifier (letter first, letters/digits/_, ≤ {limit} chars)",
        )


def _check_pose(pose: Pose, name: str) -> None:
    norm = math.sqrt(sum(q * q for q in pose.quat_wxyz))
    # RAPID wants normalised orientations; allow rounding in the file (written normalised).
    if abs(norm - 1.0) > 1e-4:
        raise AlignerInputError(f"{name}.quat_wxyz", f"must be a unit quaternion (norm {norm:g})")


def _check_cell(cell: CellProfile) -> None:
    if cell.mounting not in MOUNTINGS:
        raise AlignerInputError("cell.mounting", f"must be one of {', '.join(MOUNTINGS)}")
    if not cell.name.strip():
        raise AlignerInputError("cell.name", "must not be empty")
    _positive(cell.sheet_thickness_mm, "cell.sheet_thickness_mm")
    c = cell.controller
    for attr in ("max_lines_per_module", "max_line_length", "max_identifier_length"):
        _positive(getattr(c, attr), f"cell.controller.{attr}")
    if c.max_lines_per_module < 100:
        raise AlignerInputError("cell.controller.max_lines_per_module", "must be ≥ 100")
    if c.max_line_length < 60:
        raise AlignerInputError("cell.controller.max_line_length", "must be ≥ 60")
    if c.max_identifier_length < 16:
        raise AlignerInputError("cell.controller.max_identifier_length", "must be ≥ 16")
    _identifier(c.task, "cell.controller.task", c.max_identifier_length)
    if not c.name.strip():
        raise AlignerInputError("cell.controller.name", "must not be empty")
    if not c.module_dir or '"' in c.module_dir or len(c.module_dir) > 60:
        raise AlignerInputError("cell.controller.module_dir", "must be a path of 1..60 chars")
    if not 0 <= c.min_target_interval_s <= 1.0:
        raise AlignerInputError("cell.controller.min_target_interval_s", "must be 0..1 s")
    _check_robot(cell.robot)
    _identifier(cell.tool.name, "cell.tool.name", c.max_identifier_length)
    _identifier(cell.workobject.name, "cell.workobject.name", c.max_identifier_length)
    if cell.tool.name == cell.workobject.name:
        raise AlignerInputError("cell.workobject.name", "must differ from cell.tool.name")
    _check_pose(cell.tool.frame, "cell.tool.frame")
    _check_pose(cell.workobject.uframe, "cell.workobject.uframe")
    _check_pose(cell.workobject.oframe, "cell.workobject.oframe")
    _positive(cell.tool.load_mass_kg, "cell.tool.load_mass_kg")
    cu = cell.cutter
    for attr in (
        "diameter_mm",
        "flute_length_mm",
        "holder_diameter_mm",
        "holder_length_mm",
        "cut_depth_mm",
    ):
        _positive(getattr(cu, attr), f"cell.cutter.{attr}")
    if cu.holder_diameter_mm < cu.diameter_mm:
        raise AlignerInputError("cell.cutter.holder_diameter_mm", "must be ≥ cutter diameter_mm")
    if cu.cut_depth_mm >= cu.flute_length_mm:
        raise AlignerInputError("cell.cutter.cut_depth_mm", "must be < flute_length_mm")
    p = cell.process
    for attr in (
        "feed_mm_s",
        "spindle_rpm",
        "approach_mm",
        "retract_mm",
        "approach_speed_mm_s",
        "plunge_speed_mm_s",
        "loop_zone_mm",
    ):
        _positive(getattr(p, attr), f"cell.process.{attr}")
    if p.spin_up_s < 0:
        raise AlignerInputError("cell.process.spin_up_s", "must be ≥ 0")
    if p.overlap_mm < 0:
        raise AlignerInputError("cell.process.overlap_mm", "must be ≥ 0")
    if p.feed_mm_s > 500:
        raise AlignerInputError("cell.process.feed_mm_s", "must be ≤ 500 mm/s for trimming")
    if not _SIGNAL_RE.match(p.spindle_signal):
        raise AlignerInputError("cell.process.spindle_signal", "must be a RAPID signal name")
    if not 0.001 <= p.chord_tolerance_mm <= 1.0:
        raise AlignerInputError("cell.process.chord_tolerance_mm", "must be 0.001..1 mm")
    if p.approach_mm <= cu.cut_depth_mm:
        raise AlignerInputError("cell.process.approach_mm", "must be > cutter.cut_depth_mm")


def _check_robot(robot: RobotProfile) -> None:
    if robot.model not in CATALOGUE:
        raise AlignerInputError(
            "cell.robot.model", f"must be one of {', '.join(sorted(CATALOGUE))}"
        )
    _check_pose(robot.base_frame, "cell.robot.base_frame")
    if not 0 <= robot.limit_margin_deg <= 45:
        raise AlignerInputError("cell.robot.limit_margin_deg", "must be 0..45°")
    if not 0 <= robot.singularity_margin_deg <= 45:
        raise AlignerInputError("cell.robot.singularity_margin_deg", "must be 0..45°")
