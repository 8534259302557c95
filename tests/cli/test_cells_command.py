"""`aligner cells check CELL SCAN.ply...` on the 8 real scans: the example cells reach every
arch with margins; a cell that cannot, or only inside its margins, says so by exit code."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from aligner_cli.main import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_NEEDS_REVIEW, EXIT_OK, main
from tests.conftest import scan_paths

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "cells"


def check(cell: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, str, str]:
    code = main(["cells", "check", str(cell), *map(str, scan_paths()), *extra])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize(
    "name",
    ["default", "irb1200", "irb1300", "irb2600", "irb1600_tool_on_robot"],
)
def test_example_cells_reach_every_reference_arch_with_margins(
    dental_dir: Path, name: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, _ = check(EXAMPLES / f"{name}.toml", capsys, "--json")
    report = json.loads(out)
    assert code == EXIT_OK, report
    assert report["status"] == "ok" and report["feasible"] and report["within_margins"]
    assert len(report["arches"]) == 8
    assert min(report["min_margin_deg"].values()) >= 5.0
    assert report["min_abs_j5_deg"] >= 10.0


def test_text_report_names_every_arch(dental_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = check(EXAMPLES / "default.toml", capsys)
    assert code == EXIT_OK
    assert out.splitlines()[0] == "cell default: IRB1600-6/1.2, 8 reference arches"
    assert all(p.stem in out for p in scan_paths())
    assert "smallest margin per axis: J1 " in out and out.strip().endswith("status: ok")


def test_unreachable_and_margin_only_cells(
    dental_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = (EXAMPLES / "default.toml").read_text()
    far = tmp_path / "far.toml"
    far.write_text(text.replace("xyz_mm = [750.0, 0.0, 1000.0]", "xyz_mm = [2750.0, 0.0, 1000.0]"))
    code, out, _ = check(far, capsys)
    assert code == EXIT_FAILED
    assert "FAILS — target 0: out of the IRB1600-6/1.2's reach" in out
    strict = tmp_path / "strict.toml"
    strict.write_text(text.replace("limit_margin_deg = 5.0", "limit_margin_deg = 40.0"))
    code, out, _ = check(strict, capsys)
    assert code == EXIT_NEEDS_REVIEW
    assert "inside margins only" in out and out.strip().endswith("status: needs_review")


def test_bad_cell_is_bad_input(
    dental_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text((EXAMPLES / "default.toml").read_text().replace('"IRB1600-6/1.2"', '"IRB1"'))
    code, _, err = check(bad, capsys)
    assert code == EXIT_BAD_INPUT
    assert "cell.robot.model: must be one of" in err
