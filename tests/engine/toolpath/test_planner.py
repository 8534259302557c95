"""Path planning on synthetic models with known geometry."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from aligner_engine.cell import CellProfile, ProcessProfile
from aligner_engine.errors import AlignerInputError, PathPlanningError
from aligner_engine.toolpath import ToolPath, ToolpathConfig, plan_toolpath
from aligner_engine.toolpath.frames import turn_angles_deg
from aligner_engine.toolpath.smoothing import closed_arc_length, resample_closed
from tests.engine.toolpath.synthetic import circle, plane_model

CELL = CellProfile()
# A 10 mm tall block whose side is 2.5 mm outside the 15 mm circle: the cutter (radius
# 0.75 + sheet 0.75) clears it, the holder (radius 3 + 0.75) does not, unless tilted away.
WALL = ((17.5, -3.0, 0.0), (22.0, 3.0, 10.0))
# A slab 4-5 mm above the line: no tilt within 30° gets the holder past it.
ROOF = ((10.0, -3.0, 4.0), (20.0, 3.0, 5.0))


@pytest.fixture(scope="module")
def plane_path() -> ToolPath:
    return plan_toolpath(plane_model(), circle(), CELL)


def rotations(q: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.column_stack([q[:, 1:], q[:, 0]])).as_matrix()


def test_uniform_spacing_and_closed_loop(plane_path: ToolPath) -> None:
    loop = plane_path.loop_points
    seg = np.diff(closed_arc_length(loop))
    assert seg.min() == pytest.approx(0.5, abs=0.02) and seg.max() == pytest.approx(0.5, abs=0.02)
    assert plane_path.summary["n_loop_points"] == len(loop) == round(2 * np.pi * 15 / 0.5)
    assert plane_path.summary["planned_deviation_max_mm"] < 0.02
    assert plane_path.summary["deviation_spots"] == []


def test_tcp_at_configured_offset_and_tool_axis_along_normal(plane_path: ToolPath) -> None:
    cut = [k for k, kind in enumerate(plane_path.kinds) if kind in ("plunge", "cut", "overlap")]
    expected = plane_path.curve_points[cut] + CELL.process.offset_normal_mm * np.array([0, 0, 1])
    assert np.abs(plane_path.positions[cut] - expected).max() < 1e-9
    R = rotations(plane_path.quaternions)
    assert np.allclose(R[:, :, 2], [0.0, 0.0, -1.0], atol=1e-9)  # TCP z into the work
    assert np.allclose(plane_path.axes, [0.0, 0.0, 1.0], atol=1e-9)
    assert plane_path.summary["max_tilt_deg"] == 0.0
    assert plane_path.summary["interference_free"] is True


def test_lateral_offset_moves_across_the_path() -> None:
    cell = dataclasses.replace(
        CELL, process=dataclasses.replace(ProcessProfile(), offset_lateral_mm=0.4)
    )
    path = plan_toolpath(plane_model(), circle(), cell)
    k = [i for i, kind in enumerate(path.kinds) if kind == "cut"]
    radial_tcp = np.linalg.norm(path.positions[k, :2], axis=1)
    radial_curve = np.linalg.norm(path.curve_points[k, :2], axis=1)
    # counter-clockwise circle, normal +z: m = n × t points to the centre
    assert np.allclose(radial_curve - radial_tcp, 0.4, atol=1e-6)


def test_free_rotation_keeps_the_workpiece_from_spinning(plane_path: ToolPath) -> None:
    # On a plane the tangent turns 360° around the loop; the minimum-rotation frame does not.
    assert plane_path.summary["total_frame_turn_deg"] < 1.0
    tangent = plan_toolpath(plane_model(), circle(), CELL, ToolpathConfig(twist_mode="tangent"))
    assert tangent.summary["total_frame_turn_deg"] == pytest.approx(360.0, abs=5.0)
    # continuous across the seam: last loop frame to the first one is an ordinary step
    R = rotations(plane_path.quaternions)
    loop = [k for k, kind in enumerate(plane_path.kinds) if kind in ("plunge", "cut")]
    seam = turn_angles_deg(np.stack([R[loop[-1]], R[loop[0]]]))[0]
    assert seam < 0.5


def test_leads_overlap_and_cycle_time(plane_path: ToolPath) -> None:
    kinds = plane_path.kinds
    assert kinds[0] == "approach" and kinds[1] == "plunge" and kinds[-1] == "retract"
    p = CELL.process
    approach = plane_path.positions[0] - plane_path.positions[1]
    assert np.allclose(approach, p.approach_mm * plane_path.axes[1])
    retract = plane_path.positions[-1] - plane_path.positions[-2]
    assert np.allclose(retract, p.retract_mm * plane_path.axes[-2])
    overlap = [k for k, kind in enumerate(kinds) if kind == "overlap"]
    assert plane_path.loop_index[overlap[0]] == 0  # back at the start, then past it
    over_len = np.linalg.norm(np.diff(plane_path.positions[overlap], axis=0), axis=1).sum()
    assert over_len == pytest.approx(p.overlap_mm, abs=0.5)
    s = plane_path.summary
    # The programmed moves (chords of the loop) at the feed: a smooth circle is not slowed.
    chords = np.linalg.norm(np.diff(plane_path.positions[1:-1], axis=0), axis=1).sum()
    assert chords == pytest.approx(s["loop_length_mm"] + p.overlap_mm, rel=0.01)
    expected = (
        p.spin_up_s
        + p.approach_mm / p.plunge_speed_mm_s
        + chords / p.feed_mm_s
        + p.retract_mm / p.approach_speed_mm_s
    )
    assert s["cycle_time_s"] == pytest.approx(expected)
    assert s["cycle_time_breakdown_s"]["slowed"] == 0.0
    assert s["slowed_stretches"]["count"] == 0
    assert (plane_path.speed_mm_s[2:-1] == p.feed_mm_s).all()


def test_holder_against_a_wall_is_tilted_away_and_cleared() -> None:
    path = plan_toolpath(plane_model(WALL), circle(), CELL)
    s = path.summary
    assert s["n_interfering_before_tilt"] > 0
    assert s["interference_free"] is True
    assert 0 < s["max_tilt_deg"] <= 30.0
    assert s["max_deg_per_mm"] <= ToolpathConfig().max_axis_rate_deg_per_mm
    k = int(np.argmax(path.tilt_deg))
    # the axis leans away from the wall (towards -x at the wall, which is at +x)
    assert path.axes[k, 0] < 0 and path.positions[k, 0] > 10


def test_uncleared_interference_fails_with_the_points() -> None:
    with pytest.raises(PathPlanningError, match="cannot be cleared") as info:
        plan_toolpath(plane_model(ROOF), circle(), CELL)
    points = info.value.points
    assert len(points) > 0
    loop = resample_closed(circle(), 0.5)
    # the uncleared points are the ones under the roof (x from 10 to 20, |y| < 3 + holder)
    assert all(loop[i, 0] > 9 and abs(loop[i, 1]) < 8 for i in points)


def test_curve_not_on_the_model_is_rejected() -> None:
    with pytest.raises(AlignerInputError, match=r"^curve: not on the model: 400 of 400 points"):
        plan_toolpath(plane_model(), circle(z=3.0), CELL)


def test_a_few_outliers_are_dropped_and_counted() -> None:
    curve = circle()
    curve[::50, 2] += 4.0  # 8 of 400 points 4 mm off
    path = plan_toolpath(plane_model(), curve, CELL)
    assert path.summary["n_off_surface_dropped"] == 8


def test_gap_and_bad_shapes_are_rejected() -> None:
    # 150 of 400 points missing: 37 % of the loop, more than the 25 % that may be bridged
    with pytest.raises(AlignerInputError, match=r"^curve: open: gap of .* not a closed trim line"):
        plan_toolpath(plane_model(), circle()[:250], CELL)
    with pytest.raises(AlignerInputError, match=r"must be \(n ≥ 8, 3\)"):
        plan_toolpath(plane_model(), np.zeros((5, 3)), CELL)
    bad = circle()
    bad[3, 0] = np.nan
    with pytest.raises(AlignerInputError, match="NaN"):
        plan_toolpath(plane_model(), bad, CELL)


def test_rate_bound_violation_fails() -> None:
    with pytest.raises(PathPlanningError, match="tool axis turns"):
        plan_toolpath(
            plane_model(WALL),
            circle(),
            CELL,
            ToolpathConfig(max_axis_rate_deg_per_mm=0.5, max_rate_rounds=1),
        )


# 40 mm above the line: the cutting poses' tool (up to ~36 mm) passes under it, the tool
# lifted 10 mm for the approach and retract does not. Over the start of circle() (x = 15, y = 0).
OVERHANG = ((12.0, -4.0, 40.0), (18.0, 4.0, 41.0))
HOLDER_REACH_MM = CELL.cutter.holder_diameter_mm / 2 + CELL.sheet_thickness_mm


def _lifted_clearance(xy: np.ndarray) -> np.ndarray:
    """Horizontal distance (k,) of loop points xy (k, 2) from the overhang's footprint grown by
    the holder radius and the sheet: > 0 where the lifted holder passes beside it."""
    (x0, y0, _), (x1, y1, _) = OVERHANG
    dx = np.maximum(np.maximum(x0 - xy[:, 0], xy[:, 0] - x1), 0.0)
    dy = np.maximum(np.maximum(y0 - xy[:, 1], xy[:, 1] - y1), 0.0)
    return np.asarray(np.hypot(dx, dy) - HOLDER_REACH_MM)


def test_approach_into_an_overhang_starts_the_cut_at_the_nearest_clear_pose() -> None:
    path = plan_toolpath(plane_model(OVERHANG), circle(), CELL)
    s, li, kinds = path.summary, path.loop_index, path.kinds
    n, start = s["n_loop_points"], s["start_loop_index"]
    loop = path.loop_points
    assert _lifted_clearance(loop[:1, :2])[0] < -3.0  # pose 0's approach runs into it
    # the approach above the start, the retract above the end of the overlap, beside it
    assert kinds[0] == "approach" and li[0] == li[1] == start
    assert kinds[-1] == "retract" and li[-1] == li[-2]
    assert (_lifted_clearance(path.positions[[0, -1], :2]) > -0.6).all()  # 1 mm sampling
    lift = path.positions[0] - path.positions[1]
    assert np.allclose(lift, CELL.process.approach_mm * path.axes[1])
    # the nearest such start: no pose clearly beside the overhang (both lifts) is nearer
    n_over = int(np.ceil(CELL.process.overlap_mm / (s["loop_length_mm"] / n) - 1e-9))
    every = np.arange(n)
    clear = (_lifted_clearance(loop[:, :2]) > 0.6) & (
        _lifted_clearance(loop[(every + n_over) % n, :2]) > 0.6
    )
    along = np.minimum(every, n - every)
    assert 0 < along[start] <= along[clear].min()
    # once round from the start (mod n; thinned to the controller's spacing), then past it by
    # the overlap
    cut = [k for k, kd in enumerate(kinds) if kd in ("plunge", "cut")]
    steps = (li[cut] - start) % n
    assert steps[0] == 0 and (np.diff(steps) > 0).all()
    assert n - steps[-1] <= np.diff(steps).max()
    overlap = [k for k, kd in enumerate(kinds) if kd == "overlap"]
    assert li[overlap[0]] == start and li[-1] == (start + n_over) % n
    assert s["interference_free"] is True


def test_approach_into_a_roof_over_the_whole_line_fails() -> None:
    roof = ((-25.0, -25.0, 40.0), (25.0, 25.0, 41.0))  # above every start
    with pytest.raises(PathPlanningError, match=r"approach or retract .* from every start") as info:
        plan_toolpath(plane_model(roof), circle(), CELL)
    assert 0 in info.value.points


def test_stray_points_on_the_surface_are_dropped() -> None:
    # Outliers a registration keeps: moved 2 mm within the plane (still on the surface).
    curve = circle()
    curve[5::40, :2] *= (15.0 + 2.0) / 15.0  # 10 points pushed 2 mm outwards
    path = plan_toolpath(plane_model(), curve, CELL)
    assert path.summary["n_stray_dropped"] == 10
    assert path.summary["n_off_surface_dropped"] == 0
    radius = np.linalg.norm(path.loop_points[:, :2], axis=1)
    assert np.abs(radius - 15.0).max() < 0.1
    # a clean line loses nothing
    assert plan_toolpath(plane_model(), circle(), CELL).summary["n_stray_dropped"] == 0


def scalloped(
    n_scallops: int = 12, depth_mm: float = 1.5, radius_mm: float = 20.0, n: int = 1600
) -> np.ndarray:
    """A closed line on the plane with V-shaped scallops (cusps pointing inwards, between
    'teeth'), as dental CAD draws them: (n, 3), dense."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    phase = (t * n_scallops / (2 * np.pi)) % 1.0
    v = np.clip(1.0 - np.abs(phase - 0.5) / 0.12, 0.0, None)  # a V 24 % of a tooth wide
    r = radius_mm - depth_mm * v
    return np.column_stack([r * np.cos(t), r * np.sin(t), np.zeros(n)])


