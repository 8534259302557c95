"""Acceptance on every real scan: the generated trim line of each of the 8 scans
gives an interference-free path within the orientation-rate limit, modules that pass the
checker, a 10-20 s cycle with the default cell, and robtargets that read back as planned and
sit at the configured offset from the trim line."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from aligner_engine.cases import DentalCase, load_scan
from aligner_engine.cell import CellProfile
from aligner_engine.pipeline import PathResult, ProgramInfo, plan_and_post
from aligner_engine.rapid.checker import check_module
from aligner_engine.toolpath import ToolpathConfig, plan_toolpath
from aligner_engine.toolpath.frames import axis_angles_deg
from aligner_engine.toolpath.interference import ToolShape, interfering_points
from aligner_engine.toolpath.smoothing import resample_closed
from aligner_engine.toolpath.surface import Surface
from tests.engine.conftest import SCAN_NAMES
from tests.factory_lines import FactoryLineSpec, factory_line

CELL = CellProfile()
CONFIG = ToolpathConfig()


@pytest.fixture(scope="module")
def planned(dental_cases: list[DentalCase]) -> list[tuple[DentalCase, Surface, PathResult]]:
    out = []
    for case in dental_cases:
        surface = Surface(case.mesh)
        info = ProgramInfo(case.name, "ORDER-1", "2026-01-01T00:00:00Z", {}, "test")
        out.append((case, surface, plan_and_post(surface, case.curve_on_model, CELL, info)))
    return out


def cut_indices(result: PathResult) -> np.ndarray:
    kinds = result.toolpath.kinds
    return np.array([k for k, kind in enumerate(kinds) if kind in ("plunge", "cut", "overlap")])


@pytest.mark.parametrize("i", range(len(SCAN_NAMES)), ids=SCAN_NAMES)
def test_path_on_real_scan(planned: list[tuple[DentalCase, Surface, PathResult]], i: int) -> None:
    case, surface, result = planned[i]
    path = result.toolpath
    k = cut_indices(result)

    # No interference left: an independent check of every cutting pose.
    shape = ToolShape.from_cutter(
        CELL.cutter.diameter_mm,
        CELL.cutter.flute_length_mm,
        CELL.cutter.holder_diameter_mm,
        CELL.cutter.holder_length_mm,
        CELL.sheet_thickness_mm,
    )
    hit, _, _ = interfering_points(
        (surface.fine, surface.coarse),
        path.positions[k],
        path.axes[k],
        path.curve_points[k],
        path.normals[k],
        shape,
        CONFIG.kerf_margin_mm,
        CONFIG.kerf_radius_mm,
    )
    assert not hit.any(), np.flatnonzero(hit)
    assert result.summary["interference_free"] is True
    assert path.tilt_deg.max() <= CONFIG.tilt_cone_deg + 1e-6

    # Orientation change within the limit, recomputed from the loop's axes (seam included).
    loop = [j for j, kind in enumerate(path.kinds) if kind in ("plunge", "cut")]
    axes = path.axes[loop]
    step = np.linalg.norm(
        np.diff(np.vstack([path.curve_points[loop], path.curve_points[loop][:1]]), axis=0), axis=1
    )
    rate = axis_angles_deg(axes, np.roll(axes, -1, axis=0)) / step
    assert rate.max() <= CONFIG.max_axis_rate_deg_per_mm + 1e-6
    # The summary's rate is the planned 0.5 mm loop's; the programmed targets are thinned to
    # the controller's spacing, over which the turn per mm is the same within a few percent.
    assert result.summary["max_deg_per_mm"] <= CONFIG.max_axis_rate_deg_per_mm + 1e-6
    assert rate.max() == pytest.approx(result.summary["max_deg_per_mm"], rel=0.15)

    # Cycle time of the default cell.
    assert 10.0 <= result.summary["cycle_time_s"] <= 20.0

    # Every module passes the checker; robtargets read back as planned.
    moves = []
    for module in result.modules:
        moves += check_module(module.text).moves
    assert len(moves) == len(path)
    pos = np.array([m.position_mm for m in moves])
    assert np.linalg.norm(pos - path.positions, axis=1).max() <= 0.001
    q = np.array([m.quat_wxyz for m in moves])
    read = Rotation.from_quat(np.column_stack([q[:, 1:], q[:, 0]]))
    plan = Rotation.from_quat(np.column_stack([path.quaternions[:, 1:], path.quaternions[:, 0]]))
    assert np.rad2deg((read.inv() * plan).magnitude()).max() <= 0.01

    # Each cutting robtarget is at the configured offset from its point on the trim line, and
    # that point is on the input trim line within the reported deviation.
    p = CELL.process
    lateral = np.cross(path.normals[k], np.gradient(path.curve_points[k], axis=0))
    lateral /= np.linalg.norm(lateral, axis=1, keepdims=True)
    foot = pos[k] - p.offset_normal_mm * path.normals[k] - p.offset_lateral_mm * lateral
    assert np.linalg.norm(foot - path.curve_points[k], axis=1).max() <= 0.001
    dense = cKDTree(resample_closed(case.curve_on_model, 0.05))
    dist = dense.query(path.curve_points[k])[0]
    # the loop is as far from the design as the summary says, and the generated (smooth)
    # lines are cut within the tolerance: an ok path
    assert dist.max() <= CONFIG.design_tolerance_mm + 0.05
    assert result.summary["deviation_max_mm"] <= CONFIG.design_tolerance_mm
    assert result.summary["planned_deviation_p95_mm"] <= 0.06  # 1 mm scallops, 0.5 mm chords
    assert result.status == "ok" and result.reasons == ()


@pytest.mark.parametrize("scan", ["iosseg_010_lower", "iosseg_064_upper"])
def test_path_on_the_upsampled_point_cloud(
    make_dental_case: Callable[..., DentalCase], scan: str
) -> None:
    # The MES may send a point cloud instead of a mesh: same trim line, same guarantees.
    case = make_dental_case(scan, seed=2)
    path = plan_toolpath(case.model_cloud, case.curve_on_model, CELL)
    s = path.summary
    assert s["interference_free"] is True
    assert s["max_deg_per_mm"] <= CONFIG.max_axis_rate_deg_per_mm
    assert 10.0 <= s["cycle_time_s"] <= 20.0
    assert s["max_input_distance_to_surface_mm"] < 0.2


@pytest.mark.parametrize(
    ("scan", "spec"),
    [
        ("iosseg_076_lower", FactoryLineSpec(uneven=0.3, seed=107)),
        ("iosseg_016_lower", FactoryLineSpec(missing_fraction=0.15, seed=104)),
    ],
    ids=["uneven-near-the-border", "15-percent-bridge-past-material"],
)
def test_factory_lines_the_tool_first_could_not_follow_get_a_path(
    dental_dir: Path, scan: str, spec: FactoryLineSpec
) -> None:
    # Lines from bench/toolpath_robustness.py: an uneven one where the loop's steps are uneven
    # and the surface turns fast (the axis rate), a bridge across material no tilt clears.
    path_to_scan = dental_dir / f"{scan}.ply"
    line = factory_line(path_to_scan, spec)
    path = plan_toolpath(Surface(load_scan(path_to_scan)[0]), line.curve_on_model, CELL)
    s = path.summary
    assert s["interference_free"] is True
    assert s["max_deg_per_mm"] <= CONFIG.max_axis_rate_deg_per_mm
    assert path.tilt_deg.max() <= CONFIG.tilt_cone_deg + 1e-6
    assert s["deviation_max_mm"] <= CONFIG.design_tolerance_mm
    if spec.missing_fraction:
        assert s["bridged_length_mm"] > 0 and s["n_bridge_detours"] > 0


@pytest.mark.parametrize(("i", "scan"), [(0, "iosseg_001_upper"), (7, "iosseg_076_lower")])
def test_the_cut_follows_a_smooth_factory_line_within_five_hundredths(
    dental_dir: Path, i: int, scan: str
) -> None:
    # bench/toolpath_robustness.py's smooth kind (the same line: seed 100 + the scan's place),
    # the worst of its 8 lines and another: the p95 target of the cut's deviation.
    path_to_scan = dental_dir / f"{scan}.ply"
    line = factory_line(path_to_scan, FactoryLineSpec(smoothing_steps=4, seed=100 + i))
    path = plan_toolpath(Surface(load_scan(path_to_scan)[0]), line.curve_on_model, CELL)
    assert path.summary["deviation_p95_mm"] <= 0.05
    assert path.summary["max_chord_error_mm"] <= CELL.process.chord_tolerance_mm + 1e-9
