"""RAPID data and instructions as small immutable values that render themselves.

Modelled on rpiRobotics/abb_motion_program_exec ``rapid_types.py`` (field order from the
RAPID reference): each type is a frozen dataclass with ``render() -> str`` giving the RAPID
literal or statement on one line (the module writer wraps long lines). Numbers are rendered
deterministically: positions with 3 decimals (mm), quaternions normalised, scalar first, with
6 decimals, unused external axes as ``9E9``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

EXTAX_UNUSED = 9e9
POSITION_DECIMALS = 3
QUATERNION_DECIMALS = 6


def render_number(value: float, decimals: int = 3) -> str:
    """Shortest fixed-point text with at most ``decimals`` decimals (22.0 -> "22", no "-0")."""
    if not math.isfinite(value):
        raise ValueError(f"RAPID numbers must be finite, got {value}")
    if value == EXTAX_UNUSED:
        return "9E9"
    text = f"{value:.{decimals}f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def _fixed(values: Sequence[float], decimals: int) -> str:
    """``values`` with ``decimals`` decimals each (>= 1), comma-separated, no "-0.000"."""
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"RAPID numbers must be finite, got {tuple(values)}")
    zero = "0." + "0" * decimals
    # Every number has exactly `decimals` decimals, so "-0.000" can only be a whole number.
    return ",".join([f"{v:.{decimals}f}" for v in values]).replace("-" + zero, zero)


def _bool(value: bool) -> str:
    return "TRUE" if value else "FALSE"


@dataclass(frozen=True)
class Pos:
    """``pos`` [x, y, z] in mm (3 decimals)."""

    x: float
    y: float
    z: float

    def render(self) -> str:
        return "[" + _fixed((self.x, self.y, self.z), POSITION_DECIMALS) + "]"


@dataclass(frozen=True)
class Orient:
    """``orient`` quaternion [q1, q2, q3, q4] = [w, x, y, z], normalised on render (6 decimals).

    The sign is kept as given (q and -q are the same rotation); the planner keeps consecutive
    quaternions in one hemisphere.
    """

    q1: float
    q2: float
    q3: float
    q4: float

    def normalised(self) -> tuple[float, float, float, float]:
        n = math.sqrt(self.q1**2 + self.q2**2 + self.q3**2 + self.q4**2)
        if not n > 1e-9:
            raise ValueError("orient: zero quaternion")
        return (self.q1 / n, self.q2 / n, self.q3 / n, self.q4 / n)

    def render(self) -> str:
        return "[" + _fixed(self.normalised(), QUATERNION_DECIMALS) + "]"


@dataclass(frozen=True)
class Pose:
    """``pose`` [trans, rot]."""

    trans: Pos
    rot: Orient

    def render(self) -> str:
        return f"[{self.trans.render()},{self.rot.render()}]"


@dataclass(frozen=True)
class ConfData:
    """``confdata`` [cf1, cf4, cf6, cfx]: quadrants of J1, J4, J6 and the arm configuration
    (aligner_engine.robot.kinematics.confdata); with ``ConfL \\On`` the controller holds to it."""

    cf1: int = 0
    cf4: int = 0
    cf6: int = 0
    cfx: int = 0

    def render(self) -> str:
        return f"[{self.cf1},{self.cf4},{self.cf6},{self.cfx}]"


@dataclass(frozen=True)
class ExtJoint:
    """``extjoint`` [eax_a .. eax_f]; 9E9 = axis not used."""

    values: tuple[float, float, float, float, float, float] = (EXTAX_UNUSED,) * 6

    def render(self) -> str:
        return _extjoint_text(self.values)


@lru_cache(maxsize=64)
def _extjoint_text(values: tuple[float, ...]) -> str:
    # Every robtarget of a program carries the same external axes (all unused).
    return "[" + ",".join(render_number(v) for v in values) + "]"


@dataclass(frozen=True)
class RobTarget:
    """``robtarget`` [trans, rot, robconf, extax]: a TCP pose relative to the work object."""

    trans: Pos
    rot: Orient
    robconf: ConfData = field(default_factory=ConfData)
    extax: ExtJoint = field(default_factory=ExtJoint)

    def render(self) -> str:
        return (
            f"[{self.trans.render()},{self.rot.render()},"
            f"{self.robconf.render()},{self.extax.render()}]"
        )


@dataclass(frozen=True)
class JointTarget:
    """``jointtarget`` [robax, extax]: axis angles J1..J6 in degrees (4 decimals)."""

    robax: tuple[float, ...]
    extax: ExtJoint = field(default_factory=ExtJoint)

    def __post_init__(self) -> None:
        if len(self.robax) != 6:
            raise ValueError(f"jointtarget needs 6 axis angles, got {len(self.robax)}")

    def render(self) -> str:
        return (
            "[[" + ",".join(render_number(v, 4) for v in self.robax) + f"],{self.extax.render()}]"
        )


@dataclass(frozen=True)
class LoadData:
    """``loaddata`` [mass kg, cog, aom, ix, iy, iz]."""

    mass: float
    cog: Pos
    aom: Orient = field(default_factory=lambda: Orient(1.0, 0.0, 0.0, 0.0))
    ix: float = 0.0
    iy: float = 0.0
    iz: float = 0.0

    def render(self) -> str:
        rest = ",".join(render_number(v) for v in (self.ix, self.iy, self.iz))
        return f"[{render_number(self.mass)},{self.cog.render()},{self.aom.render()},{rest}]"


@dataclass(frozen=True)
class ToolData:
    """``tooldata`` [robhold, tframe, tload]."""

    robhold: bool
    tframe: Pose
    tload: LoadData

    def render(self) -> str:
        return f"[{_bool(self.robhold)},{self.tframe.render()},{self.tload.render()}]"


@dataclass(frozen=True)
class WObjData:
    """``wobjdata`` [robhold, ufprog, ufmec, uframe, oframe]."""

    robhold: bool
    ufprog: bool
    ufmec: str
    uframe: Pose
    oframe: Pose

    def render(self) -> str:
        return (
            f'[{_bool(self.robhold)},{_bool(self.ufprog)},"{self.ufmec}",'
            f"{self.uframe.render()},{self.oframe.render()}]"
        )


@dataclass(frozen=True)
class SpeedData:
    """``speeddata`` [v_tcp mm/s, v_ori deg/s, v_leax mm/s, v_reax deg/s]."""

    v_tcp: float
    v_ori: float = 500.0
    v_leax: float = 5000.0
    v_reax: float = 1000.0

    def render(self) -> str:
        return (
            "["
            + ",".join(render_number(v) for v in (self.v_tcp, self.v_ori, self.v_leax, self.v_reax))
            + "]"
        )


@dataclass(frozen=True)
class ZoneData:
    """``zonedata`` [finep, pzone_tcp, pzone_ori, pzone_eax, zone_ori, zone_leax, zone_reax].

    ``ZoneData.of_size(r)`` follows the built-in zones (z1 = [FALSE,1,1,1,0.1,1,0.1]).
    """

    finep: bool
    pzone_tcp: float
    pzone_ori: float
    pzone_eax: float
    zone_ori: float
    zone_leax: float
    zone_reax: float

    @staticmethod
    def of_size(size_mm: float) -> ZoneData:
        return ZoneData(False, size_mm, size_mm, size_mm, size_mm / 10, size_mm, size_mm / 10)

    def render(self) -> str:
        nums = (
            self.pzone_tcp,
            self.pzone_ori,
            self.pzone_eax,
            self.zone_ori,
            self.zone_leax,
            self.zone_reax,
        )
        return f"[{_bool(self.finep)}," + ",".join(render_number(v) for v in nums) + "]"


# ----------------------------------------------------------------------------------------------
# Declarations and instructions


RapidValue = RobTarget | ToolData | WObjData | SpeedData | ZoneData | LoadData | Pose


@dataclass(frozen=True)
class Declaration:
    """A module-level data declaration, e.g. ``PERS tooldata tSpindle := [...];``."""

    storage: str  # "PERS" | "CONST" | "VAR", optionally prefixed "LOCAL " / "TASK "
    type_name: str
    name: str
    value: RapidValue

    def render(self) -> str:
        return f"{self.storage} {self.type_name} {self.name}:={self.value.render()};"


@dataclass(frozen=True)
class MoveL:
    """``MoveL ToPoint, Speed, Zone, Tool \\WObj:=WObj;`` with an inline robtarget."""

    target: RobTarget
    speed: str
    zone: str
    tool: str
    wobj: str

    def render(self) -> str:
        return (
            f"MoveL {self.target.render()},{self.speed},{self.zone},{self.tool}\\WObj:={self.wobj};"
        )


@dataclass(frozen=True)
class MoveAbsJ:
    """``MoveAbsJ ToJointPos, Speed, Zone, Tool \\WObj:=WObj;``: a joint move to given angles
    (the configuration is then exactly the planned one)."""

    target: JointTarget
    speed: str
    zone: str
    tool: str
    wobj: str

    def render(self) -> str:
        return (
            f"MoveAbsJ {self.target.render()},{self.speed},{self.zone},{self.tool}"
            f"\\WObj:={self.wobj};"
        )


@dataclass(frozen=True)
class SetDO:
    """``SetDO Signal, Value;``."""

    signal: str
    value: int

    def render(self) -> str:
        return f"SetDO {self.signal},{self.value};"


@dataclass(frozen=True)
class WaitTime:
    """``WaitTime Time;`` in seconds."""

    seconds: float

    def render(self) -> str:
        return f"WaitTime {render_number(self.seconds)};"


@dataclass(frozen=True)
class ConfL:
    """``ConfL \\On;`` / ``ConfL \\Off;``: whether linear moves supervise the configuration."""

    on: bool = False

    def render(self) -> str:
        return "ConfL \\On;" if self.on else "ConfL \\Off;"


@dataclass(frozen=True)
class Load:
    """``Load \\Dynamic, "path";``: load a part module at run time."""

    path: str

    def render(self) -> str:
        return f'Load \\Dynamic,"{self.path}";'


@dataclass(frozen=True)
class UnLoad:
    """``UnLoad "path";``."""

    path: str

    def render(self) -> str:
        return f'UnLoad "{self.path}";'


@dataclass(frozen=True)
class LateCall:
    """A late-bound procedure call ``%"name"%;`` (the routine is in a dynamically loaded part)."""

    routine: str

    def render(self) -> str:
        return f'%"{self.routine}"%;'


@dataclass(frozen=True)
class Comment:
    """``! text`` (one line)."""

    text: str

    def render(self) -> str:
        return f"! {self.text}" if self.text else "!"


Instruction = MoveL | MoveAbsJ | SetDO | WaitTime | ConfL | Load | UnLoad | LateCall | Comment


def robtarget_from_pose(
    position_mm: Sequence[float], quat_wxyz: Sequence[float], robconf: ConfData | None = None
) -> RobTarget:
    """A robtarget from a position (3,) in mm and a quaternion (4,) [w, x, y, z]."""
    x, y, z = (float(v) for v in position_mm)
    w, qx, qy, qz = (float(v) for v in quat_wxyz)
    return RobTarget(Pos(x, y, z), Orient(w, qx, qy, qz), robconf or ConfData())
