"""The job steps after registration, shared by the worker and ``aligner process``.

- ``registration_artifacts(model, registration)``: the registered curve as CSV and the two
  registration pictures (the caller stores them once: plan_and_post does not repeat them).
- ``plan_and_post(model, curve_on_model, cell, info, registration=None, config)``: tool path,
  RAPID module(s) (checked by our RAPID checker before they are returned), path CSV/JSON, the
  tool-frame picture; raises PathPlanningError when no safe path exists (never a silent
  program) and refuses a failed registration. Its ``timings_s`` say where the time went.

Everything is returned as bytes (``Artifact``); writing files is the caller's business.
Deterministic: the same inputs (including ``ProgramInfo``) give byte-identical artifacts.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from aligner_engine.cell import CellProfile
from aligner_engine.errors import AlignerError, AlignerInputError, RobotReachError
from aligner_engine.io import Model
from aligner_engine.pca import pca_frame
from aligner_engine.plots import joints_png, registration_png, tool_frames_png, zlayers_png
from aligner_engine.rapid.checker import RapidSyntaxError, check_module
from aligner_engine.rapid.module import RapidFile
from aligner_engine.rapid.program import module_name_for, toolpath_modules
from aligner_engine.registration import RegistrationResult
from aligner_engine.robot.arm import ArmPlan, plan_arm
from aligner_engine.robot.redundancy import ArmReachError
from aligner_engine.search import LayerScore
from aligner_engine.stopwatch import Stopwatch
from aligner_engine.surface import Surface as ModelSurface
from aligner_engine.surface import mesh_surface_of
from aligner_engine.toolpath.frames import turn_angles_deg
from aligner_engine.toolpath.planner import ToolPath, ToolpathConfig, plan_toolpath
from aligner_engine.toolpath.surface import Surface

__all__ = [
    "Artifact",
    "PathResult",
    "PathStatus",
    "ProgramInfo",
    "directions_on_model",
    "plan_and_post",
    "registration_artifacts",
]


@dataclass(frozen=True)
class ProgramInfo:
    """What goes into the RAPID header. Time and job id are inputs, so output is reproducible.

    created_at : ISO 8601 text, written as given. input_hashes : e.g. {"model": sha256 hex,
    "curve": sha256 hex}, written sorted by key.
    """

    job_id: str
    order_id: str
    created_at: str
    input_hashes: Mapping[str, str] = field(default_factory=dict)
    engine_version: str = ""


@dataclass(frozen=True)
class Artifact:
    """One output file: name (e.g. ``TRIM_J42.mod``), media type and content."""

    name: str
    media_type: str
    data: bytes


PathStatus = Literal["ok", "needs_review"]


@dataclass(frozen=True)
class PathResult:
    """Tool path, RAPID modules (main first), summary numbers and the artifacts to store.

    status : the path stage's own verdict. ``needs_review`` (with ``reasons``, e.g.
    ``deviates_from_design``) means a module was built but an operator must look before it
    may reach a robot; a path that cannot be cut at all raises PathPlanningError instead.
    timings_s : seconds per step: ``path`` (planning), ``robot`` (the arm's joints),
    ``post`` (RAPID modules and their check), ``tables`` (path CSV/JSON, joints CSV),
    ``pictures`` (tool_frames.png, joints.png).
    """

    toolpath: ToolPath
    modules: tuple[RapidFile, ...]
    summary: Mapping[str, Any]
    artifacts: tuple[Artifact, ...]
    status: PathStatus = "ok"
    reasons: tuple[str, ...] = ()
    timings_s: Mapping[str, float] = field(default_factory=dict)


def _ascii(text: str) -> str:
    # RAPID comments: printable ASCII only, one line.
    return "".join(ch if 32 <= ord(ch) < 127 else "?" for ch in str(text))


def curve_csv_bytes(points: np.ndarray) -> bytes:
    """points (n, 3) -> CSV ``x,y,z`` with 6 decimals (the format of io.write_curve_csv)."""
    buf = io.StringIO()
    buf.write("x,y,z\n")
    np.savetxt(buf, np.asarray(points, np.float64).reshape(-1, 3), fmt="%.6f", delimiter=",")
    return buf.getvalue().encode("ascii")


Z_PROFILE_POINTS = 128
Z_PROFILE_NEAR_MM = 2.0


def z_profile(
    model: Model,
    registered_curve: np.ndarray,
    range_mm: float = 7.5,
    step_mm: float = 0.25,
    surface: ModelSurface | None = None,
) -> tuple[LayerScore, ...]:
    """Surface distances of the registered curve shifted by dz along the model's PCA z axis.

    The robust method searches without z layers, so this is its Fig. 12: how sharply the
    chosen height is pinned (no ICP per layer; ``iterations`` is 0). registered_curve : (n, 3)
    float64 in the model frame; dz over -range_mm..+range_mm in step_mm steps (the paper's)
    within Z_PROFILE_NEAR_MM of the result, every other one beyond (a smooth slope on the log
    scale there, and far layers cost the most to query). Scored on Z_PROFILE_POINTS points
    evenly spread along the curve (a picture's worth: the mean and max of a layer move by a
    few percent at most), all layers in one query. surface : the model's surface when the
    caller has built one already; a mesh's is its registration's when that ran on this Model
    object (:data:`aligner_engine.surface.mesh_surface_of`).
    """
    z_axis = pca_frame(model.points).axes[:, 2]
    if surface is None:
        surface = (
            mesh_surface_of(model)
            if model.triangles is not None
            else ModelSurface(model.points, model.normals, model.triangles)
        )
    curve = np.asarray(registered_curve, dtype=np.float64)
    curve = curve[np.linspace(0, len(curve) - 1, min(len(curve), Z_PROFILE_POINTS)).astype(int)]
    offsets = np.linspace(-range_mm, range_mm, round(2 * range_mm / step_mm) + 1)
    near = np.abs(offsets) <= Z_PROFILE_NEAR_MM + 1e-9 * step_mm
    offsets = offsets[near | (np.rint(offsets / step_mm).astype(np.int64) % 2 == 0)]
    shifted = (curve[None, :, :] + offsets[:, None, None] * z_axis).reshape(-1, 3)
    distances = surface.match(shifted).distances.reshape(len(offsets), len(curve))
    return tuple(
        LayerScore(float(dz), float(d.mean()), float(d.max()), 0)
        for dz, d in zip(offsets, distances, strict=True)
    )


def registration_artifacts(
    model: Model,
    registration: RegistrationResult,
    surface: ModelSurface | None = None,
    picture: bool = True,
) -> tuple[Artifact, ...]:
    """``registered_curve.csv``, ``registration.png`` (the curve on the model, see
    :func:`registration_picture`; left out with ``picture=False``, when the caller has the
    path's coloured one), ``zlayers.png`` (the paper's z-layer table, or for the robust
    method the z profile of its result). surface : the model's surface when the caller has
    one (spares building another)."""
    if registration.layers:
        layers, layers_title = registration.layers, "z-layer scores (paper method, ICP per layer)"
    else:
        layers = z_profile(model, registration.registered_curve, surface=surface)
        layers_title = "z profile of the robust result (curve shifted along the model's PCA z)"
    artifacts = [
        Artifact("registered_curve.csv", "text/csv", curve_csv_bytes(registration.registered_curve))
    ]
    if picture:
        artifacts.append(registration_picture(model, registration))
    artifacts.append(Artifact("zlayers.png", "image/png", zlayers_png(layers, layers_title)))
    return tuple(artifacts)


def registration_picture(
    model: Model, registration: RegistrationResult, toolpath: ToolPath | None = None
) -> Artifact:
    """``registration.png``: the registered curve on the model; with the tool path, coloured
    by its deviation from the cut, outliers as crosses, bridges in their own colour."""
    s = registration.scores
    title = f"{model.name}: {registration.status}, mean {s.mean_mm:.3f} mm, max {s.max_mm:.3f} mm"
    return Artifact(
        "registration.png",
        "image/png",
        registration_png(
            model,
            registration.registered_curve,
            title,
            toolpath.fit if toolpath is not None else None,
            toolpath.summary["deviation_tolerance_mm"] if toolpath is not None else 0.3,
        ),
    )


def _header(
    info: ProgramInfo,
    cell: CellProfile,
    toolpath: ToolPath,
    registration: RegistrationResult | None,
    arm: ArmPlan,
) -> list[str]:
    s = toolpath.summary
    lines = [
        f"Aligner trim program, job {_ascii(info.job_id)}, order {_ascii(info.order_id)}",
        f"created {_ascii(info.created_at)} by aligner-engine {_ascii(info.engine_version)}",
        f"cell {_ascii(cell.name)} ({cell.mounting}), controller {_ascii(cell.controller.name)},"
        f" task {cell.controller.task}",
    ]
    for key in sorted(info.input_hashes):
        lines.append(f"input {_ascii(key)} sha256:")
        lines.append(f"  {_ascii(info.input_hashes[key])}")
    if registration is not None:
        r = registration.scores
        lines.append(
            f"registration {registration.status} ({registration.method}): mean {r.mean_mm:.4f}"
            f" max {r.max_mm:.4f} p95 {r.p95_mm:.4f} mm"
        )
    lines += [
        f"path: loop {s['loop_length_mm']:.1f} mm + overlap {cell.process.overlap_mm:.1f} mm,"
        f" {s['n_targets']} targets, est. cycle {s['cycle_time_s']:.1f} s",
        f"tool axis: max {s['max_deg_per_mm']:.2f} deg/mm, mean {s['mean_deg_per_mm']:.2f},"
        f" max tilt {s['max_tilt_deg']:.1f} deg at {s['n_tilted']} points",
        f"feed {cell.process.feed_mm_s:g} mm/s, spindle {cell.process.spindle_rpm:g} rpm,"
        f" cutter {cell.cutter.diameter_mm:g} mm, sheet {cell.sheet_thickness_mm:g} mm",
        "robtargets: TCP pose in the work-object (model) frame, mm, quaternion"
        " [w,x,y,z]; TCP z axis along the cutter into the work. With a stationary tool"
        " the robot moves the model to the spindle (robot-held wobjdata).",
    ]
    sol = arm.solution
    margins = " ".join(f"{m:.0f}" for m in sol.margin_deg)
    lines += [
        f"robot {arm.model.name}, base {_ascii(str(list(cell.robot.base_frame.xyz_mm)))},"
        f" cfx {int(sol.confdata[0, 3])} kept on every target, ConfL On",
        f"joints: min |J5| {sol.min_abs_j5_deg:.1f} deg, J4 travel {sol.travel_deg[3]:.0f},"
        f" J6 travel {sol.travel_deg[5]:.0f}, margins J1..J6 {margins} deg",
        f"joint-limited cycle {arm.joint_limited_cycle_time_s:.1f} s"
        f" (feed {arm.feed_cycle_time_s:.1f} s)",
    ]
    return lines


def _path_tables(toolpath: ToolPath) -> tuple[bytes, dict[str, Any]]:
    cols = (
        "index,kind,x_mm,y_mm,z_mm,qw,qx,qy,qz,axis_x,axis_y,axis_z,"
        "normal_x,normal_y,normal_z,tilt_deg,speed_mm_s"
    )
    rows = [cols]
    targets = []
    # Python floats (tolist): the same digits as the numpy scalars, without their cost per use.
    columns = zip(
        toolpath.kinds,
        toolpath.positions.tolist(),
        toolpath.quaternions.tolist(),
        toolpath.axes.tolist(),
        toolpath.normals.tolist(),
        toolpath.curve_points.tolist(),
        toolpath.tilt_deg.tolist(),
        toolpath.speed_mm_s.tolist(),
        strict=True,
    )
    for k, (kind, p, q, a, nrm, c, tilt, speed) in enumerate(columns):
        rows.append(
            f"{k},{kind},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f},"
            f"{q[0]:.7f},{q[1]:.7f},{q[2]:.7f},{q[3]:.7f},"
            f"{a[0]:.6f},{a[1]:.6f},{a[2]:.6f},{nrm[0]:.6f},{nrm[1]:.6f},{nrm[2]:.6f},"
            f"{tilt:.3f},{speed:.3f}"
        )
        targets.append(
            {
                "index": k,
                "kind": kind,
                "position_mm": [round(v, 4) for v in p],
                "quaternion_wxyz": [round(v, 7) for v in q],
                "axis": [round(v, 6) for v in a],
                "normal": [round(v, 6) for v in nrm],
                "curve_point_mm": [round(v, 4) for v in c],
                "tilt_deg": round(tilt, 3),
                "speed_mm_s": round(speed, 3),
            }
        )
    return ("\n".join(rows) + "\n").encode("ascii"), {
        "targets": targets,
        "design": _design_table(toolpath),
    }


def _rounded(values: np.ndarray, digits: int) -> list[float | None]:
    isfinite = math.isfinite
    return [round(v, digits) if isfinite(v) else None for v in np.asarray(values, float).tolist()]


def _flags(values: np.ndarray) -> list[bool]:
    return list(np.asarray(values, dtype=bool).tolist())


def _design_table(toolpath: ToolPath) -> dict[str, Any]:
    """Per point of the sent (registered) curve: its deviation from the cut (None for an
    outlier) and whether it is an outlier; per loop point: position, deviation from the design
    (None on a bridge) and whether it is bridged. What the 3D view colours."""
    fit = toolpath.fit
    return {
        "tolerance_mm": toolpath.summary["deviation_tolerance_mm"],
        "deviation_mm": _rounded(fit.design_deviation_mm, 4),
        "outlier": _flags(fit.outliers),
        "loop": {
            "positions_mm": [[round(v, 4) for v in p] for p in fit.loop.tolist()],
            "deviation_mm": _rounded(fit.loop_deviation_mm, 4),
            "bridged": _flags(fit.loop_bridged),
        },
    }


def directions_on_model(
    directions: np.ndarray | None, registration: RegistrationResult
) -> np.ndarray | None:
    """The design's tool directions (n, 3) (curve frame, one per input point, or None) turned
    into the model frame by the registration's rotation, row for row with its
    ``registered_curve``."""
    if directions is None:
        return None
    R = np.asarray(registration.T_model_curve, dtype=np.float64)[:3, :3]
    return np.asarray(np.asarray(directions, dtype=np.float64) @ R.T)


def design_verdict(
    summary: Mapping[str, Any],
) -> tuple[PathStatus, tuple[str, ...], list[dict[str, Any]]]:
    """The path's verdict on the design: (status, reasons, one line per reason for people)."""
    reasons: list[str] = []
    review: list[dict[str, Any]] = []
    if summary["deviation_max_mm"] > summary["deviation_tolerance_mm"]:
        reasons.append("deviates_from_design")
        spots = summary["deviation_spots"]
        where = ", ".join(
            f"points {s['first_index']}-{s['last_index']} ({s['deviation_mm']:.2f} mm)"
            for s in spots[:3]
        )
        review.append(
            {
                "reason": "deviates_from_design",
                "message": f"the cut is up to {summary['deviation_max_mm']:.2f} mm from the "
                f"designed line (tolerance {summary['deviation_tolerance_mm']} mm) at "
                f"{len(spots)} spot(s): {where}",
            }
        )
    if summary["bridged_gaps"]:
        reasons.append("bridged_gap")
        gaps = ", ".join(
            f"{g['length_mm']:.1f} mm between points {g['after_index']} and {g['before_index']}"
            for g in summary["bridged_gaps"]
        )
        review.append(
            {
                "reason": "bridged_gap",
                "message": f"missing stretch(es) bridged on the surface: {gaps} "
                f"({summary['bridged_share']:.0%} of the loop)",
            }
        )
    status: PathStatus = "needs_review" if reasons else "ok"
    return status, tuple(reasons), review


def plan_and_post(
    model: Model | Surface,
    curve_on_model: np.ndarray,
    cell: CellProfile,
    info: ProgramInfo,
    registration: RegistrationResult | None = None,
    config: ToolpathConfig = ToolpathConfig(),  # noqa: B008 (frozen, immutable)
    directions: np.ndarray | None = None,
) -> PathResult:
    """Plan the path for ``curve_on_model`` (n, 3) float64 (the registered curve) and post it.

    model : the model, or a Surface built on it (lets a caller reuse it). directions : (n, 3)
    tool direction per curve point in the model frame, or None (see plan_toolpath). Raises
    AlignerInputError (curve not on the model, open), PathPlanningError (no safe path) or
    AlignerError (a failed registration given, or a module our checker rejects).

    Status ``needs_review`` with reason ``deviates_from_design`` when the loop is farther from
    the designed line than ``config.design_tolerance_mm`` somewhere (the spots are in the
    summary), ``bridged_gap`` when a missing stretch was bridged (its length in the summary).
    """
    if registration is not None and registration.status == "failed":
        raise AlignerError("registration failed: no program is written for a failed job")
    if not info.job_id.strip():
        raise AlignerInputError("job_id", "must not be empty")
    watch = Stopwatch()
    toolpath = plan_toolpath(model, curve_on_model, cell, config, directions)
    watch.lap("path")
    arm = _arm_plan(toolpath, cell)
    toolpath = _with_arm(toolpath, arm)
    watch.lap("robot")
    name = module_name_for(info.job_id, cell)
    modules = toolpath_modules(
        toolpath,
        cell,
        name,
        _header(info, cell, toolpath, registration, arm),
        arm.solution.confdata,
        arm.solution.joints_deg[0],
    )
    module_lines = []
    for module in modules:
        try:
            checked = check_module(
                module.text,
                max_line_length=cell.controller.max_line_length,
                max_identifier_length=cell.controller.max_identifier_length,
            )
        except RapidSyntaxError as exc:  # a bug in the writer: never hand out such a module
            raise AlignerError(
                f"generated module {module.name} fails the RAPID check: {exc}"
            ) from exc
        module_lines.append(checked.n_lines)
    watch.lap("post")
    model_obj = model.model if isinstance(model, Surface) else model
    _, design_reasons, review_lines = design_verdict(toolpath.summary)
    summary: dict[str, Any] = dict(toolpath.summary)
    summary["robot"] = arm.summary(cell)
    # The path's verdict: every source of doubt adds a reason; any reason means review.
    review: list[str] = list(design_reasons)
    review += _robot_reasons(arm)
    review += _spacing_reasons(summary, config)
    reasons = tuple(review)
    status: PathStatus = "needs_review" if reasons else "ok"
    summary.update(
        {
            "status": status,
            "reasons": list(reasons),
            "review": review_lines,
            "modules": [m.filename for m in modules],
            "module_lines": module_lines,
            "cell": cell.name,
            "mounting": cell.mounting,
            "controller": cell.controller.name,
        }
    )
    csv_bytes, table = _path_tables(toolpath)
    for target, q, conf in zip(
        table["targets"],
        np.asarray(arm.solution.joints_deg, float).tolist(),
        np.asarray(arm.solution.confdata).tolist(),
        strict=True,
    ):
        target["joints_deg"] = [round(v, 4) for v in q]
        target["robconf"] = [int(c) for c in conf]
    path_json = {"summary": summary, "module": name, **table}
    artifacts = [Artifact(m.filename, "text/plain", m.text.encode("ascii")) for m in modules]
    artifacts += [
        Artifact("path.csv", "text/csv", csv_bytes),
        Artifact(
            "path.json",
            "application/json",
            # One line: the standard library's C encoder writes it (an indented text is
            # written in pure Python, most of this stage's "tables" time); keys sorted, so the
            # same path gives the same bytes.
            (json.dumps(path_json, sort_keys=True) + "\n").encode("ascii"),
        ),
        Artifact("joints.csv", "text/csv", joints_csv_bytes(arm.solution.joints_deg)),
    ]
    watch.lap("tables")
    artifacts += [
        Artifact("tool_frames.png", "image/png", tool_frames_png(toolpath, model_obj)),
        Artifact("joints.png", "image/png", _joints_picture(toolpath, arm, cell)),
    ]
    if registration is not None:  # coloured by the path's fit: it needs the path
        artifacts.append(registration_picture(model_obj, registration, toolpath))
    watch.lap("pictures")
    return PathResult(toolpath, modules, summary, tuple(artifacts), status, reasons, watch.timings)


def joints_csv_bytes(joints_deg: np.ndarray) -> bytes:
    """``target,j1,..,j6`` in degrees (4 decimals), one row per robtarget in program order."""
    rows = ["target,j1,j2,j3,j4,j5,j6"]
    for k, q in enumerate(np.asarray(joints_deg, dtype=np.float64)):
        rows.append(f"{k}," + ",".join(f"{v:.4f}" for v in q))
    return ("\n".join(rows) + "\n").encode("ascii")


def _arm_plan(toolpath: ToolPath, cell: CellProfile) -> ArmPlan:
    """The cell's arm on the path; an arm that cannot run it fails the path stage."""
    try:
        return plan_arm(toolpath, cell)
    except ArmReachError as exc:
        raise RobotReachError(str(exc), exc.target) from exc


def _with_arm(toolpath: ToolPath, arm: ArmPlan) -> ToolPath:
    """The path with the orientations the arm will run (turned about the tool axis; the axes,
    hence interference and the axis rate, are unchanged) and the frame figures redone."""
    rotations = arm.solution.rotations
    loop = [k for k, kd in enumerate(toolpath.kinds) if kd in ("plunge", "cut")]
    turns = turn_angles_deg(np.concatenate([rotations[loop], rotations[loop][:1]]))
    steps = np.linalg.norm(
        np.diff(np.vstack([toolpath.positions[loop], toolpath.positions[loop][:1]]), axis=0),
        axis=1,
    )
    summary = dict(toolpath.summary)
    summary["total_frame_turn_deg"] = float(turns.sum())
    summary["max_frame_turn_deg_per_mm"] = float((turns / np.maximum(steps, 1e-9)).max())
    summary["twist_mode"] = "robot"
    return dataclasses.replace(toolpath, quaternions=arm.quaternions, summary=summary)


def _robot_reasons(arm: ArmPlan) -> list[str]:
    return [] if arm.solution.within_margins else ["robot_margins"]


def _spacing_reasons(summary: Mapping[str, Any], config: ToolpathConfig) -> list[str]:
    # Thinning to the controller's spacing may not move the cut off the designed line by more
    # than the tolerance the design is held to.
    deviation = summary.get("max_programmed_deviation_mm", 0.0)
    return ["chord_error"] if deviation > config.design_tolerance_mm else []


def _joints_picture(toolpath: ToolPath, arm: ArmPlan, cell: CellProfile) -> bytes:
    s = arm.solution
    verdict = "within margins" if s.within_margins else "NEEDS REVIEW: " + "; ".join(s.problems[:2])
    return joints_png(
        s.joints_deg,
        arm.model.lower_deg,
        arm.model.upper_deg,
        cell.robot.limit_margin_deg,
        toolpath.kinds,
        f"{arm.model.name} ({cell.mounting}), cfx {int(s.confdata[0, 3])}, "
        f"min |J5| {s.min_abs_j5_deg:.1f}°: {verdict}",
    )
