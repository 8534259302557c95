"""The RAPID checker accepts the subset we write and rejects hand-broken modules."""

from __future__ import annotations

import pytest

from aligner_engine.rapid.checker import RapidSyntaxError, check_module

VALID = """MODULE TRIM_J42
  ! a comment
  PERS tooldata tSpindle:=[FALSE,[[800,0,600],[0,0,1,0]],
    [0.5,[0,0,40],[1,0,0,0],0,0,0]];
  PERS wobjdata wModel:=[TRUE,TRUE,"",[[0,0,60],[1,0,0,0]],[[0,0,0],[1,0,0,0]]];
  LOCAL CONST speeddata vTrim:=[22,500,5000,1000];
  LOCAL CONST zonedata zTrim:=[FALSE,0.3,0.3,0.3,0.03,0.3,0.03];
  PROC main()
    ConfL \\Off;
    MoveL [[1.000,-2.500,3.000],[0.707107,0.000000,0.707107,0.000000],[0,0,0,0],
      [9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,fine,tSpindle\\WObj:=wModel;
    SetDO doSpindleOn,1;
    WaitTime 2;
    MoveL [[1.5,-2.5,3],[1,0,0,0],[0,0,0,0],
      [9E9,9E9,9E9,9E9,9E9,9E9]],vTrim,zTrim,tSpindle\\WObj:=wModel;
    SetDO doSpindleOn,0;
  ENDPROC
ENDMODULE
"""


def test_valid_module_is_read_back() -> None:
    checked = check_module(VALID)
    assert checked.name == "TRIM_J42"
    assert checked.routines == ("main",)
    assert [d.name for d in checked.declarations] == ["tSpindle", "wModel", "vTrim", "zTrim"]
    assert [d.type_name for d in checked.declarations][:2] == ["tooldata", "wobjdata"]
    assert len(checked.moves) == 2
    first = checked.moves[0]
    assert first.position_mm == (1.0, -2.5, 3.0)
    assert first.quat_wxyz == pytest.approx((0.707107, 0.0, 0.707107, 0.0))
    assert (first.speed, first.zone, first.tool, first.wobj) == (
        "vTrim",
        "fine",
        "tSpindle",
        "wModel",
    )
    assert checked.moves[1].line == 14


def test_main_module_with_dynamic_loads_and_late_calls() -> None:
    text = """MODULE TRIM_J42
  PROC main()
    Load \\Dynamic,"HOME:/trim/TRIM_J42_P01.mod";
    %"TRIM_J42_R01"%;
    UnLoad "HOME:/trim/TRIM_J42_P01.mod";
  ENDPROC
ENDMODULE
"""
    checked = check_module(text)
    assert checked.loads == ("HOME:/trim/TRIM_J42_P01.mod",)
    assert checked.late_calls == ("TRIM_J42_R01",)


def broken(old: str, new: str, count: int = 1) -> str:
    assert old in VALID, old
    return VALID.replace(old, new, count)