def test_scallops_jitter_and_outliers_together() -> None:
    rng = np.random.default_rng(7)
    design = scalloped()
    sent = design + rng.normal(0.0, 0.05, design.shape) * [1, 1, 0]  # jitter in the plane
    outliers = rng.choice(np.arange(len(sent)), round(0.02 * len(sent)), replace=False)
    sideways = rng.uniform(1.0, 3.0, len(outliers))
    sent[outliers, :2] *= (1 + sideways / np.linalg.norm(sent[outliers, :2], axis=1))[:, None]
    sent[outliers[::2], 2] += 2.0  # half of them also lifted off the plane
    path = plan_toolpath(plane_model(), sent, CELL)
    fit = path.fit
    # every outlier found, no genuine point (scallop tips included) dropped
    assert set(np.flatnonzero(fit.outliers)) == set(outliers)
    # the loop reaches every scallop tip: the design is cut within the tolerance
    dense = resample_closed(path.loop_points, 0.02)
    from scipy.spatial import cKDTree

    tips = design[np.argsort(np.linalg.norm(design[:, :2], axis=1))[:12]]
    assert cKDTree(dense).query(tips)[0].max() < 0.2
    assert path.summary["deviation_max_mm"] <= ToolpathConfig().design_tolerance_mm
    assert path.summary["n_corners_kept"] >= 12


