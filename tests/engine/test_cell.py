"""Cell profile files: the documented example is the default cell; bad files name the field."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from aligner_engine.cell import CellProfile, load_cell_profile, parse_cell_profile
from aligner_engine.errors import AlignerInputError

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "cells" / "default.toml"


def example_text() -> str:
    return EXAMPLE.read_text()


def replace_line(text: str, key: str, new_value: str, table: str = "") -> str:
    """Replace ``key = ...`` (first occurrence after ``[table]``) by ``key = new_value``."""
    start = text.index(f"[{table}]") if table else 0
    pattern = re.compile(rf"^{re.escape(key)} = .*$", re.M)
    m = pattern.search(text, start)
    assert m is not None, key
    return text[: m.start()] + f"{key} = {new_value}" + text[m.end() :]


def drop_line(text: str, key: str, table: str = "") -> str:
    start = text.index(f"[{table}]") if table else 0
    m = re.compile(rf"^{re.escape(key)} = .*\n", re.M).search(text, start)
    assert m is not None, key
    return text[: m.start()] + text[m.end() :]


def test_example_file_is_the_default_cell_of_the_paper() -> None:
    cell = load_cell_profile(EXAMPLE)
    assert cell == CellProfile()
    assert cell.mounting == "workpiece_on_robot"
    assert cell.process.spindle_rpm == 35000
    assert cell.process.feed_mm_s == pytest.approx(1320 / 60)
    assert cell.cutter.cut_depth_mm == 2.0
    assert "flat-bottom" in cell.cutter.kind


def test_pose_matrix_is_the_quaternion_rotation() -> None:
    T = CellProfile().tool.frame.matrix()  # 180° about y
    assert np.allclose(T[:3, :3], np.diag([-1.0, 1.0, -1.0]), atol=1e-12)
    assert np.allclose(T[:3, 3], [750.0, 0.0, 1000.0])


@pytest.mark.parametrize(
    ("key", "table", "field"),
    [
        ("diameter_mm", "cutter", "cell.cutter.diameter_mm"),
        ("feed_mm_s", "process", "cell.process.feed_mm_s"),
        ("mounting", "", "cell.mounting"),
        ("quat_wxyz", "tool.frame", "cell.tool.frame.quat_wxyz"),
        ("task", "controller", "cell.controller.task"),
        ("model", "robot", "cell.robot.model"),
        ("xyz_mm", "robot.base_frame", "cell.robot.base_frame.xyz_mm"),
        ("min_target_interval_s", "controller", "cell.controller.min_target_interval_s"),
    ],
)
def test_missing_field_is_named(key: str, table: str, field: str) -> None:
    with pytest.raises(AlignerInputError, match=rf"^{re.escape(field)}: missing$"):
        parse_cell_profile(drop_line(example_text(), key, table))


@pytest.mark.parametrize(
    ("key", "table", "value", "message"),
    [
        ("diameter_mm", "cutter", "0.0", "cell.cutter.diameter_mm: must be > 0"),
        ("diameter_mm", "cutter", '"thin"', "cell.cutter.diameter_mm: must be a number"),
        ("holder_diameter_mm", "cutter", "1.0", "cell.cutter.holder_diameter_mm: must be ≥"),
        ("cut_depth_mm", "cutter", "7.0", "cell.cutter.cut_depth_mm: must be < flute_length"),
        ("feed_mm_s", "process", "-22.0", "cell.process.feed_mm_s: must be > 0"),
        ("spin_up_s", "process", "-1.0", "cell.process.spin_up_s: must be ≥ 0"),
        ("spindle_signal", "process", '"do spindle"', "cell.process.spindle_signal"),
        ("mounting", "", '"on_the_table"', "cell.mounting: must be one of"),
        ("quat_wxyz", "tool.frame", "[1.0, 1.0, 0.0, 0.0]", "cell.tool.frame.quat_wxyz: must be"),
        ("xyz_mm", "tool.frame", "[1.0, 2.0]", "cell.tool.frame.xyz_mm: must be a list of 3"),
        ("name", "tool", '"1tool"', "cell.tool.name: must be a RAPID identifier"),
        ("max_lines_per_module", "controller", "5000.5", "must be an integer"),
        ("sheet_thickness_mm", "", "0", "cell.sheet_thickness_mm: must be > 0"),
        ("model", "robot", '"IRB9999"', "cell.robot.model: must be one of IRB1200-5/0.9"),
        ("model", "robot", "1600", "cell.robot.model: must be a string"),
        ("quat_wxyz", "robot.base_frame", "[0.0, 0.0, 0.0, 0.0]", "cell.robot.base_frame.quat"),
        ("xyz_mm", "robot.base_frame", "[0.0, 0.0]", "cell.robot.base_frame.xyz_mm: must be"),
        ("limit_margin_deg", "robot", "-1.0", "cell.robot.limit_margin_deg: must be 0..45°"),
        ("singularity_margin_deg", "robot", "90.0", "cell.robot.singularity_margin_deg: must"),
        ("min_target_interval_s", "controller", "2.0", "cell.controller.min_target_interval_s"),
        ("chord_tolerance_mm", "process", "0.0", "cell.process.chord_tolerance_mm: must be"),
    ],
)
def test_invalid_field_is_named(key: str, table: str, value: str, message: str) -> None:
    with pytest.raises(AlignerInputError, match=re.escape(message)):
        parse_cell_profile(replace_line(example_text(), key, value, table))


def test_unknown_field_is_rejected() -> None:
    text = example_text().replace("[cutter]\n", "[cutter]\ndiameter_inch = 0.06\n")
    with pytest.raises(AlignerInputError, match=r"^cell\.cutter\.diameter_inch: unknown field"):
        parse_cell_profile(text)


def test_not_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(AlignerInputError, match="not valid TOML"):
        parse_cell_profile("name = [", source="bad.toml")
    with pytest.raises(AlignerInputError, match="cell profile file not found"):
        load_cell_profile(tmp_path / "nope.toml")


@pytest.mark.parametrize(
    "nested",
    ["a = " + "[" * 5000 + "]" * 5000, "a = " + "{b = " * 5000 + "1" + "}" * 5000],
    ids=["arrays", "inline-tables"],
)
def test_toml_nested_too_deeply_is_an_input_error(nested: str) -> None:
    with pytest.raises(AlignerInputError, match=r"^upload\.toml: .*nested too deeply"):
        parse_cell_profile(nested, source="upload.toml")


def test_tool_on_robot_profile_loads() -> None:
    cell = parse_cell_profile(replace_line(example_text(), "mounting", '"tool_on_robot"'))
    assert cell.mounting == "tool_on_robot"


def test_a_cell_that_names_no_robot_is_refused() -> None:
    # Every program is solved for the cell's arm: a profile without one cannot be used.
    text = example_text()
    start = text.index("[robot]")
    end = text.index("[tool]")
    with pytest.raises(AlignerInputError, match=r"^cell\.robot: missing$"):
        parse_cell_profile(text[:start] + text[end:])
