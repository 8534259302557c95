"""The arms a cell may name: OPW kinematic parameters, joint limits and maximum joint speeds.

Every number comes from ROS-Industrial's ABB support packages (the ``abb`` and
``abb_experimental`` repositories): the ``opw_parameters_*.yaml`` files where they exist,
otherwise the joint origins of the arm's URDF macro (the OPW lengths are those origins:
c1 = J2 height, a1 = J2 forward offset, c2 = lower arm, a2 = -(J4 height above J3),
c3 = J3 to wrist centre, c4 = wrist centre to flange). Limits and speeds are the URDF
``<limit lower upper velocity>`` values (radians there, degrees here). Each model's
``sources`` names the files; docs/robot_kinematics.md tabulates them.

Lengths in mm, angles in degrees, speeds in degrees per second. ``offsets`` are the OPW joint
offsets (J3 -90° for every ABB arm here: the OPW zero has the forearm up, ABB's has it level).
"""

from __future__ import annotations

from dataclasses import dataclass

JOINT_NAMES: tuple[str, ...] = ("J1", "J2", "J3", "J4", "J5", "J6")


@dataclass(frozen=True)
class OpwParameters:
    """Brandstötter, Angerer, Hofbaur (2014) ortho-parallel basis + spherical wrist, in mm."""

    a1: float
    a2: float
    b: float
    c1: float
    c2: float
    c3: float
    c4: float
    offsets_deg: tuple[float, float, float, float, float, float] = (0.0, 0.0, -90.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class RobotModel:
    """One arm: kinematics, joint limits (lower, upper) in degrees and speeds in °/s.

    J4 and J6 are multi-turn axes where the limits say so (e.g. ±400° on J6): a joint value
    and the same value ± 360° are different positions of the arm, both may be inside the range.
    """

    name: str
    opw: OpwParameters
    lower_deg: tuple[float, float, float, float, float, float]
    upper_deg: tuple[float, float, float, float, float, float]
    max_speed_deg_s: tuple[float, float, float, float, float, float]
    sources: tuple[str, ...]


_ROS_ABB = "github.com/ros-industrial/abb"
_ROS_ABB_EXP = "github.com/ros-industrial/abb_experimental"

IRB1200_5_09 = RobotModel(
    name="IRB1200-5/0.9",
    # No opw_parameters file for this arm in the stored packages: the lengths are the joint
    # origins of the URDF macro (J1 z 0.3991, J3 z 0.448, J4 z 0.042, J5 x 0.451, J6 x 0.082).
    opw=OpwParameters(a1=0.0, a2=-42.0, b=0.0, c1=399.1, c2=448.0, c3=451.0, c4=82.0),
    # URDF limits ±2.967, -1.745..2.269, -3.491..1.222, ±4.712, ±2.269, ±6.283 rad.
    lower_deg=(-170.0, -100.0, -200.0, -270.0, -130.0, -360.0),
    upper_deg=(170.0, 130.0, 70.0, 270.0, 130.0, 360.0),
    # URDF velocities 5.027, 4.189, 5.236, 6.981, 7.069, 10.472 rad/s.
    max_speed_deg_s=(288.0, 240.0, 300.0, 400.0, 405.0, 600.0),
    sources=(
        f"{_ROS_ABB_EXP}: abb_irb1200_support/urdf/irb1200_5_90_macro.xacro "
        "(joint origins -> OPW lengths; limits; velocities)",
    ),
)

IRB1300_10_115 = RobotModel(
    name="IRB1300-10/1.15",
    opw=OpwParameters(a1=150.0, a2=-40.0, b=0.0, c1=544.0, c2=575.0, c3=425.0, c4=90.0),
    lower_deg=(-180.0, -95.0, -210.0, -230.0, -130.0, -400.0),
    upper_deg=(180.0, 155.0, 65.0, 230.0, 130.0, 400.0),
    max_speed_deg_s=(280.0, 228.0, 336.0, 500.0, 415.0, 720.0),
    sources=(
        f"{_ROS_ABB_EXP}: abb_irb1300_support/config/opw_parameters_irb1300_10_115.yaml (OPW)",
        f"{_ROS_ABB_EXP}: abb_irb1300_support/urdf/irb1300_10_115_macro.xacro "
        "(limits, velocities, in degrees there)",
    ),
)

IRB1600_6_12 = RobotModel(
    name="IRB1600-6/1.2",
    opw=OpwParameters(a1=150.0, a2=0.0, b=0.0, c1=486.5, c2=475.0, c3=600.0, c4=65.0),
    # URDF limits ±3.1416, -1.0995..1.9198, -4.1015..0.9599, ±3.4906, ±2.0071, ±6.9813 rad.
    lower_deg=(-180.0, -63.0, -235.0, -200.0, -115.0, -400.0),
    upper_deg=(180.0, 110.0, 55.0, 200.0, 115.0, 400.0),
    # URDF velocities 2.618, 2.7925, 2.967, 5.585, 6.9813, 7.854 rad/s (also the moveit
    # config's joint_limits.yaml).
    max_speed_deg_s=(150.0, 160.0, 170.0, 320.0, 400.0, 450.0),
    sources=(
        f"{_ROS_ABB}: abb_irb1600_support/config/opw_parameters_irb1600_6_120.yaml (OPW)",
        f"{_ROS_ABB}: abb_irb1600_support/urdf/irb1600_6_12_macro.xacro (limits, velocities)",
        f"{_ROS_ABB}: moveit/abb_irb1600_6_12_moveit_config/config/joint_limits.yaml (velocities)",
    ),
)

IRB2600_12_185 = RobotModel(
    name="IRB2600-12/1.85",
    # No opw_parameters file for this arm in the stored packages: the lengths are the joint
    # origins of the URDF macro (J1 z 0.445, J2 x 0.15, J3 z 0.900, J4 z 0.115, J5 x 0.795,
    # J6 x 0.085).
    opw=OpwParameters(a1=150.0, a2=-115.0, b=0.0, c1=445.0, c2=900.0, c3=795.0, c4=85.0),
    lower_deg=(-180.0, -95.0, -180.0, -400.0, -120.0, -400.0),
    upper_deg=(180.0, 155.0, 75.0, 400.0, 120.0, 400.0),
    max_speed_deg_s=(175.0, 175.0, 175.0, 360.0, 360.0, 500.0),
    sources=(
        f"{_ROS_ABB}: abb_irb2600_support/urdf/irb2600_12_185_macro.xacro "
        "(joint origins -> OPW lengths; limits, velocities in degrees there)",
    ),
)

CATALOGUE: dict[str, RobotModel] = {
    m.name: m for m in (IRB1200_5_09, IRB1300_10_115, IRB1600_6_12, IRB2600_12_185)
}
DEFAULT_MODEL = IRB1600_6_12.name


def robot_model(name: str) -> RobotModel:
    """The catalogue entry for ``name`` (e.g. ``"IRB1600-6/1.2"``); KeyError if unknown."""
    return CATALOGUE[name]
