"""From a trim line on the model to tool poses: ``plan_toolpath``.

Steps (the paper's "Tool path generation"): check the curve lies on the model; resample at
uniform arc length; smooth it while staying on the surface; surface normals (smoothed) as tool
axes; TCP p_t = p_h + x·n + y·m; interference of cutter and holder with the model grown by the
sheet thickness, cleared by the smallest tilt within the cone, spread along the loop and checked
again; the bounded orientation rate; tool frames with the free rotation about the axis chosen to
turn the workpiece least; lead-in / lead-out at a start whose moves along the tool axis are
clear; cycle time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy.spatial.transform import Rotation

from aligner_engine.cell import CellProfile
from aligner_engine.errors import AlignerInputError, PathPlanningError
from aligner_engine.io import Model
from aligner_engine.toolpath.cycle_time import CycleTime, estimate_cycle_time
from aligner_engine.toolpath.design import (
    DesignConfig,
    LoopFit,
    against_programmed,
    detour,
    deviation_report,
    fit_loop,
    retreat,
)
from aligner_engine.toolpath.frames import (
    axis_angles_deg,
    best_twist_offset,
    closed_tangents,
    min_rotation_x_axes,
    orthogonalise,
    rotations_to_quaternions,
    tcp_rotations,
    turn_angles_deg,
)
from aligner_engine.toolpath.interference import ToolShape, interfering_points
from aligner_engine.toolpath.leads import (
    APPROACH,
    CUT,
    OVERLAP,
    PLUNGE,
    RETRACT,
    overlap_steps,
    plan_leads,
)
from aligner_engine.toolpath.smoothing import (
    closed_arc_length,
    periodic_window,
    polyline_deviation,
    smooth_closed,
    smooth_directions,
    smooth_directions_along,
)
from aligner_engine.toolpath.spacing import (
    FeedLimits,
    Thinning,
    cutting_speeds,
    slow_stretches,
    thin_targets,
)
from aligner_engine.toolpath.surface import Projection, Surface


@dataclass(frozen=True)
class ToolpathConfig:
    """Tunables of the path planner (cell-independent).

    design : how the sent line becomes the loop (outliers, gaps, corners, smoothing; see
        design.py).
    design_tolerance_mm : largest deviation of the loop from the designed line for an ``ok``
        path; beyond it the path is ``needs_review`` (``deviates_from_design``). 0.3 mm: the
        controller's own corner zone on the loop is 0.3 mm, so the robot may round the path
        by that much anyway; with the 1.5 mm cutter the designed line then stays inside the
        kerf with 0.45 mm to spare for robot path accuracy (~0.1 mm) and registration
        (≤ 0.1 mm); and it is within the ±0.5 mm to which trim lines are drawn on the gum.
    retreat_sigmas_mm : where the tool cannot follow the loop (interference no tilt clears,
        a tool-axis turn too fast, an approach into the model), the loop is smoothed there by
        these widths in turn, each time planned again, before the path fails.
    normal_smoothing_sigma_mm : Gaussian smoothing of the surface normals along the loop.
    max_axis_rate_deg_per_mm : bound on the tool-axis turn per mm of path (12°/mm is 264°/s at
        22 mm/s, within the 500°/s v_ori of the speeddata); max_rate_rounds : passes of
        interference-aware axis smoothing used to meet it, each a Gaussian of
        rate_smoothing_sigma_mm of arc (by length, so uneven loop steps near corners and
        retreats are smoothed per mm) near the too-fast turns, within the tilt cone.
    tilt_cone_deg / tilt_step_deg / tilt_directions : tilt search for interfering poses
        (smallest angle from the normal, in steps, over this many directions around it).
    max_bridge_detours / bridge_detour_step_mm : where a bridge passes material that no tilt
        clears, it is moved aside on the surface by this step, up to this many times (6 mm).
    tilt_spread_sigma_mm : how far along the loop a tilt is blended into its neighbours.
    max_tilt_rounds : check → tilt → spread rounds before giving up.
    kerf_margin_mm / kerf_radius_mm : what the cut removes on purpose (see interference.py):
        material inside the grown tool that rises at most kerf_margin_mm above the tangent
        plane at the cut point, or lies within kerf_radius_mm of it (default: cut depth 2 mm +
        sheet 0.75 mm, the engaged flute height), is the kerf, not interference.
    interference_sample_spacing_mm : surface sampling for the cutter's interference check;
    holder_sample_spacing_mm : the coarser sampling used for the (wider) holder.
    twist_mode : "min_rotation" (free rotation used to turn the workpiece least) or "tangent"
        (the paper's e2 = tangent, for comparison).
    twist_offset_steps : angles tried for the constant twist offset.
    axis_interpolation_tolerance_deg : when targets are thinned to the controller's spacing,
        the tool axis the controller interpolates between kept targets may differ this much
        from the planned one at a dropped target.
    min_feed_mm_s : where the line needs targets closer than the controller's interval at
        the feed allows (scallop tips), the cut slows down to this at most (spacing.py). 8 mm/s:
        every step of the planned loop (≥ 0.375 mm between pinned corners) can then be
        programmed at the default 0.04 s interval (9.4 mm/s); it is under the cell's 10 mm/s
        plunge into the sheet; and the single-edge cutter at 35,000 rpm still takes
        0.014 mm per turn (over a third of the 0.038 mm at 22 mm/s) — much thinner chips
        rub and heat the thermoplastic sheet instead of cutting it (UNVERIFIED for a given
        sheet: raise it if slowed stretches show melt or burrs).
    max_feed_change_mm_s : bound on the change of the programmed speed from one cutting
        move to the next (the controller changes speed at the target). 4 mm/s: 22 → 9 mm/s
        over 4 targets; at the 0.04 s interval that is ~100 mm/s², far under what the arm's
        path acceleration follows, so the controller runs the programmed profile, and the
        chip load changes by under a fifth per target instead of halving at once.
    feed_step_mm_s : programmed cutting speeds are the feed minus whole steps of this (a few
        named speeddata in the module instead of one per move).
    straddle_line : move the kept cutting targets out of the curve by half their moves'
        sagitta, so the moves straddle the planned line (spacing.straddle): the same targets
        and time, about a quarter less deviation. False: every target on the planned line.
    """

    design: DesignConfig = field(default_factory=DesignConfig)
    design_tolerance_mm: float = 0.3
    retreat_sigmas_mm: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    normal_smoothing_sigma_mm: float = 3.0
    max_axis_rate_deg_per_mm: float = 12.0
    max_rate_rounds: int = 30
    max_bridge_detours: int = 12
    bridge_detour_step_mm: float = 0.5
    rate_smoothing_sigma_mm: float = 0.5
    tilt_cone_deg: float = 30.0
    tilt_step_deg: float = 2.0
    tilt_directions: int = 16
    tilt_spread_sigma_mm: float = 3.0
    max_tilt_rounds: int = 20
    kerf_margin_mm: float = 0.5
    kerf_radius_mm: float = 2.75
    interference_sample_spacing_mm: float = 0.4
    holder_sample_spacing_mm: float = 1.0
    twist_mode: Literal["min_rotation", "tangent"] = "min_rotation"
    twist_offset_steps: int = 72
    axis_interpolation_tolerance_deg: float = 1.0
    min_feed_mm_s: float = 8.0
    max_feed_change_mm_s: float = 4.0
    feed_step_mm_s: float = 0.5
    straddle_line: bool = True


@dataclass(frozen=True)
class ToolPath:
    """The planned program targets, in the model (work object) frame, mm.

    positions : (k, 3) TCP positions; quaternions : (k, 4) TCP frame [w, x, y, z] (z = -axis);
    axes : (k, 3) tool axis e1 (out of the surface); normals : (k, 3) surface normal at the cut
    point; curve_points : (k, 3) the cut point p_h (on the smoothed loop; a cutting target's
    moved with it so the moves straddle the loop, see spacing.straddle); tilt_deg : (k,) angle
    between axis and normal; kinds : role of each target (approach, plunge, cut, overlap,
    retract); speed_mm_s : (k,) speed of the move ending at each target; loop_index : (k,) loop
    pose of each target (from summary["start_loop_index"] round the loop, mod n). loop_points :
    (n, 3) the smoothed loop. summary : numbers for reports. fit : the loop against the design
    (per-point deviation, outliers, bridged stretches).
    """

    positions: np.ndarray
    quaternions: np.ndarray
    axes: np.ndarray
    normals: np.ndarray
    curve_points: np.ndarray
    tilt_deg: np.ndarray
    kinds: tuple[str, ...]
    speed_mm_s: np.ndarray
    loop_index: np.ndarray
    loop_points: np.ndarray
    cycle_time: CycleTime
    summary: dict[str, Any]
    fit: LoopFit

    def __len__(self) -> int:
        return len(self.positions)


def _check_curve(curve: np.ndarray) -> np.ndarray:
    curve = np.asarray(curve, dtype=np.float64)
    if curve.ndim != 2 or curve.shape[1] != 3 or len(curve) < 8:
        raise AlignerInputError("curve", f"must be (n ≥ 8, 3) points, got shape {curve.shape}")
    if not np.isfinite(curve).all():
        raise AlignerInputError("curve", "contains NaN or infinite coordinates")
    return curve


def _spread(W: np.ndarray, sigma_samples: float) -> np.ndarray:
    """Blend tilt rotation vectors W (n, 3) into their neighbours along the loop: a peak-1
    Gaussian window summed, clipped to the largest tilt nearby (so a tilt is kept at its
    pose and fades out around it, never grows)."""
    half = max(1, int(np.ceil(3 * sigma_samples)))
    g = np.exp(-0.5 * (np.arange(-half, half + 1) / max(sigma_samples, 1e-9)) ** 2)
    S = np.tensordot(g[::-1], periodic_window(W, half), axes=(0, 1))  # periodic convolution
    mag = np.linalg.norm(W, axis=1)
    cap = periodic_window(mag, half).max(axis=1)
    smag = np.linalg.norm(S, axis=1)
    scale = np.where(smag > cap, cap / np.maximum(smag, 1e-12), 1.0)
    return np.asarray(S * scale[:, None])


def _axes_from_tilts(base: np.ndarray, W: np.ndarray, cone_rad: float) -> np.ndarray:
    # Only the component of W across the base axis tilts it; clip to the cone.
    Wp = W - np.einsum("ij,ij->i", W, base)[:, None] * base
    ang = np.linalg.norm(Wp, axis=1)
    Wp = Wp * np.where(ang > cone_rad, cone_rad / np.maximum(ang, 1e-12), 1.0)[:, None]
    return np.asarray(Rotation.from_rotvec(Wp).apply(base))


def _within_cone(base: np.ndarray, axes: np.ndarray, cone_rad: float) -> np.ndarray:
    """Unit axes (n, 3) turned back towards base (n, 3) where they lean more than cone_rad
    from it (the tilt limit holds after the rate smoothing too)."""
    cross = np.cross(base, axes)
    sin = np.linalg.norm(cross, axis=1)
    angle = np.arctan2(sin, np.einsum("ij,ij->i", base, axes))
    W = cross * (angle / np.maximum(sin, 1e-12))[:, None]
    return np.where((angle > cone_rad)[:, None], _axes_from_tilts(base, W, cone_rad), axes)


def _given_axes(
    directions: np.ndarray | None, fit: LoopFit, normals: np.ndarray, spacing: float
) -> tuple[np.ndarray, np.ndarray]:
    """The untilted tool axis of each loop point (n, 3) and where it came from the design
    (n,) bool: the sent direction of the nearest designed point where one is given (a zero or
    non-finite row gives none), turned out of the surface as a whole if the design's point
    into it, blended along the loop over 1 mm; elsewhere the smoothed surface normal."""
    n = len(normals)
    if directions is None:
        return normals.copy(), np.zeros(n, bool)
    d = np.asarray(directions, dtype=np.float64)
    norm = np.linalg.norm(d, axis=1)
    valid = np.isfinite(d).all(axis=1) & (norm > 1e-9)
    src = fit.loop_source
    use = valid[src] & ~fit.loop_bridged
    if not use.any():
        return normals.copy(), use
    dirs = np.where(use[:, None], d[src] / np.where(norm[src] > 0, norm[src], 1.0)[:, None], 0.0)
    if np.einsum("ij,ij->i", dirs[use], normals[use]).mean() < 0:
        dirs = -dirs  # the design's directions point into the work: the axis points out
    blended = smooth_closed(np.where(use[:, None], dirs, normals), 1.0 / spacing)
    base = np.where(use[:, None], blended, normals)
    return np.asarray(base / np.linalg.norm(base, axis=1, keepdims=True)), use


def path_surface(model: Model, config: ToolpathConfig = ToolpathConfig()) -> Surface:
    """The Surface plan_toolpath builds for the model (build it once to reuse it)."""
    return Surface(model, config.interference_sample_spacing_mm, config.holder_sample_spacing_mm)


def plan_toolpath(
    model: Model | Surface,
    curve_on_model: np.ndarray,
    cell: CellProfile,
    config: ToolpathConfig = ToolpathConfig(),
    directions: np.ndarray | None = None,
) -> ToolPath:
    """Plan the trimming targets for a trim line on the model.

    model : the model (machining frame) or a Surface already built on it (reuse across calls).
    curve_on_model : (n, 3) float64 closed trim line in the model frame (the registered curve).
    directions : (n, 3) float64 tool direction per curve point in the model frame (the design's
        "trim line directions"), or None; rows of zeros or NaN have none. Used as the untilted
        tool axis; still checked for interference (tilted if needed) and the orientation rate.
    Raises AlignerInputError when the curve is not on the model, open beyond what may be
    bridged, or has too many outliers; PathPlanningError (with the loop indices) when
    interference cannot be cleared within the cone or the orientation rate bound cannot be
    met. Never returns an unsafe path.
    """
    surface = model if isinstance(model, Surface) else path_surface(model, config)
    curve = _check_curve(curve_on_model)
    if directions is not None and np.shape(directions) != curve.shape:
        raise AlignerInputError(
            "curve", f"directions have shape {np.shape(directions)}, the points {curve.shape}"
        )
    lateral = cell.process.offset_lateral_mm
    fit = fit_loop(surface, curve, config.design, lateral)
    sigmas = list(config.retreat_sigmas_mm)
    while True:
        try:
            return _plan_loop(surface, curve, fit, cell, config, directions)
        except PathPlanningError as exc:
            at = np.asarray([i for i in exc.points if 0 <= i < len(fit.loop)], dtype=np.int64)
            if len(at) == 0:
                raise
            reshape = fit.bridge_rank < 3 and fit.n_retreats == 0 and fit.n_detours == 0
            if fit.loop_bridged[at].any() and reshape:
                # The tool cannot follow a bridge: take the next bridge shape.
                fit = fit_loop(surface, curve, config.design, lateral, fit.bridge_rank + 1)
                continue
            on_bridge = at[fit.loop_bridged[at]]
            if len(on_bridge) and fit.n_detours < config.max_bridge_detours:
                material = _material_sides(surface, fit.loop, on_bridge, cell, config)
                found = np.linalg.norm(material, axis=1) > 0
                if found.any():
                    # Material no tilt clears under a bridge: move the bridge aside from it.
                    fit = detour(
                        surface,
                        fit,
                        curve,
                        on_bridge[found],
                        material[found],
                        config.bridge_detour_step_mm,
                    )
                    continue
            if not sigmas:
                raise
            # The tool cannot follow the loop there: retreat to what it can reach, measure the
            # deviation that costs, plan again.
            fit = retreat(surface, fit, curve, at, sigmas.pop(0))


@dataclass(frozen=True)
class _LoopFrame:
    """The loop's surface frame: projection, smoothed normals (n, 3), tangents, lateral
    directions, tool-centre points (n, 3), arc (n + 1,) and the mean spacing."""

    projection: Projection
    normals: np.ndarray
    tangents: np.ndarray
    lateral: np.ndarray
    tips: np.ndarray
    arc: np.ndarray
    spacing: float


def _loop_frame(
    surface: Surface, loop: np.ndarray, cell: CellProfile, config: ToolpathConfig
) -> _LoopFrame:
    proc = cell.process
    p = surface.project(loop)
    arc = closed_arc_length(loop)
    spacing = float(arc[-1] / len(loop))
    normals = smooth_directions(p.normals, config.normal_smoothing_sigma_mm / spacing)
    tangents = orthogonalise(closed_tangents(loop), normals)
    lateral = np.cross(normals, tangents)
    tips = loop + proc.offset_normal_mm * normals + proc.offset_lateral_mm * lateral
    return _LoopFrame(p, normals, tangents, lateral, tips, arc, spacing)


def _tool_shape(cell: CellProfile) -> ToolShape:
    return ToolShape.from_cutter(
        cell.cutter.diameter_mm,
        cell.cutter.flute_length_mm,
        cell.cutter.holder_diameter_mm,
        cell.cutter.holder_length_mm,
        cell.sheet_thickness_mm,
    )


def _material_sides(
    surface: Surface, loop: np.ndarray, at: np.ndarray, cell: CellProfile, config: ToolpathConfig
) -> np.ndarray:
    """Where the material the tool meets at loop points ``at`` (k,) lies, across the surface:
    unit directions (k, 3) in the tangent plane, for the tool along the normal; zero rows
    where that tool meets none (the failure there was not interference)."""
    frame = _loop_frame(surface, loop, cell, config)
    n = frame.normals[at]
    _, _, side = interfering_points(
        (surface.fine, surface.coarse),
        frame.tips[at],
        n,
        loop[at],
        n,
        _tool_shape(cell),
        config.kerf_margin_mm,
        config.kerf_radius_mm,
    )
    across = side - np.einsum("ij,ij->i", side, n)[:, None] * n
    size = np.linalg.norm(across, axis=1, keepdims=True)
    return np.asarray(np.where(size > 1e-9, across / np.maximum(size, 1e-12), 0.0))


def _plan_loop(
    surface: Surface,
    curve: np.ndarray,
    fit: LoopFit,
    cell: CellProfile,
    config: ToolpathConfig,
    directions: np.ndarray | None,
) -> ToolPath:
    """The targets along the fitted loop; raises PathPlanningError with the loop points where
    the tool cannot follow it."""
    proc = cell.process
    loop = fit.loop
    n = len(loop)
    frame = _loop_frame(surface, loop, cell, config)
    p, normals, tangents, lateral = frame.projection, frame.normals, frame.tangents, frame.lateral
    tips, arc, spacing = frame.tips, frame.arc, frame.spacing
    base, given = _given_axes(directions, fit, normals, spacing)

    # Interference: check, tilt the smallest angle that clears, spread, check again.
    shape = _tool_shape(cell)
    cone = np.deg2rad(config.tilt_cone_deg)

    def check(axes: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        hit, _, side = interfering_points(
            (surface.fine, surface.coarse),
            tips[idx],
            axes,
            loop[idx],
            normals[idx],
            shape,
            config.kerf_margin_mm,
            config.kerf_radius_mm,
        )
        return hit, side

    axes = base.copy()
    all_idx = np.arange(n)
    hit, side = check(axes, all_idx)
    initially_interfering = int(hit.sum())
    # Required tilts (rotation vectors across the normal) of the poses that needed one; they
    # are kept from round to round so the set only grows and the loop ends.
    required = np.zeros((n, 3))
    has_req = np.zeros(n, dtype=bool)
    rounds = 0
    phis = np.linspace(0, 2 * np.pi, config.tilt_directions, endpoint=False)
    thetas = np.deg2rad(
        np.arange(config.tilt_step_deg, config.tilt_cone_deg + 1e-9, config.tilt_step_deg)
    )
    uncleared: np.ndarray = np.zeros(0, dtype=np.int64)
    W = np.zeros((n, 3))
    step = np.deg2rad(config.tilt_step_deg)
    while hit.any() and rounds < config.max_tilt_rounds:
        rounds += 1
        todo = np.flatnonzero(hit)
        # A pose that already has a tilt and still interferes after blending: tilt it further
        # the same way (bounded by the cone). A new one: search the smallest clearing tilt.
        grow = todo[has_req[todo]]
        if len(grow):
            mag = np.linalg.norm(required[grow], axis=1)
            new_mag = np.minimum(mag + step, cone)
            stuck = grow[new_mag <= mag + 1e-12]
            if len(stuck):
                uncleared = stuck
                break
            required[grow] *= (new_mag / mag)[:, None]
        todo = todo[~has_req[todo]]
        # Preferred tilt: lean away from the material (rotation axis = side × normal); the side
        # field is smoothed along the loop so neighbouring poses lean the same way, then biased
        # towards the tilt already blended in at the pose.
        side_s = smooth_closed(side, config.tilt_spread_sigma_mm / spacing)
        pref = np.cross(side_s[todo], normals[todo])
        pref /= np.maximum(np.linalg.norm(pref, axis=1, keepdims=True), 1e-9)
        pref += W[todo] / max(cone, 1e-9)
        pref /= np.maximum(np.linalg.norm(pref, axis=1, keepdims=True), 1e-9)
        dirs = (
            np.cos(phis)[None, :, None] * tangents[todo][:, None, :]
            + np.sin(phis)[None, :, None] * lateral[todo][:, None, :]
        )  # (k, d, 3) unit rotation axes across the normal
        order = np.argsort(-np.einsum("kdj,kj->kd", dirs, pref), axis=1, kind="stable")
        found = np.zeros(len(todo), dtype=bool)
        # First the three directions closest to the preferred one over the whole cone, then,
        # for the poses still not cleared, every direction: the same smallest-tilt search,
        # but most poses are settled by the cheap first pass.
        for n_dirs in (min(3, len(phis)), len(phis)):
            for theta in thetas:
                pending = np.flatnonzero(~found)
                if len(pending) == 0:
                    break
                cols = order[pending, :n_dirs]  # (k, m) direction indices, best first
                rv = theta * np.take_along_axis(dirs[pending], cols[:, :, None], axis=1)
                rep = np.repeat(todo[pending], n_dirs)
                cand = Rotation.from_rotvec(rv.reshape(-1, 3)).apply(base[rep])
                ok = ~check(cand, rep)[0].reshape(len(pending), n_dirs)
                first_ok = np.argmax(ok, axis=1)
                cleared = ok.any(axis=1)
                sel = pending[cleared]
                required[todo[sel]] = rv[cleared, first_ok[cleared]]
                has_req[todo[sel]] = True
                found[sel] = True
        uncleared = todo[~found]
        if len(uncleared):
            break
        # Blend the tilts into their neighbours: a smooth tilt field, checked again next round.
        W = _spread(
            np.where(has_req[:, None], required, 0.0), config.tilt_spread_sigma_mm / spacing
        )
        axes = _axes_from_tilts(base, W, cone)
        hit, side = check(axes, all_idx)
    if len(uncleared) == 0 and hit.any():
        uncleared = np.flatnonzero(hit)
    if len(uncleared):
        raise PathPlanningError(
            f"cutter/holder interference with the model cannot be cleared by a tilt within "
            f"{config.tilt_cone_deg}° at {len(uncleared)} of {n} loop points",
            tuple(int(i) for i in uncleared),
        )

    # Orientation rate bound (tool axis turn per mm, seam included): smooth the axes further
    # while that stays free of interference.
    seg_len = np.diff(arc)

    def axis_rate_of(a: np.ndarray) -> np.ndarray:
        return axis_angles_deg(a, np.roll(a, -1, axis=0)) / seg_len

    axis_rate = axis_rate_of(axes)
    rate_rounds = 0
    reach = max(1, round(3.0 / spacing))  # smoothing acts within 3 mm of a too-fast turn
    while (
        axis_rate.max() > config.max_axis_rate_deg_per_mm and rate_rounds < config.max_rate_rounds
    ):
        rate_rounds += 1
        fast = axis_rate > config.max_axis_rate_deg_per_mm
        near = periodic_window((fast | np.roll(fast, 1)).astype(np.uint8), reach).max(axis=1)
        idx = np.flatnonzero(near)
        cand = axes.copy()
        cand[idx] = _within_cone(
            base[idx], smooth_directions_along(axes, arc, config.rate_smoothing_sigma_mm)[idx], cone
        )
        # only where the smoother axis stays out of the model
        hit_near = check(cand[idx], idx)[0]
        if hit_near.all():
            break  # smoothing further would bring the tool into the model
        cand[idx[hit_near]] = axes[idx[hit_near]]
        axes = cand
        axis_rate = axis_rate_of(axes)
    if axis_rate.max() > config.max_axis_rate_deg_per_mm:
        i = int(np.argmax(axis_rate))
        too_fast = np.flatnonzero(axis_rate > config.max_axis_rate_deg_per_mm)
        raise PathPlanningError(
            f"tool axis turns {axis_rate[i]:.1f}°/mm at loop point {i} "
            f"(limit {config.max_axis_rate_deg_per_mm}°/mm)",
            (i, *(int(k) for k in too_fast if k != i)),
        )

    # Tool frames.
    if config.twist_mode == "tangent":
        x_axes = orthogonalise(closed_tangents(loop), axes)
    else:
        x_axes = min_rotation_x_axes(axes, tangents, arc)
        x_axes = best_twist_offset(axes, x_axes, config.twist_offset_steps)
    R_loop = tcp_rotations(axes, x_axes)
    tilt = axis_angles_deg(axes, normals)

    # Targets: approach, plunge, loop, overlap, retract, from a start whose lead moves are
    # clear.
    start = _lead_start(surface, loop, tips, axes, normals, arc, cell, config, shape)
    leads = plan_leads(n, spacing, proc.overlap_mm, proc.approach_mm, proc.retract_mm, start)
    li = leads.loop_index
    positions = tips[li] + leads.lift_mm[:, None] * axes[li]
    kinds = leads.kinds
    limits = feed_limits(cell, config)
    thinning = _thin_for_controller(
        positions, axes[li], loop[li], normals[li], kinds, cell, config, surface, shape, limits
    )
    thin_keep = thinning.keep
    # The kept targets where the thinning moved them (the moves straddle the line).
    cut_points = (loop[li] + thinning.shift)[thin_keep]
    li, positions = li[thin_keep], (positions + thinning.shift)[thin_keep]
    kinds = tuple(kd for kd, k in zip(kinds, thin_keep, strict=True) if k)
    R = R_loop[li]
    quats = rotations_to_quaternions(R)
    # Cutting moves at the feed, slower where the targets must stay denser than the
    # controller's interval allows at the feed; the leads at their own speeds.
    speed = cutting_speeds(positions, kinds, limits)
    speed[[k for k, kind in enumerate(kinds) if kind == APPROACH]] = proc.approach_speed_mm_s
    speed[[k for k, kind in enumerate(kinds) if kind == PLUNGE]] = proc.plunge_speed_mm_s
    speed[[k for k, kind in enumerate(kinds) if kind == RETRACT]] = proc.approach_speed_mm_s

    cut_len = float(arc[-1] + proc.overlap_mm)
    cycle = estimate_cycle_time(positions, speed, kinds, proc.feed_mm_s, proc.spin_up_s)
    turns = turn_angles_deg(np.concatenate([R_loop, R_loop[:1]]))
    # What is cut is the programmed (thinned) loop: the deviation from the design is measured
    # against it.
    planned = deviation_report(fit, curve, config.design_tolerance_mm)
    programmed = cut_points[[k for k, kd in enumerate(kinds) if kd in (PLUNGE, CUT)]]
    fit = against_programmed(fit, programmed, curve)
    summary: dict[str, Any] = {
        "n_input_points": len(curve),
        "n_off_surface_dropped": int(fit.off_surface.sum()),
        "n_stray_dropped": int(fit.stray.sum()),
        "outlier_indices": [int(i) for i in np.flatnonzero(fit.outliers)],
        "input_noise_mm": fit.noise_mm,
        "max_input_distance_to_surface_mm": float(fit.input_distance_mm[~fit.outliers].max()),
        "bridged_gaps": [
            {
                "after_index": g.after,
                "before_index": g.before,
                "chord_mm": round(g.chord_mm, 3),
                "length_mm": round(g.length_mm, 3),
            }
            for g in fit.gaps
        ],
        "bridged_length_mm": fit.bridged_length_mm,
        "bridged_share": fit.bridged_length_mm / float(arc[-1]),
        "n_bridged_loop_points": int(fit.loop_bridged.sum()),
        "n_corners_kept": fit.n_corners,
        "min_turn_radius_mm": fit.min_turn_radius_mm,
        "n_given_directions": int(given.sum()),
        "n_retreats": fit.n_retreats,
        "bridge_rank": fit.bridge_rank,
        "n_bridge_detours": fit.n_detours,
        **deviation_report(fit, curve, config.design_tolerance_mm),
        # the planned loop before thinning (what the path stage itself costs)
        "planned_deviation_max_mm": planned["deviation_max_mm"],
        "planned_deviation_p95_mm": planned["deviation_p95_mm"],
        "n_loop_points": n,
        "start_loop_index": start,
        "n_targets": len(li),
        "spacing_mm": float(spacing),
        "loop_length_mm": float(arc[-1]),
        "length_mm": cut_len,
        "max_loop_distance_to_surface_mm": float(p.distance.max()),
        "cycle_time_s": cycle.total_s,
        "cycle_time_breakdown_s": {
            "spin_up": cycle.spin_up_s,
            "plunge": cycle.plunge_s,
            "cut": cycle.cut_s,
            "retract": cycle.retract_s,
            "slowed": cycle.slowed_s,
        },
        "max_deg_per_mm": float(axis_rate.max()),
        "mean_deg_per_mm": float(axis_rate.mean()),
        "max_frame_turn_deg_per_mm": float((turns / seg_len).max()),
        "total_frame_turn_deg": float(turns.sum()),
        "max_tilt_deg": float(tilt.max()),
        "n_tilted": int((tilt > 0.05).sum()),
        "n_interfering_before_tilt": initially_interfering,
        "tilt_rounds": rounds,
        "rate_smoothing_rounds": rate_rounds,
        "interference_free": True,
        "twist_mode": config.twist_mode,
        "offset_normal_mm": proc.offset_normal_mm,
        "offset_lateral_mm": proc.offset_lateral_mm,
        **_spacing_summary(positions, kinds, speed, thinning, cell, limits),
        "max_programmed_deviation_mm": polyline_deviation(programmed, fit.design),
    }
    return ToolPath(
        positions=positions,
        quaternions=quats,
        axes=axes[li],
        normals=normals[li],
        curve_points=cut_points,
        tilt_deg=tilt[li],
        kinds=kinds,
        speed_mm_s=speed,
        loop_index=li,
        loop_points=loop,
        cycle_time=cycle,
        summary=summary,
        fit=fit,
    )


def _lead_start(
    surface: Surface,
    loop: np.ndarray,
    tips: np.ndarray,
    axes: np.ndarray,
    normals: np.ndarray,
    arc: np.ndarray,
    cell: CellProfile,
    config: ToolpathConfig,
    shape: ToolShape,
) -> int:
    """The loop pose to start the cut at: pose 0 (where the sent line starts) when the lead
    moves there are clear, else the clear start nearest to it along the loop.

    The tool moves in and out along its own axis, so the swept volume is the cutting pose's
    tool (checked already) plus the lifted pose's: the approach pose above the start and the
    retract pose above the end of the overlap must be clear of the model. loop, tips, axes,
    normals : (n, 3); arc : (n + 1,) closed arc length along the loop. Raises
    PathPlanningError (with pose 0's interfering lead poses, where a retreat helps start 0
    first) when no start is clear.
    """
    proc = cell.process
    n = len(loop)
    n_over = overlap_steps(float(arc[-1]) / n, proc.overlap_mm)

    def lifted_hit(idx: np.ndarray, lift_mm: np.ndarray) -> np.ndarray:
        hit, _, _ = interfering_points(
            (surface.fine, surface.coarse),
            tips[idx] + lift_mm[:, None] * axes[idx],
            axes[idx],
            loop[idx],
            normals[idx],
            shape,
            config.kerf_margin_mm,
            config.kerf_radius_mm,
        )
        return np.asarray(hit)

    lifts = np.array([proc.approach_mm, proc.retract_mm])
    first = np.array([0, n_over % n])
    hit0 = lifted_hit(first, lifts)
    if not hit0.any():
        return 0  # the usual case, settled by two poses
    # Every start in one check: approach above pose s, retract above pose s + n_over.
    every = np.arange(n)
    hit = lifted_hit(np.concatenate([every, every]), np.repeat(lifts, n))
    clear = ~hit[:n] & ~np.roll(hit[n:], -n_over)
    if not clear.any():
        raise PathPlanningError(
            f"the approach or retract move along the tool axis runs into the model from every "
            f"start on the loop ({n} tried)",
            tuple(int(i) for i in first[hit0]),
        )
    along = np.minimum(arc[:-1], arc[-1] - arc[:-1])  # distance from pose 0 either way
    return int(np.flatnonzero(clear)[np.argmin(along[clear])])


def _thin_for_controller(
    positions: np.ndarray,
    axes: np.ndarray,
    curve_points: np.ndarray,
    normals: np.ndarray,
    kinds: tuple[str, ...],
    cell: CellProfile,
    config: ToolpathConfig,
    surface: Surface,
    shape: ToolShape,
    limits: FeedLimits,
) -> Thinning:
    """The cutting targets thinned to the controller's spacing (toolpath/spacing.py); the pose
    the controller passes at a dropped target is checked for interference like a planned one."""

    def interferes(idx: np.ndarray, p: np.ndarray, a: np.ndarray) -> np.ndarray:
        hit, _, _ = interfering_points(
            (surface.fine, surface.coarse),
            p,
            a,
            curve_points[idx],
            normals[idx],
            shape,
            config.kerf_margin_mm,
            config.kerf_radius_mm,
        )
        return np.asarray(hit)

    return thin_targets(
        positions,
        axes,
        kinds,
        limits,
        cell.process.chord_tolerance_mm,
        config.axis_interpolation_tolerance_deg,
        interferes,
        config.straddle_line,
    )


def feed_limits(cell: CellProfile, config: ToolpathConfig) -> FeedLimits:
    """How fast the cutting moves may run on the cell (the minimum feed never above the
    feed)."""
    feed = cell.process.feed_mm_s
    return FeedLimits(
        feed_mm_s=feed,
        min_interval_s=cell.controller.min_target_interval_s,
        min_feed_mm_s=min(config.min_feed_mm_s, feed),
        max_change_mm_s=config.max_feed_change_mm_s,
        step_mm_s=config.feed_step_mm_s,
    )


def _spacing_summary(
    positions: np.ndarray,
    kinds: tuple[str, ...],
    speed: np.ndarray,
    thinning: Thinning,
    cell: CellProfile,
    limits: FeedLimits,
) -> dict[str, Any]:
    """Spacing, targets per second, chord error and slowed stretches of the cutting moves
    after thinning."""
    cut = np.array([kd in (CUT, OVERLAP) for kd in kinds])
    step = np.linalg.norm(np.diff(positions, axis=0), axis=1)[cut[1:]]
    v = speed[1:][cut[1:]]
    rate = v / np.maximum(step, 1e-9)
    slow = slow_stretches(positions, kinds, speed, limits.feed_mm_s)
    return {
        "n_planned_targets": len(thinning.keep),
        # at the feed; slowed moves may be shorter (min_target_interval_s × their speed)
        "min_target_spacing_mm": cell.controller.min_target_interval_s * cell.process.feed_mm_s,
        "min_target_interval_s": cell.controller.min_target_interval_s,
        "target_spacing_mm": {
            "min": float(step.min()),
            "median": float(np.median(step)),
            "max": float(step.max()),
        },
        "targets_per_s": {"max": float(rate.max()), "mean": float(rate.mean())},
        "cut_speed_mm_s": {"min": float(v.min()), "max": float(v.max())},
        "min_feed_mm_s": limits.min_feed_mm_s,
        # moves the interval forced below the minimum feed (short moves into a stop)
        "n_moves_below_min_feed": int((v < limits.min_feed_mm_s - 1e-9).sum()),
        "slowed_stretches": {
            "count": len(slow),
            "length_mm": round(sum(x.length_mm for x in slow), 3),
            "min_feed_mm_s": min((x.min_feed_mm_s for x in slow), default=limits.feed_mm_s),
            "extra_s": round(sum(x.extra_s for x in slow), 3),
            "stretches": [
                {
                    "from_target": x.first,
                    "to_target": x.last,
                    "length_mm": round(x.length_mm, 3),
                    "min_feed_mm_s": x.min_feed_mm_s,
                }
                for x in slow
            ],
        },
        "max_chord_error_mm": float(thinning.chord_error_mm.max()),
        "chord_tolerance_mm": cell.process.chord_tolerance_mm,
        "max_axis_interpolation_deg": float(thinning.axis_error_deg.max()),
    }
