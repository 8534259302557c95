"""Bad input on the command line: one line on stderr naming the file and the problem, exit 2,
no traceback, nothing written."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import trimesh

from aligner_cli.main import EXIT_BAD_INPUT, main
from aligner_engine.io import write_curve_csv, write_mesh_ply, write_point_cloud_ply
from tests.conftest import REPO_ROOT, scan_paths


def _arch(n: int = 200, scale: float = 1.0) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return scale * np.c_[30 * np.cos(t), 20 * np.sin(t), 2 * np.sin(3 * t)]


def _csv(points: np.ndarray) -> bytes:
    return ("x,y,z\n" + "".join(f"{x},{y},{z}\n" for x, y, z in points)).encode()


def _sphere_stl(radius: float = 20.0) -> bytes:
    return bytes(trimesh.creation.icosphere(subdivisions=4, radius=radius).export(file_type="stl"))


def _nan_curve() -> bytes:
    pts = _arch()
    pts[3, 1] = np.nan
    return _csv(pts)


def _integer_commas(n: int) -> bytes:
    # 38,22,16,19,2,46 with no decimal point anywhere: three decimal-comma values or six
    # integer columns? Never guessed.
    pts = np.round(_arch(n) * 10).astype(int)
    return "".join(",".join(f"{v},{abs(v) % 10}" for v in p) + "\n" for p in pts).encode()


def _mixed_decimal_marks() -> bytes:
    lines = [";".join(f"{v:.3f}".replace(".", ",") for v in p) for p in _arch()]
    lines[40] = "30.0;1,5;2,0"
    return ("\n".join(lines) + "\n").encode()


def _truncated_ply_model(tmp: Path) -> bytes:
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=20.0)
    write_mesh_ply(tmp / "_full.ply", mesh.vertices, mesh.faces)
    data = (tmp / "_full.ply").read_bytes()
    return data[:-100]


def _small_cloud(tmp: Path) -> bytes:
    write_point_cloud_ply(tmp / "_small.ply", np.random.default_rng(0).uniform(-20, 20, (999, 3)))
    return (tmp / "_small.ply").read_bytes()


# (file name, content maker, words the message must contain)
BAD_MODELS: list[tuple[str, Callable[[Path], bytes], str]] = [
    ("empty.stl", lambda t: b"", "empty model file"),
    ("model.step", lambda t: b"solid x", "unknown model file extension"),
    ("cut.stl", lambda t: _sphere_stl()[:-7], "truncated"),
    ("cut.ply", _truncated_ply_model, "truncated"),
    ("few.ply", _small_cloud, "only 999 points"),
    ("metres.stl", lambda t: _sphere_stl(0.02), "units look wrong"),
    ("same.xyz", lambda t: b"1 2 3\n" * 1500, "identical"),
    ("commas.xyz", lambda t: _integer_commas(2000), "decimal commas (3 values) or 6 integer"),
    ("broken.3mf", lambda t: b"PK\x03\x04 not a zip", "cannot parse the 3MF file"),
]

BAD_CURVES: list[tuple[str, Callable[[Path], bytes], str]] = [
    ("empty.csv", lambda t: b"", "empty curve file"),
    ("curve.dxf", lambda t: b"0\nSECTION", "unknown curve file extension"),
    ("nan.csv", lambda t: _nan_curve(), "NaN or infinite"),
    ("few.csv", lambda t: _csv(_arch(19)), "only 19 points"),
    ("same.csv", lambda t: _csv(np.tile([1.0, 2.0, 3.0], (40, 1))), "identical"),
    ("line.csv", lambda t: _csv(np.c_[np.arange(50.0), np.zeros(50), np.zeros(50)]), "collinear"),
    (
        "circle.csv",
        lambda t: _csv(_arch(300) * [1.0, 1.5, 0.1]),
        "nearly equal variance (ratio 1.00), the in-plane orientation is undefined",
    ),
    ("microns.csv", lambda t: _csv(_arch(scale=1000.0)), "units look wrong"),
    ("words.csv", lambda t: b"x,y,z\n1,2,3\n4,five,6\n", "cannot read 'five'"),
    ("bad.json", lambda t: b'{"points": [[1, 2', "invalid JSON"),
    ("commas.csv", lambda t: _integer_commas(200), "decimal commas (3 values) or 6 integer"),
    ("mixed.csv", lambda t: _mixed_decimal_marks(), "does not use decimal commas"),
    ("count.pts", lambda t: b"250\n" + _csv(_arch())[6:].replace(b",", b" "), "declares 250"),
    ("mesh.obj", lambda t: b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "a mesh, not a trim line"),
    (
        "dirs.json",
        lambda t: json.dumps({"points": _arch().tolist(), "directions": [[0, 0, 1]]}).encode(),
        '"directions" has shape (1, 3)',
    ),
]


def _assert_one_line_error(err: str, name: str, words: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert lines[0].startswith(f"aligner: error: {name}: "), lines[0]
    assert words in lines[0], lines[0]


# ---------------------------------------------------------------------------------------------
# aligner cases make


def test_cases_make_on_a_missing_scan(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["cases", "make", str(tmp_path / "nope.ply"), "--out", str(tmp_path / "out")])
    assert rc == EXIT_BAD_INPUT
    _assert_one_line_error(capsys.readouterr().err, "nope.ply", "not found")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("name", "make", "words"), BAD_MODELS, ids=[b[0] for b in BAD_MODELS])
def test_cases_make_on_bad_scan_files(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    name: str,
    make: Callable[[Path], bytes],
    words: str,
) -> None:
    path = tmp_path / name
    path.write_bytes(make(tmp_path))
    rc = main(["cases", "make", str(path), "--out", str(tmp_path / "out")])
    assert rc == EXIT_BAD_INPUT
    _assert_one_line_error(capsys.readouterr().err, name, words)
    assert not (tmp_path / "out").exists()


def test_cases_make_without_labels_or_on_a_cloud(
    tmp_path: Path, dental_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scan = scan_paths()[0]
    (tmp_path / "scan.ply").write_bytes(scan.read_bytes())
    assert main(["cases", "make", str(tmp_path / "scan.ply"), "--out", str(tmp_path / "o")]) == 2
    _assert_one_line_error(capsys.readouterr().err, "scan_labels.json", "labels file not found")
    (tmp_path / "scan_labels.json").write_text(json.dumps({"face_labels": [0]}))
    assert main(["cases", "make", str(tmp_path / "scan.ply"), "--out", str(tmp_path / "o")]) == 2
    _assert_one_line_error(capsys.readouterr().err, "scan_labels.json", "not a labels file")
    write_point_cloud_ply(
        tmp_path / "cloud.ply", np.random.default_rng(0).normal(size=(2000, 3)) * 20
    )
    assert main(["cases", "make", str(tmp_path / "cloud.ply"), "--out", str(tmp_path / "o")]) == 2
    _assert_one_line_error(capsys.readouterr().err, "cloud.ply", "must be a mesh")
    assert not (tmp_path / "o").exists()


def test_cases_make_refuses_bad_damage_options(
    tmp_path: Path, dental_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scan = scan_paths()[0]
    rc = main(["cases", "make", str(scan), "--out", str(tmp_path / "o"), "--missing", "0.9"])
    assert rc == EXIT_BAD_INPUT
    _assert_one_line_error(capsys.readouterr().err, "CaseSpec.missing_fraction", "within 0..0.5")


def test_console_script_prints_no_traceback(tmp_path: Path) -> None:
    """The real process: one line on stderr, exit 2."""
    proc = subprocess.run(
        [sys.executable, "-m", "aligner_cli", "cases", "make", "missing.stl", "--out", "x"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        env={"PYTHONPATH": str(REPO_ROOT), "PATH": "/usr/bin:/bin"},
    )
    assert proc.returncode == EXIT_BAD_INPUT
    _assert_one_line_error(proc.stderr, "missing.stl", "not found")


# ---------------------------------------------------------------------------------------------
# aligner register


@pytest.fixture
def good_curve(tmp_path: Path) -> Path:
    path = tmp_path / "good_curve.csv"
    write_curve_csv(path, _arch())
    return path


@pytest.fixture
def good_model(tmp_path: Path) -> Path:
    path = tmp_path / "good_model.stl"
    path.write_bytes(_sphere_stl())
    return path


@pytest.mark.parametrize(("name", "make", "words"), BAD_MODELS, ids=[b[0] for b in BAD_MODELS])
def test_register_on_bad_models(
    tmp_path: Path,
    good_curve: Path,
    capsys: pytest.CaptureFixture[str],
    name: str,
    make: Callable[[Path], bytes],
    words: str,
) -> None:
    path = tmp_path / name
    path.write_bytes(make(tmp_path))
    out = tmp_path / "out"
    rc = main(["register", str(path), str(good_curve), "--out", str(out)])
    assert rc == EXIT_BAD_INPUT
    _assert_one_line_error(capsys.readouterr().err, name, words)
    assert not (out / "result.json").exists()


@pytest.mark.parametrize(("name", "make", "words"), BAD_CURVES, ids=[b[0] for b in BAD_CURVES])
def test_register_on_bad_curves(
    tmp_path: Path,
    good_model: Path,
    capsys: pytest.CaptureFixture[str],
    name: str,
    make: Callable[[Path], bytes],
    words: str,
) -> None:
    path = tmp_path / name
    path.write_bytes(make(tmp_path))
    out = tmp_path / "out"
    rc = main(["register", str(good_model), str(path), "--out", str(out)])
    assert rc == EXIT_BAD_INPUT
    _assert_one_line_error(capsys.readouterr().err, name, words)
    assert not (out / "result.json").exists()