def test_a_smooth_line_keeps_its_points() -> None:
    # scallops 1-2 mm deep without noise: nothing is an outlier, deviation tiny
    for depth in (1.0, 2.0):
        path = plan_toolpath(plane_model(), scalloped(depth_mm=depth), CELL)
        assert path.summary["n_stray_dropped"] == 0
        assert path.summary["planned_deviation_p95_mm"] <= 0.05


def test_narrow_scallops_slow_the_cut_and_the_cycle_time_counts_it() -> None:
    from aligner_engine.robot.arm import plan_arm

    path = plan_toolpath(plane_model(), scalloped(n_scallops=40, depth_mm=0.5), CELL)
    s = path.summary
    cut = np.array([kd in ("cut", "overlap") for kd in path.kinds])
    d = np.linalg.norm(np.diff(path.positions, axis=0), axis=1)
    v = path.speed_mm_s
    interval = CELL.controller.min_target_interval_s
    # The cut follows the design within the tolerance at every target interval ...
    assert s["max_chord_error_mm"] <= CELL.process.chord_tolerance_mm + 1e-9
    assert s["deviation_max_mm"] <= ToolpathConfig().design_tolerance_mm
    assert (d[cut[1:]] / v[1:][cut[1:]] >= interval - 1e-9).all()
    assert s["targets_per_s"]["max"] <= 1 / interval + 1e-6
    # ... by slowing down there, reported as stretches, smoothly and not below the minimum.
    slowed = s["slowed_stretches"]
    assert slowed["count"] >= 1 and slowed["length_mm"] > 0
    assert ToolpathConfig().min_feed_mm_s <= slowed["min_feed_mm_s"] < CELL.process.feed_mm_s
    assert slowed["min_feed_mm_s"] == v[cut].min()
    assert np.abs(np.diff(v[cut])).max() <= ToolpathConfig().max_feed_change_mm_s + 1e-9
    # The cycle time runs every move at its programmed speed, as the arm's timing does.
    moves = (d / v[1:]).sum()
    assert s["cycle_time_s"] == pytest.approx(CELL.process.spin_up_s + moves)
    assert s["cycle_time_breakdown_s"]["slowed"] == pytest.approx(slowed["extra_s"], abs=1e-3)
    assert s["cycle_time_breakdown_s"]["slowed"] > 0
    arm = plan_arm(path, CELL)
    assert arm.feed_cycle_time_s == pytest.approx(s["cycle_time_s"])
    assert arm.joint_limited_cycle_time_s >= s["cycle_time_s"] - 1e-9


