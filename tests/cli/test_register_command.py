"""`aligner register`: outputs, JSON, exit codes by status, config files, fast --help.

Bad model and curve files are covered in tests/cli/test_input_errors.py.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from aligner_cli.main import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_NEEDS_REVIEW, EXIT_OK, main
from aligner_engine.cases import CaseSpec, DentalCase, load_scan, make_case
from aligner_engine.io import read_curve, write_curve_csv, write_mesh_ply, write_point_cloud_ply
from aligner_engine.registration import RegistrationResult
from aligner_engine.se3 import pose_error
from tests.cli.imports import exit_code_and_imported
from tests.conftest import REPO_ROOT, scan_paths


@pytest.fixture(scope="module")
def files(dental_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """A clean and a damaged case of one real scan, written as the MES would send them."""
    mesh, labels = load_scan(scan_paths()[2])
    folder = tmp_path_factory.mktemp("register")
    clean = make_case(mesh, labels, CaseSpec(seed=21, n_model_points=150_000))
    damaged = make_case(
        mesh,
        labels,
        CaseSpec(seed=22, noise_sigma_mm=0.03, missing_fraction=0.1, outlier_fraction=0.02),
    )
    write_point_cloud_ply(folder / "cloud.ply", clean.model_cloud.points, clean.model_cloud.normals)
    assert mesh.triangles is not None
    write_mesh_ply(folder / "mesh.ply", mesh.points, mesh.triangles, mesh.normals)
    write_curve_csv(folder / "curve.csv", clean.curve)
    write_curve_csv(folder / "damaged.csv", damaged.curve)
    a = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    # A curve of no dental shape: an ellipse with a wobble, 200 mm from the model's frame.
    write_curve_csv(
        folder / "unrelated.csv", np.c_[35 * np.cos(a), 15 * np.sin(a), 6 * np.sin(5 * a)] + 200
    )
    return {"dir": folder, "clean": clean}


def _p(files: dict[str, object], name: str) -> str:
    folder = files["dir"]
    assert isinstance(folder, Path)
    return str(folder / name)


def _run(files: dict[str, object], model: str, curve: str, *options: str) -> int:
    return main(["register", _p(files, model), _p(files, curve), *options])


def test_json_output_and_files(
    files: dict[str, object], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    rc = main(
        ["register", _p(files, "cloud.ply"), _p(files, "curve.csv"), "--json", "--out", str(out)]
    )
    assert rc == EXIT_OK
    d = json.loads(capsys.readouterr().out)
    assert d["status"] == "ok" and d["reasons"] == [] and d["method"] == "robust"
    assert {"mean_mm", "max_mm", "p95_mm", "inlier_fraction"} <= set(d["scores"])
    assert {"load", "register", "total"} <= set(d["timings_s"])
    assert d["timings_s"]["total"] >= d["timings_s"]["register"]
    case = files["clean"]
    assert isinstance(case, DentalCase)
    T = np.array(d["T_model_curve"])
    assert pose_error(T, case.T_model_curve_true, case.curve).max_point_error_mm < 0.01
    saved = json.loads((out / "result.json").read_text())
    assert saved["T_model_curve"] == d["T_model_curve"]
    RegistrationResult.from_dict(saved)  # the worker can reload what the CLI wrote
    registered = read_curve(out / "registered_curve.csv")
    np.testing.assert_allclose(registered, np.array(saved["registered_curve"]), atol=1e-6)


def test_mesh_model_and_human_summary(
    files: dict[str, object], capsys: pytest.CaptureFixture[str]
) -> None:
    assert _run(files, "mesh.ply", "curve.csv") == EXIT_OK
    text = capsys.readouterr().out
    assert text.startswith("status: ok\n") and "surface distance mm" in text


def test_damaged_curve_exits_3(
    files: dict[str, object], capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["register", _p(files, "cloud.ply"), _p(files, "damaged.csv"), "--json"])
    assert rc == EXIT_NEEDS_REVIEW
    d = json.loads(capsys.readouterr().out)
    assert d["status"] == "needs_review" and "partial_curve" in d["reasons"]


def test_run_as_a_process_it_writes_all_its_output_and_exits_with_the_status(
    files: dict[str, object],
) -> None:
    """The console script leaves without the interpreter's teardown: what the command wrote
    to a pipe must all arrive (the summary is smaller than the stream's buffer, the JSON far
    larger), and the exit code is the status."""
    # Buffered, as a factory's pipe to a program is (this environment may set it unbuffered).
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    summaries = []
    for options in ((), ("--json",)):
        argv = ["register", _p(files, "cloud.ply"), _p(files, "damaged.csv"), *options]
        summaries.append(
            subprocess.run(
                [sys.executable, "-m", "aligner_cli", *argv],
                cwd=REPO_ROOT,
                env=env,
                capture_output=True,
                text=True,
                timeout=120,
            )
        )
    for proc in summaries:
        assert proc.returncode == EXIT_NEEDS_REVIEW, proc.stderr
    text, as_json = (proc.stdout for proc in summaries)
    assert text.startswith("status: needs_review (") and "surface distance mm" in text
    assert len(as_json) > 16_384 and json.loads(as_json)["status"] == "needs_review"


def test_a_curve_that_fits_nowhere_exits_4(
    files: dict[str, object], capsys: pytest.CaptureFixture[str]
) -> None:
    rc = _run(files, "cloud.ply", "unrelated.csv", "--json")
    assert rc == EXIT_FAILED
    assert json.loads(capsys.readouterr().out)["status"] == "failed"


def test_config_file_json_and_toml_and_method(
    files: dict[str, object], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A short z-layer search keeps the paper run quick; the plumbing is what is tested here.
    toml = tmp_path / "paper.toml"
    toml.write_text("[paper]\nz_range_mm = 1.0\nz_step_mm = 0.5\n")
    rc = _run(files, "mesh.ply", "curve.csv", "--config", str(toml), "--method", "paper", "--json")
    d = json.loads(capsys.readouterr().out)
    assert rc == EXIT_BY_STATUS[d["status"]]
    assert d["method"] == "paper" and len(d["layers"]) == 5
    assert d["config"]["paper"]["z_step_mm"] == 0.5
    js = tmp_path / "c.json"
    js.write_text(json.dumps({"search": {"n_starts": 4}}))
    rc = main(
        ["register", _p(files, "cloud.ply"), _p(files, "curve.csv"), "--config", str(js), "--json"]
    )
    assert rc == EXIT_OK
    assert json.loads(capsys.readouterr().out)["config"]["search"]["n_starts"] == 4


EXIT_BY_STATUS = {"ok": EXIT_OK, "needs_review": EXIT_NEEDS_REVIEW, "failed": EXIT_FAILED}


@pytest.mark.parametrize(
    ("name", "text", "words"),
    [
        ("bad.json", '{"search": {"nope": 1}}', "config.search.nope: unknown field"),
        ("bad2.json", '{"search": ', "invalid JSON"),
        ("bad.toml", "[paper\n", "invalid TOML"),
        ("list.json", "[1, 2]", "must be a table of fields"),
        ("zero.json", '{"paper": {"z_step_mm": 0}}', "must be a positive number"),
    ],
)
def test_bad_config_files_exit_2_with_one_line(
    files: dict[str, object],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    name: str,
    text: str,
    words: str,
) -> None:
    path = tmp_path / name
    path.write_text(text)
    out = tmp_path / "out"
    rc = _run(files, "cloud.ply", "curve.csv", "--config", str(path), "--out", str(out))
    assert rc == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"aligner: error: {name}: ") and words in err[0]
    assert not out.exists()


def test_a_curve_over_the_point_limit_exits_2_naming_count_and_limit(
    files: dict[str, object], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    clean = files["clean"]
    assert isinstance(clean, DentalCase)
    dense = np.repeat(clean.curve, -(-50_001 // len(clean.curve)), axis=0)[:50_001]
    write_curve_csv(tmp_path / "dense.csv", dense)
    rc = main(["register", _p(files, "cloud.ply"), str(tmp_path / "dense.csv")])
    assert rc == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["aligner: error: dense.csv: 50001 curve points, over the limit of 50000"]


def test_missing_config_file(files: dict[str, object], capsys: pytest.CaptureFixture[str]) -> None:
    rc = _run(files, "cloud.ply", "curve.csv", "--config", "no.toml")
    assert rc == EXIT_BAD_INPUT
    assert "no.toml: config file not found" in capsys.readouterr().err


def test_the_command_module_imports_no_heavy_modules() -> None:
    heavy = "('numpy', 'scipy', 'open3d', 'aligner_engine')"
    code = (
        "import sys, aligner_cli.register_command; "
        f"print(sorted(x for x in {heavy} if x in sys.modules))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


@pytest.mark.parametrize(("model", "also_unused"), [("mesh.ply", ()), ("cloud.ply", ("scipy",))])
def test_a_registration_imports_nothing_it_does_not_use(
    files: dict[str, object], model: str, also_unused: tuple[str, ...]
) -> None:
    # Open3D's import alone (with its visualisation, plotly and dash) cost more than a whole
    # registration; matplotlib, trimesh and scipy.ndimage have no part in one either, nor
    # scipy.spatial (the KD-tree is pykdtree's). A mesh needs libigl, which imports
    # scipy.sparse; a cloud needs no scipy at all.
    unused = ("open3d", "matplotlib", "trimesh", "scipy.ndimage", "scipy.spatial", "plotly")
    unused += ("dash", *also_unused)
    argv = ["register", _p(files, model), _p(files, "curve.csv")]
    assert exit_code_and_imported(argv, unused) == (EXIT_OK, [])
