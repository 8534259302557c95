"""RAPID values render deterministically; identifiers are sanitised."""

from __future__ import annotations

import pytest

from aligner_engine.rapid.names import is_identifier, sanitize_identifier
from aligner_engine.rapid.types import (
    ConfL,
    LoadData,
    Orient,
    Pos,
    Pose,
    RobTarget,
    SpeedData,
    ToolData,
    WObjData,
    ZoneData,
    render_number,
    robtarget_from_pose,
)


def test_numbers() -> None:
    assert render_number(22.0) == "22"
    assert render_number(0.3) == "0.3"
    assert render_number(-0.0001) == "0"
    assert render_number(9e9) == "9E9"
    with pytest.raises(ValueError, match="finite"):
        render_number(float("nan"))


def test_robtarget_three_decimal_mm_normalised_scalar_first_quaternion() -> None:
    target = robtarget_from_pose([1.23456, -0.0001, 100.0], [2.0, 0.0, 0.0, 0.0])
    assert target.render() == (
        "[[1.235,0.000,100.000],[1.000000,0.000000,0.000000,0.000000],[0,0,0,0],"
        "[9E9,9E9,9E9,9E9,9E9,9E9]]"
    )
    with pytest.raises(ValueError, match="zero quaternion"):
        Orient(0, 0, 0, 0).render()


def test_tool_wobj_speed_zone_literals() -> None:
    pose = Pose(Pos(0, 0, 100), Orient(1, 0, 0, 0))
    tool = ToolData(False, pose, LoadData(0.5, Pos(0, 0, 40)))
    assert tool.render() == (
        "[FALSE,[[0.000,0.000,100.000],[1.000000,0.000000,0.000000,0.000000]],"
        "[0.5,[0.000,0.000,40.000],[1.000000,0.000000,0.000000,0.000000],0,0,0]]"
    )
    wobj = WObjData(True, True, "", pose, pose)
    assert wobj.render().startswith('[TRUE,TRUE,"",[[0.000,0.000,100.000]')
    assert SpeedData(22).render() == "[22,500,5000,1000]"
    assert ZoneData.of_size(1).render() == "[FALSE,1,1,1,0.1,1,0.1]"  # = built-in z1
    assert ConfL(False).render() == "ConfL \\Off;"
    assert isinstance(robtarget_from_pose([0, 0, 0], [1, 0, 0, 0]), RobTarget)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("J-42/ä", "J_42"),
        ("42", "J_42"),
        ("  order 7  ", "order_7"),
        ("PROC", "J_PROC"),
        ("", "J"),
        ("__x__", "x"),
    ],
)
def test_sanitize_identifier(text: str, expected: str) -> None:
    assert sanitize_identifier(text) == expected
    assert is_identifier(sanitize_identifier(text))


def test_long_ids_are_cut_with_a_hash_and_stay_distinct() -> None:
    a = sanitize_identifier("ORDER-2026-12-14-CLINIC-ABCDEFGHIJ-0001", 28)
    b = sanitize_identifier("ORDER-2026-12-14-CLINIC-ABCDEFGHIJ-0002", 28)
    assert len(a) <= 28 and len(b) <= 28 and a != b
    assert is_identifier(a, 28) and is_identifier(b, 28)
    assert not is_identifier("x" * 33)
    assert not is_identifier("MODULE")