def test_a_missing_stretch_is_bridged_on_the_surface_with_its_tangents() -> None:
    curve = circle(n=400)
    sent = np.roll(curve, -30, axis=0)[40:]  # 10 % removed: points 30..69 of the circle
    path = plan_toolpath(plane_model(), sent, CELL)
    s = path.summary
    assert len(s["bridged_gaps"]) == 1
    gap = s["bridged_gaps"][0]
    assert gap["chord_mm"] == pytest.approx(np.linalg.norm(curve[70] - curve[29]), abs=1e-3)
    bridged = path.loop_points[path.fit.loop_bridged]
    assert len(bridged) > 10
    # the Hermite bridge with the line's tangents follows the circle closely
    radius = np.linalg.norm(bridged[:, :2], axis=1)
    assert np.abs(radius - 15.0).max() < 0.3
    assert np.isnan(path.fit.loop_deviation_mm[path.fit.loop_bridged]).all()


def test_tool_directions_given_per_point_are_the_axes() -> None:
    curve = circle()
    lean = np.deg2rad(10.0)
    dirs = np.column_stack(
        [
            np.sin(lean) * curve[:, 0] / 15.0,
            np.sin(lean) * curve[:, 1] / 15.0,
            np.full(400, np.cos(lean)),
        ]
    )
    path = plan_toolpath(plane_model(), curve, CELL, directions=-dirs)  # given into the work
    cut = [k for k, kind in enumerate(path.kinds) if kind == "cut"]
    assert path.summary["n_given_directions"] == path.summary["n_loop_points"]
    assert path.tilt_deg[cut] == pytest.approx(10.0, abs=0.2)  # out of the surface, as given
    assert path.axes[cut, 2].min() > 0.9
    with pytest.raises(AlignerInputError, match="directions have shape"):
        plan_toolpath(plane_model(), curve, CELL, directions=dirs[:10])


