"""`aligner cases make`: writes a usable case whose ground truth is right."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from aligner_cli.main import main
from aligner_engine.io import read_curve, read_model
from aligner_engine.se3 import apply_T
from tests.conftest import scan_paths


def _distance_to_mesh(
    points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray
) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor.from_numpy(vertices.astype(np.float32)),
        o3d.core.Tensor.from_numpy(triangles.astype(np.uint32)),
    )
    q = o3d.core.Tensor.from_numpy(points.astype(np.float32))
    return scene.compute_distance(q).numpy()


def test_make_writes_mesh_curve_and_truth(
    tmp_path: Path, dental_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scan = scan_paths()[0]
    out = tmp_path / "case"
    assert main(["cases", "make", str(scan), "--out", str(out), "--seed", "7"]) == 0
    printed = capsys.readouterr().out.split()
    assert printed[:3] == [str(out / "model.ply"), str(out / "curve.csv"), str(out / "truth.json")]

    model = read_model(out / "model.ply")
    assert model.is_mesh and len(model.points) == 8186
    curve = read_curve(out / "curve.csv")
    truth = json.loads((out / "truth.json").read_text())
    assert truth["scan"] == scan.name and truth["model"] == "mesh"
    assert truth["spec"]["seed"] == 7 and truth["curve_points"] == len(curve)
    assert 300 <= len(curve) <= 900 and all(truth["inlier_mask"])
    T = np.array(truth["T_model_curve_true"])
    assert model.triangles is not None
    # the truth puts the written curve onto the written mesh (6-decimal CSV: about 1e-6 mm)
    on_model = apply_T(T, curve)
    assert _distance_to_mesh(on_model, model.points, model.triangles).max() < 0.01
    assert np.abs(on_model - read_curve(out / "curve_on_model.csv")).max() < 1e-5
    # and the curve is really elsewhere before it
    assert _distance_to_mesh(curve, model.points, model.triangles).mean() > 1.0


def test_make_is_deterministic_and_takes_the_damage_options(
    tmp_path: Path, dental_dir: Path
) -> None:
    scan = scan_paths()[3]
    args = ["cases", "make", str(scan), "--seed", "3", "--noise", "0.03", "--missing", "0.1"]
    args += ["--outliers", "0.02", "--cloud", "--model-points", "150000"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    for name in ("curve.csv", "model.ply", "truth.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    truth = json.loads((tmp_path / "a" / "truth.json").read_text())
    assert truth["model"] == "cloud" and truth["model_points"] == 150_000
    assert truth["spec"]["noise_sigma_mm"] == 0.03 and truth["spec"]["missing_fraction"] == 0.1
    cloud = read_model(tmp_path / "a" / "model.ply")
    assert not cloud.is_mesh and len(cloud.points) == 150_000 and cloud.normals is not None
    curve = read_curve(tmp_path / "a" / "curve.csv")
    assert len(curve) == len(truth["inlier_mask"]) == truth["curve_points"]
    assert truth["inlier_mask"].count(False) == round(0.02 * len(curve))


def test_plot_draws_the_trim_lines_into_a_png(
    tmp_path: Path, dental_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scans = [str(p) for p in scan_paths()[:2]]
    out = tmp_path / "lines.png"
    assert main(["cases", "plot", *scans, "--out", str(out), "--offset", "1.0"]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    rc = main(["cases", "plot", str(tmp_path / "nope.ply"), "--out", str(tmp_path / "x.png")])
    assert rc == 2 and not (tmp_path / "x.png").exists()
    assert capsys.readouterr().err.startswith("aligner: error: nope.ply: ")


def test_make_takes_the_realism_knobs(tmp_path: Path, dental_dir: Path) -> None:
    scan = scan_paths()[1]
    args = ["cases", "make", str(scan), "--seed", "2", "--scallop", "1.5", "--jitter", "0.04"]
    args += ["--uneven", "0.2", "--border-gap", "12", "--out", str(tmp_path)]
    assert main(args) == 0
    truth = json.loads((tmp_path / "truth.json").read_text())
    spec = truth["spec"]
    assert spec["scallop_depth_mm"] == 1.5 and spec["noise_sigma_mm"] == 0.04
    assert spec["uneven_fraction"] == 0.2 and spec["border_gap_mm"] == 12.0
    assert len(read_curve(tmp_path / "curve.csv")) == truth["curve_points"]
