"""`aligner process` on trim lines made independently of the case generator (the short suite
version of bench/toolpath_robustness.py): dense, scalloped, jittery, uneven lines with
outliers and a missing stretch, moved to another frame, in the forms factories write them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from aligner_cli.main import EXIT_NEEDS_REVIEW, EXIT_OK, main
from aligner_engine.io import write_curve_csv
from tests.factory_lines import FactoryLineSpec, factory_line

CREATED = "2026-12-14T02:00:00+00:00"


def process(model: Path, curve: Path, out: Path, capsys: pytest.CaptureFixture[str]) -> int:
    code = main(["process", str(model), str(curve), "--out", str(out), "--created-at", CREATED])
    capsys.readouterr()
    return code


@pytest.mark.parametrize(
    ("scan", "spec"),
    [
        ("iosseg_003_upper", FactoryLineSpec(smoothing_steps=0, offset_mm=0.7, seed=1)),
        ("iosseg_010_lower", FactoryLineSpec(jitter_mm=0.05, uneven=0.3, seed=2)),
        (
            "iosseg_042_lower",
            FactoryLineSpec(jitter_mm=0.05, outlier_fraction=0.02, smoothing_steps=0, seed=3),
        ),
    ],
    ids=["scalloped", "jittery-uneven", "scallops-jitter-outliers"],
)
def test_closed_factory_lines_get_a_module(
    dental_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], scan: str,
    spec: FactoryLineSpec,
) -> None:  # fmt: skip
    model = dental_dir / f"{scan}.ply"
    line = factory_line(model, spec)
    write_curve_csv(tmp_path / "curve.csv", line.curve)
    code = process(model, tmp_path / "curve.csv", tmp_path / "out", capsys)
    result = json.loads((tmp_path / "out" / "result.json").read_text())
    path = result["path"]
    assert code in (EXIT_OK, EXIT_NEEDS_REVIEW), path.get("error")
    assert list((tmp_path / "out").glob("*.mod"))
    # the verdict follows the deviation: ok only within the tolerance, both of the sent points
    # from the cut and of the cut from the sent line (where sent points are 5 mm apart, the
    # cut follows the curve through them, not the straight line between)
    within = max(path["deviation_max_mm"], path["max_programmed_deviation_mm"])
    assert (path["status"] == "ok") == (within <= path["deviation_tolerance_mm"])
    assert path["planned_deviation_p95_mm"] <= 0.15
    # outliers found (most of them: one that lands on the continuation of its neighbours
    # is indistinguishable from a scallop tip), genuine points kept
    found = set(path["outlier_indices"])
    sent = set(np.flatnonzero(~line.inlier).tolist())
    assert len(found & sent) >= 0.8 * len(sent)
    assert len(found - sent) <= 0.005 * len(line.curve)


def test_missing_stretch_is_bridged_for_review(
    dental_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = dental_dir / "iosseg_001_upper.ply"
    line = factory_line(model, FactoryLineSpec(missing_fraction=0.08, seed=5))
    write_curve_csv(tmp_path / "curve.csv", line.curve)
    assert process(model, tmp_path / "curve.csv", tmp_path / "out", capsys) == EXIT_NEEDS_REVIEW
    result = json.loads((tmp_path / "out" / "result.json").read_text())
    assert result["job_status"] == "needs_review" and "bridged_gap" in result["job_reasons"]
    gap = result["path"]["bridged_gaps"][0]
    removed = np.linalg.norm(np.diff(line.removed, axis=0), axis=1).sum()
    assert 0.7 * removed < gap["length_mm"] < 1.5 * removed
    assert any(r["reason"] == "bridged_gap" for r in result["path"]["review"])


def test_a_line_open_at_the_border_fails_with_one_line(
    dental_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = dental_dir / "iosseg_016_lower.ply"
    line = factory_line(model, FactoryLineSpec(missing_fraction=0.4, seed=6))
    write_curve_csv(tmp_path / "curve.csv", line.curve)
    code = main(["process", str(model), str(tmp_path / "curve.csv"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    result = json.loads((tmp_path / "o" / "result.json").read_text())
    assert code == 4 and len(err.splitlines()) == 1
    assert "open: gap of" in err and "not a closed trim line" in err
    assert "open: gap of" in result["path"]["error"]


def test_decimal_commas_and_directions_through_process(
    dental_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # a European export (decimal commas, ';'), and the same line with a tool direction per
    # point: the directions are turned by the registration and used as the axes
    from aligner_engine.io import read_model

    model_path = dental_dir / "iosseg_064_upper.ply"
    line = factory_line(model_path, FactoryLineSpec(seed=7))
    text = "\n".join(";".join(f"{v:.5f}".replace(".", ",") for v in p) for p in line.curve)
    (tmp_path / "comma.csv").write_text("x;y;z\n" + text + "\n")
    assert process(model_path, tmp_path / "comma.csv", tmp_path / "a", capsys) == EXIT_OK

    model = read_model(model_path)
    from scipy.spatial import cKDTree

    assert model.normals is not None
    normals = model.normals[cKDTree(model.points).query(line.curve_on_model)[1]]
    R = line.T_model_curve[:3, :3]
    dirs_curve = normals @ R  # into the curve's frame (R^T n)
    rows = [
        ",".join(f"{v:.6f}" for v in (*p, *d)) for p, d in zip(line.curve, dirs_curve, strict=True)
    ]
    (tmp_path / "dirs.csv").write_text("\n".join(rows) + "\n")
    assert process(model_path, tmp_path / "dirs.csv", tmp_path / "b", capsys) == EXIT_OK
    path = json.loads((tmp_path / "b" / "result.json").read_text())["path"]
    assert path["n_given_directions"] == path["n_loop_points"]
    assert path["interference_free"] is True