def test_with_a_lateral_offset_the_tool_centre_follows_the_reachable_envelope() -> None:
    # The cutter's side on the line (lateral offset 0.8 mm): the V tips of the scallops turn
    # tighter than that, so the loop is rounded there to a radius of 0.8 mm, and what that
    # costs is measured as deviation from the design.
    cell = dataclasses.replace(
        CELL, process=dataclasses.replace(ProcessProfile(), offset_lateral_mm=0.8)
    )
    design = scalloped(depth_mm=1.5)
    path = plan_toolpath(plane_model(), design, cell)
    loop = path.loop_points
    prev, nxt = np.roll(loop, 1, axis=0), np.roll(loop, -1, axis=0)
    a, b = loop - prev, nxt - loop
    cos = np.einsum("ij,ij->i", a, b) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    kappa = 2 * np.sin(np.arccos(np.clip(cos, -1, 1)) / 2) / np.linalg.norm(nxt - prev, axis=1)
    assert path.summary["min_turn_radius_mm"] == 0.8
    assert kappa.max() <= 1 / 0.8 * 1.01
    sharp = plan_toolpath(plane_model(), design, CELL)  # no offset: the tips are kept
    assert path.summary["deviation_max_mm"] > sharp.summary["deviation_max_mm"] + 0.05


def test_each_bridge_shape_joins_the_ends_on_the_surface() -> None:
    # The planner takes the next shape when the tool cannot follow a bridge: every one of them
    # is a curve on the surface from one end of the gap to the other.
    from aligner_engine.toolpath.design import fit_loop
    from aligner_engine.toolpath.surface import Surface

    surface = Surface(plane_model())
    sent = np.roll(circle(n=400), -30, axis=0)[60:]  # 15 % missing
    shapes = []
    for rank in range(4):
        fit = fit_loop(surface, sent, bridge_rank=rank)
        assert fit.bridge_rank == rank and len(fit.gaps) == 1
        bridge = fit.loop[fit.loop_bridged]
        assert np.abs(bridge[:, 2]).max() < 1e-6  # on the plane
        steps = np.linalg.norm(np.diff(fit.loop, axis=0), axis=1)
        assert steps.max() < 0.6  # joined, no jump at the ends
        shapes.append(bridge)
    assert len({len(b) for b in shapes}) > 1 or not np.allclose(shapes[0], shapes[1])