@pytest.mark.parametrize(
    ("text", "line", "message"),
    [
        (broken("WaitTime 2;", "WaitTime 2"), 13, "missing ';'"),
        (broken("    SetDO doSpindleOn,1;\n", "    SetDO doSpindleOn,1\n"), 12, "missing ';'"),
        (broken("[[1.000,-2.500,3.000],", "[[1.000,-2.500],"), 10, "pos needs 3 components"),
        (broken(",[0,0,0,0],\n", ",[0,0,0],\n"), 10, "confdata needs 4 components"),
        (broken("[0.707107,0.000000,0.707107,0.000000]", "[0.7,0,0.7,0]"), 10, "not normalised"),
        (
            broken("[0.5,[0,0,40],[1,0,0,0],0,0,0]", "[0.5,[0,0,40],[1,0,0,0],0,0]"),
            4,
            "loaddata needs 6 components",
        ),
        (broken('[TRUE,TRUE,"",', '[TRUE,"",'), 5, "wobjdata needs 5 components"),
        (broken("[22,500,5000,1000]", "[22,500,5000]"), 6, "speeddata needs 4 components"),
        (
            broken("[FALSE,0.3,0.3,0.3,0.03,0.3,0.03]", "[0.3,0.3,0.3,0.03,0.3,0.03]"),
            7,
            "zonedata needs 7 components",
        ),
        (
            broken("PERS tooldata tSpindle:=[FALSE,", "PERS tooldata tSpindle:=[0,"),
            3,
            "expected TRUE or FALSE",
        ),
        (broken("MODULE TRIM_J42", "MODULE 42TRIM"), 1, "bad identifier"),
        (
            broken("MODULE TRIM_J42", "MODULE TRIM_J42_ABCDEFGHIJKLMNOPQRSTUVWXYZ"),
            1,
            "longer than 32",
        ),
        (broken("MODULE TRIM_J42", "MODULE _TRIM"), 1, "starts with _"),
        (broken("vTrim:=", "PROC:="), 6, "reserved word"),
        (broken("  ENDPROC\n", ""), 17, "has no ENDPROC"),
        (broken("  ENDPROC\n", "  ENDPROC\n  ENDPROC\n"), 18, "ENDPROC without PROC"),
        (broken("  PROC main()\n", ""), 8, "expected a declaration, PROC or ENDMODULE"),
        (VALID + "MoveL here;\n", 19, "text after ENDMODULE"),
        (VALID.replace("ENDMODULE\n", ""), 18, "missing ENDMODULE"),
        (broken("WaitTime 2;", "WaitTim 2;"), 13, "unknown instruction"),
        (broken(",vTrim,fine,", ",v22x,fine,"), 11, "'v22x' is not declared"),
        (broken("vTrim,zTrim,", "vTrim,vTrim,"), 15, "is a speeddata, expected zonedata"),
        (broken("tSpindle\\WObj:=wModel;", "tSpindle;"), 10, "needs a robot-held \\WObj"),
        (broken("    SetDO doSpindleOn,0;", "    SetDO doSpindleOn,2;"), 16, "expected 0 or 1"),
        (broken("ConfL \\Off;", "ConfL;"), 9, "exactly one of \\On or \\Off"),
        (broken("  ! a comment", "  ! " + "x" * 80), 2, "longer than 80 characters"),
        (broken('[TRUE,TRUE,"",', '[TRUE,TRUE,",'), 5, "string not closed"),
        (broken("PERS wobjdata wModel:", "PERS wobjdata vTrim:"), 6, "declared twice"),
        (broken("WaitTime 2;", "WaitTime 2; @"), 13, "unexpected character"),
        (broken("vTrim,zTrim,tSpindle", "vTrim,zTrim,,tSpindle"), 15, "expected a value"),
        ("", 1, "empty module"),
    ],
)
def test_broken_module_is_rejected(text: str, line: int, message: str) -> None:
    with pytest.raises(RapidSyntaxError) as info:
        check_module(text)
    assert message in info.value.message
    assert info.value.line == line, info.value


def test_limits_are_parameters() -> None:
    with pytest.raises(RapidSyntaxError, match="longer than 60"):
        check_module(VALID, max_line_length=60)
    with pytest.raises(RapidSyntaxError, match="identifier 'TRIM_J42' longer than 6"):
        check_module(VALID, max_identifier_length=6)


def test_module_attributes_are_reserved_words_yet_accepted() -> None:
    text = (
        "MODULE SYS_HELPERS(SYSMODULE, NOVIEW)\n"
        "  PROC helper()\n    WaitTime 1;\n  ENDPROC\nENDMODULE\n"
    )
    assert check_module(text).name == "SYS_HELPERS"
    with pytest.raises(RapidSyntaxError, match="unknown module attribute"):
        check_module(text.replace("NOVIEW", "FAST"))


MOVE_ABS_J = VALID.replace(
    "    ConfL \\Off;\n",
    "    ConfL \\On;\n    MoveAbsJ [[0.5,-8.6,27.1,0,-108.4,-40.2],[9E9,9E9,9E9,9E9,9E9,9E9]],\n"
    "      vTrim,fine,tSpindle\\WObj:=wModel;\n",
)


def test_move_abs_j_is_read_back_and_checked() -> None:
    checked = check_module(MOVE_ABS_J)
    assert checked.joint_moves == ((0.5, -8.6, 27.1, 0.0, -108.4, -40.2),)
    assert len(checked.moves) == 2  # robtarget moves only
    five = MOVE_ABS_J.replace("[[0.5,-8.6,27.1,0,-108.4,-40.2]", "[[0.5,-8.6,27.1,0,-108.4]")
    with pytest.raises(RapidSyntaxError, match="robjoint needs 6 components"):
        check_module(five)
    no_wobj = MOVE_ABS_J.replace(
        "      vTrim,fine,tSpindle\\WObj:=wModel;\n    MoveL",
        "      vTrim,fine,tSpindle;\n    MoveL",
    )
    with pytest.raises(RapidSyntaxError, match="stationary tool tSpindle needs a robot-held"):
        check_module(no_wobj)
