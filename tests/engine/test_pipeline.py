"""The job steps the worker and the CLI call: plan_and_post and registration_artifacts."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from aligner_engine import __version__
from aligner_engine.cases import DentalCase
from aligner_engine.cell import CellProfile, load_cell_profile
from aligner_engine.errors import AlignerError, AlignerInputError, PathPlanningError
from aligner_engine.pipeline import (
    PathResult,
    ProgramInfo,
    plan_and_post,
    registration_artifacts,
    z_profile,
)
from aligner_engine.rapid.checker import check_module
from aligner_engine.registration import RegistrationResult, register
from tests.engine.toolpath.synthetic import circle, plane_model

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "cells"
INFO = ProgramInfo(
    job_id="JOB-77",
    order_id="MES-ORDER-9",
    created_at="2026-12-14T01:00:00+00:00",
    input_hashes={"model": "ab" * 32, "curve": "cd" * 32},
    engine_version=__version__,
)
SUMMARY_KEYS = {
    "length_mm",
    "cycle_time_s",
    "max_deg_per_mm",
    "mean_deg_per_mm",
    "max_tilt_deg",
    "n_tilted",
    "interference_free",
    "deviation_max_mm",
    "deviation_p95_mm",
    "deviation_spots",
    "bridged_gaps",
    "modules",
}


@pytest.fixture(scope="module")
def case(make_dental_case: Callable[..., DentalCase]) -> DentalCase:
    return make_dental_case("iosseg_008_upper", seed=3, noise_sigma_mm=0.02)


@pytest.fixture(scope="module")
def registration(case: DentalCase) -> RegistrationResult:
    return register(case.mesh, case.curve)


@pytest.fixture(scope="module")
def result(case: DentalCase, registration: RegistrationResult) -> PathResult:
    assert registration.status == "ok", registration.reasons
    return plan_and_post(
        case.mesh, registration.registered_curve, CellProfile(), INFO, registration=registration
    )


def test_registered_curve_to_program(result: PathResult, registration: RegistrationResult) -> None:
    names = [a.name for a in result.artifacts]
    assert names == [
        "TRIM_JOB_77.mod",
        "path.csv",
        "path.json",
        "joints.csv",
        "tool_frames.png",
        "joints.png",
        "registration.png",
    ]  # coloured by the path's fit; the CSV and zlayers.png only from registration_artifacts
    assert set(result.timings_s) == {"path", "robot", "post", "tables", "pictures"}
    assert set(result.summary) >= SUMMARY_KEYS
    assert result.summary["interference_free"] is True
    text = result.modules[0].text
    check_module(text)
    for needle in (
        "JOB-77",
        "MES-ORDER-9",
        "2026-12-14T01:00:00+00:00",
        "ab" * 32,
        "cd" * 32,
        f"aligner-engine {__version__}",
        "registration ok",
    ):
        assert needle in text, needle
    mean = f"mean {registration.scores.mean_mm:.4f}"
    assert mean in text


def test_path_tables(result: PathResult) -> None:
    by_name = {a.name: a for a in result.artifacts}
    rows = by_name["path.csv"].data.decode().splitlines()
    assert rows[0].startswith("index,kind,x_mm,y_mm,z_mm,qw,qx,qy,qz")
    assert len(rows) == 1 + len(result.toolpath)
    first = rows[1].split(",")
    assert first[1] == "approach"
    assert float(first[2]) == pytest.approx(result.toolpath.positions[0, 0], abs=1e-4)
    doc = json.loads(by_name["path.json"].data)
    assert len(doc["targets"]) == len(result.toolpath)
    assert doc["summary"]["cycle_time_s"] == pytest.approx(result.summary["cycle_time_s"])
    assert {"position_mm", "quaternion_wxyz", "normal", "tilt_deg", "speed_mm_s"} <= set(
        doc["targets"][5]
    )


def test_same_inputs_give_byte_identical_artifacts(
    case: DentalCase, registration: RegistrationResult, result: PathResult
) -> None:
    again = plan_and_post(
        case.mesh, registration.registered_curve, CellProfile(), INFO, registration=registration
    )
    assert [(a.name, a.data) for a in again.artifacts] == [
        (a.name, a.data) for a in result.artifacts
    ]
    later = dataclasses.replace(INFO, created_at="2026-12-15T00:00:00+00:00")
    other = plan_and_post(case.mesh, registration.registered_curve, CellProfile(), later)
    assert other.modules[0].text != result.modules[0].text


def test_registration_artifacts_alone(case: DentalCase, registration: RegistrationResult) -> None:
    arts = registration_artifacts(case.mesh, registration)
    assert [a.name for a in arts] == ["registered_curve.csv", "registration.png", "zlayers.png"]
    assert all(a.data for a in arts)


def test_registration_pictures_reuse_the_registrations_mesh_surface(
    case: DentalCase, registration: RegistrationResult, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The worker hands the registered Model object to registration_artifacts: its z profile
    # queries the AABB tree the registration built (building one is most of its time).
    from aligner_engine import surface

    register(case.mesh, case.curve)  # this Model object's tree is built here

    def no_new_surface(*args: object, **kwargs: object) -> None:
        raise AssertionError("a second surface was built")

    monkeypatch.setattr(surface.Surface, "__init__", no_new_surface)
    arts = registration_artifacts(case.mesh, registration)
    assert [a.name for a in arts] == ["registered_curve.csv", "registration.png", "zlayers.png"]


def test_robust_z_profile_is_lowest_at_the_registered_height(
    case: DentalCase, registration: RegistrationResult
) -> None:
    # The robust method has no z layers; the picture shows its result's z profile instead.
    assert registration.layers == ()
    layers = z_profile(case.mesh, registration.registered_curve)
    dz = [layer.dz_mm for layer in layers]
    # The paper's 0.25 mm steps within 2 mm of the result, 0.5 mm beyond, to +-7.5 mm.
    assert dz[0] == -7.5 and dz[-1] == 7.5 and len(dz) == 39
    assert np.allclose(np.diff([d for d in dz if abs(d) <= 2.0]), 0.25)
    assert np.allclose(np.diff([d for d in dz if abs(d) >= 2.0 and d < 0]), 0.5)
    best = min(layers, key=lambda layer: layer.mean_mm)
    assert best.dz_mm == 0.0 and best.mean_mm < 0.1
    assert min(layer.mean_mm for layer in layers if abs(layer.dz_mm) >= 1.0) > 0.3


def test_failed_registration_gets_no_program(
    case: DentalCase, registration: RegistrationResult
) -> None:
    failed = dataclasses.replace(registration, status="failed", reasons=("no_fit",))
    with pytest.raises(AlignerError, match="registration failed"):
        plan_and_post(case.mesh, failed.registered_curve, CellProfile(), INFO, failed)


def test_unsafe_path_raises_with_points() -> None:
    roof = plane_model(((10.0, -3.0, 4.0), (20.0, 3.0, 5.0)))
    with pytest.raises(PathPlanningError) as info:
        plan_and_post(roof, circle(), CellProfile(), INFO)
    assert info.value.points


def test_bad_job_id_and_curve_off_the_model() -> None:
    with pytest.raises(AlignerInputError, match="job_id"):
        plan_and_post(plane_model(), circle(), CellProfile(), dataclasses.replace(INFO, job_id=" "))
    with pytest.raises(AlignerInputError, match="not on the model"):
        plan_and_post(plane_model(), circle(z=5.0), CellProfile(), INFO)


def test_tool_on_robot_and_split_program() -> None:
    tool_on_robot = load_cell_profile(EXAMPLES / "irb1600_tool_on_robot.toml")
    cell = dataclasses.replace(
        tool_on_robot,
        controller=dataclasses.replace(tool_on_robot.controller, max_lines_per_module=100),
    )
    out = plan_and_post(plane_model(), circle(), cell, INFO)
    assert len(out.modules) >= 2  # main + part(s)
    assert out.summary["modules"] == [m.filename for m in out.modules]
    mods = [a.name for a in out.artifacts if a.name.endswith(".mod")]
    assert mods == [m.filename for m in out.modules]
    main = out.modules[0].text
    assert "PERS tooldata tSpindle:=[TRUE," in main
    assert 'PERS wobjdata wModel:=[FALSE,TRUE,"",' in main
    n_moves = sum(len(check_module(m.text).moves) for m in out.modules)
    assert n_moves == len(out.toolpath)
    assert np.isfinite(out.summary["cycle_time_s"])


def test_noisy_registered_curve_with_outliers(make_dental_case: Callable[..., DentalCase]) -> None:
    damaged = make_dental_case(
        "iosseg_016_lower", seed=32, noise_sigma_mm=0.05, outlier_fraction=0.04
    )
    reg = register(damaged.mesh, damaged.curve)
    assert reg.status != "failed"
    out = plan_and_post(damaged.mesh, reg.registered_curve, CellProfile(), INFO, registration=reg)
    s = out.summary
    assert s["n_off_surface_dropped"] + s["n_stray_dropped"] > 0
    assert s["interference_free"] is True
    # the outliers are dropped, the noisy design is cut within the tolerance: ok
    assert s["deviation_max_mm"] <= s["deviation_tolerance_mm"]
    assert out.status == "ok"
    check_module(out.modules[0].text)