def test_axis_smoothing_counts_millimetres_not_samples() -> None:
    # A loop with steps of 0.1 and 0.9 mm in turn whose vectors turn the same angle per sample
    # (as near pinned corners and retreats): per mm, the short steps turn nine times as fast.
    from aligner_engine.toolpath.frames import axis_angles_deg
    from aligner_engine.toolpath.smoothing import smooth_directions, smooth_directions_along

    n = 200
    seg = np.where(np.arange(n) % 2 == 0, 0.1, 0.9)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    phi = 2 * np.pi * np.arange(n) / n
    vectors = np.column_stack([np.cos(phi), np.sin(phi), np.ones(n)]) / np.sqrt(2)

    def rate_spread(v: np.ndarray) -> float:
        rate = axis_angles_deg(v, np.roll(v, -1, axis=0)) / seg
        return float(rate.max() / rate.min())

    assert rate_spread(vectors) == pytest.approx(9.0, rel=1e-3)
    assert rate_spread(smooth_directions(vectors, 2.0)) > 8.0  # per sample: no help
    assert rate_spread(smooth_directions_along(vectors, arc, 1.0)) < 1.2


# A slab 4-5 mm up over the middle of the stretch removed below (the circle at 39°-51°), its
# inner edge 2.3 mm inside the line: no tilt within the cone gets the tool under it there.
SLAB = ((9.0, 9.0, 4.0), (18.0, 18.0, 5.0))


def test_a_bridge_under_material_no_tilt_clears_is_moved_aside() -> None:
    sent = np.roll(circle(n=400), -30, axis=0)[40:]  # points 30..69 (27°-62°) missing
    stiff = ToolpathConfig(max_bridge_detours=0, retreat_sigmas_mm=())
    with pytest.raises(PathPlanningError, match="cannot be cleared"):
        plan_toolpath(plane_model(SLAB), sent, CELL, stiff)
    path = plan_toolpath(plane_model(SLAB), sent, CELL)
    s = path.summary
    assert s["n_bridge_detours"] > 0 and s["n_retreats"] == 0
    assert s["interference_free"] is True
    radius = np.linalg.norm(path.loop_points[:, :2], axis=1)
    bridged = path.fit.loop_bridged
    assert radius[bridged].min() < 14.5  # the bridge goes inside, away from the slab
    # the sent line is not moved: the loop stays on the circle off the bridge
    assert np.abs(radius[~bridged] - 15.0).max() < 0.05
    assert s["deviation_max_mm"] < 0.2


def test_the_cut_straddles_the_designed_circle_at_the_same_targets() -> None:
    design = circle(radius_mm=3.0, n=60)
    on_line = plan_toolpath(plane_model(), design, CELL, ToolpathConfig(straddle_line=False))
    path = plan_toolpath(plane_model(), design, CELL)
    assert len(path.positions) == len(on_line.positions)
    assert path.kinds == on_line.kinds
    s, s0 = path.summary, on_line.summary
    # about half everywhere but next to the plunge point, which stays on the line
    assert s["deviation_mean_mm"] < 0.6 * s0["deviation_mean_mm"]
    assert s["deviation_p95_mm"] < 0.75 * s0["deviation_p95_mm"]
    assert s["deviation_max_mm"] < 0.85 * s0["deviation_max_mm"]
    assert s["max_chord_error_mm"] <= CELL.process.chord_tolerance_mm + 1e-9
    # what the cut passes moves with its target: the cut points are the programmed targets'
    cut = [k for k, kd in enumerate(path.kinds) if kd == "cut"]
    offset = path.positions[cut] - path.curve_points[cut]
    assert np.allclose(offset, offset[0], atol=1e-9)
    radius = np.linalg.norm(path.curve_points[cut, :2], axis=1)
    assert (radius > np.linalg.norm(on_line.curve_points[cut, :2], axis=1)).all()
