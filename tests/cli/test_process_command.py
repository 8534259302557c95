"""`aligner process`: registration, path and post in one run, on a real scan."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from aligner_cli.main import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK, main
from aligner_engine.cases import CaseSpec, load_scan, make_case
from aligner_engine.io import sha256_file, write_curve_csv, write_mesh_ply
from aligner_engine.rapid.checker import check_module
from tests.cli.imports import exit_code_and_imported

EXAMPLE_CELL = Path(__file__).resolve().parents[2] / "examples" / "cells" / "default.toml"
CREATED = "2026-12-14T02:00:00+00:00"


@pytest.fixture(scope="module")
def inputs(dental_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    mesh, labels = load_scan(dental_dir / "iosseg_064_upper.ply")
    case = make_case(mesh, labels, CaseSpec(seed=4, n_model_points=1000, noise_sigma_mm=0.02))
    folder = tmp_path_factory.mktemp("case")
    assert mesh.triangles is not None
    write_mesh_ply(folder / "model.ply", mesh.points, mesh.triangles, mesh.normals)
    write_curve_csv(folder / "curve.csv", case.curve)
    return folder / "model.ply", folder / "curve.csv"


def run(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(scope="module")
def first_run(
    inputs: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory
) -> tuple[int, Path, dict[str, object]]:
    import contextlib
    import io

    out = tmp_path_factory.mktemp("out") / "job"
    model, curve = inputs
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(
            [
                "process",
                str(model),
                str(curve),
                "--cell",
                str(EXAMPLE_CELL),
                "--out",
                str(out),
                "--order-id",
                "ORD-5",
                "--created-at",
                CREATED,
            ]
        )
    return code, out, json.loads(buf.getvalue())


def test_process_writes_program_path_and_pictures(
    first_run: tuple[int, Path, dict[str, object]], inputs: tuple[Path, Path]
) -> None:
    code, out, printed = first_run
    assert code == EXIT_OK
    job_id = "J" + sha256_file(inputs[1])[:12]
    assert printed["job_id"] == job_id
    files = sorted(p.name for p in out.iterdir())
    module = f"TRIM_{job_id}.mod"
    assert files == sorted(
        [
            module,
            "joints.csv",
            "joints.png",
            "path.csv",
            "path.json",
            "registered_curve.csv",
            "registration.png",
            "result.json",
            "tool_frames.png",
            "zlayers.png",
        ]
    )
    assert printed["outputs"] == files
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "ok"
    path = result["path"]
    for key in (
        "length_mm",
        "cycle_time_s",
        "max_deg_per_mm",
        "max_tilt_deg",
        "n_tilted",
        "interference_free",
    ):
        assert key in path, key
    assert path["interference_free"] is True
    assert 10 <= path["cycle_time_s"] <= 20
    checked = check_module((out / module).read_text())
    assert len(checked.moves) == path["n_targets"]
    text = (out / module).read_text()
    assert "ORD-5" in text and CREATED in text and sha256_file(EXAMPLE_CELL) in text
    robot = result["robot"]
    assert robot == path["robot"]
    assert robot["model"] == "IRB1600-6/1.2" and robot["feasible"] is True
    for key in ("min_abs_j5_deg", "j4_travel_deg", "j6_travel_deg", "min_margin_deg"):
        assert key in robot, key
    joints = (out / "joints.csv").read_text().splitlines()
    assert joints[0] == "target,j1,j2,j3,j4,j5,j6" and len(joints) == len(checked.moves) + 1


def test_unreachable_cell_fails_the_path_with_the_target_and_axis(
    inputs: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    far = EXAMPLE_CELL.read_text().replace(
        "[robot.base_frame]\n# The robot base frame in WORLD (z up along axis 1).\n"
        "xyz_mm = [0.0, 0.0, 0.0]",
        "[robot.base_frame]\nxyz_mm = [4000.0, 0.0, 0.0]",
    )
    assert "4000.0" in far
    cell = tmp_path / "far.toml"
    cell.write_text(far)
    model, curve = inputs
    code, _, err = run(
        ["process", str(model), str(curve), "--cell", str(cell), "--out", str(tmp_path / "o")],
        capsys,
    )
    assert code == EXIT_FAILED
    line = err.strip().splitlines()[-1]
    assert line.startswith("aligner: path planning failed: target 0: out of the IRB1600-6/1.2")
    result = json.loads((tmp_path / "o" / "result.json").read_text())
    assert result["robot"]["feasible"] is False
    assert result["job_status"] == "failed"
    assert not list((tmp_path / "o").glob("*.mod"))


def test_same_run_gives_the_same_module(
    first_run: tuple[int, Path, dict[str, object]],
    inputs: tuple[Path, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    _, out1, printed = first_run
    model, curve = inputs
    code, _, _ = run(
        [
            "process",
            str(model),
            str(curve),
            "--cell",
            str(EXAMPLE_CELL),
            "--out",
            str(tmp_path / "again"),
            "--order-id",
            "ORD-5",
            "--created-at",
            CREATED,
        ],
        capsys,
    )
    assert code == EXIT_OK
    name = f"TRIM_{printed['job_id']}.mod"
    assert (tmp_path / "again" / name).read_bytes() == (out1 / name).read_bytes()


def test_bad_cell_file_is_named_and_nothing_written(
    inputs: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "cell.toml"
    bad.write_text(EXAMPLE_CELL.read_text().replace("diameter_mm = 1.5", "diameter_mm = -1.5"))
    out = tmp_path / "out"
    code, stdout, err = run(
        ["process", str(inputs[0]), str(inputs[1]), "--cell", str(bad), "--out", str(out)], capsys
    )
    assert code == EXIT_BAD_INPUT
    assert err.strip() == "aligner: error: cell.cutter.diameter_mm: must be > 0"
    assert stdout == ""
    assert not out.exists()


def test_failed_registration_writes_no_module(
    inputs: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rng = np.random.default_rng(0)
    t = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    junk = np.column_stack([40 * np.cos(t), 25 * np.sin(t), 8 * np.sin(3 * t)])
    write_curve_csv(tmp_path / "junk.csv", junk + rng.normal(0, 3, junk.shape))
    out = tmp_path / "out"
    code, stdout, _ = run(
        [
            "process",
            str(inputs[0]),
            str(tmp_path / "junk.csv"),
            "--out",
            str(out),
            "--job-id",
            "JUNK",
        ],
        capsys,
    )
    assert code == EXIT_FAILED
    assert not list(out.glob("*.mod"))
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "failed"
    assert "no program" in result["path"]["error"]
    assert json.loads(stdout)["status"] == "failed"


def test_missing_model_is_bad_input(
    inputs: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = run(
        ["process", str(tmp_path / "none.ply"), str(inputs[1]), "--out", str(tmp_path / "o")],
        capsys,
    )
    assert code == EXIT_BAD_INPUT
    assert "none.ply" in err
    assert not (tmp_path / "o").exists()


def test_trim_line_open_beyond_the_bridge_limit_fails_the_path_but_keeps_the_registration(
    dental_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # 45 % of the line missing: more than the 25 % that may be bridged (10 % is bridged and
    # held for review: tests/cli/test_process_factory_lines.py)
    mesh, labels = load_scan(dental_dir / "iosseg_064_upper.ply")
    case = make_case(mesh, labels, CaseSpec(seed=4, n_model_points=1000, missing_fraction=0.45))
    assert mesh.triangles is not None
    write_mesh_ply(tmp_path / "model.ply", mesh.points, mesh.triangles, mesh.normals)
    write_curve_csv(tmp_path / "partial.csv", case.curve)
    out = tmp_path / "out"
    code, _, err = run(
        [
            "process",
            str(tmp_path / "model.ply"),
            str(tmp_path / "partial.csv"),
            "--out",
            str(out),
            "--job-id",
            "PARTIAL",
        ],
        capsys,
    )
    assert code == EXIT_FAILED
    assert "open: gap of" in err and len(err.strip().splitlines()) == 1
    assert not list(out.glob("*.mod"))
    result = json.loads((out / "result.json").read_text())
    assert "not a closed trim line" in result["path"]["error"]
    assert (out / "registration.png").exists() and (out / "registered_curve.csv").exists()


def test_process_imports_nothing_it_does_not_use(inputs: tuple[Path, Path], tmp_path: Path) -> None:
    # The pictures are Pillow's, the mesh queries libigl's; the path stage's Gaussians are
    # numpy's (scipy.ndimage costs 55-95 ms to import on top of scipy.spatial).
    unused = ("open3d", "matplotlib", "trimesh", "scipy.ndimage", "plotly", "dash")
    model, curve = inputs
    argv = ["process", str(model), str(curve), "--out", str(tmp_path / "out")]
    assert exit_code_and_imported(argv, unused) == (EXIT_OK, [])
