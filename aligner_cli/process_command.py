"""`aligner process MODEL CURVE --out DIR`: registration, cutting path and RAPID post in one run.

Writes into DIR: the RAPID module(s) ``*.mod``, ``path.csv``, ``path.json``, ``joints.csv``
(the arm's joints per robtarget), the pictures (``registration.png``, ``zlayers.png``,
``tool_frames.png``, ``joints.png``), ``registered_curve.csv`` and, last, ``result.json``
(the registration result plus a ``path`` summary and the ``robot`` section). Prints the summary
JSON on stdout.

Exit codes (as ``aligner register``): 0 ok; 3 needs_review (the path and module are still
written, for the operator to review); 4 failed — registration failed (no module is written),
or no path for the registered curve: no safe pose (``result.json`` carries ``path.error`` and
the uncleared points), an arm that cannot run it (``robot.feasible`` false, the first target
and axis) or an unusable curve (a gap, not on the model); 2 bad input (model,
curve or cell file that cannot be read or registered; one line on stderr, nothing written);
1 the outputs cannot be written. Only the standard library is imported at module level.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from aligner_cli.main import EXIT_BAD_INPUT, EXIT_BY_STATUS, EXIT_ERROR


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "process",
        help="register a trim line, plan the cutting path and write the ABB RAPID module",
        description="Registration, tool path and RAPID post in one run. Exit 0 ok, "
        "3 needs_review, 4 failed (registration or path), 2 bad input.",
    )
    parser.add_argument("model", type=Path, help="model: STL, PLY, OBJ, PCD, XYZ or 3MF (mm)")
    parser.add_argument(
        "curve",
        type=Path,
        help="trim line: CSV/TXT/XYZ/PTS, JSON, PLY or OBJ polyline (mm); x,y,z,nx,ny,nz rows "
        "give a tool direction per point",
    )
    parser.add_argument(
        "--cell",
        type=Path,
        default=None,
        metavar="FILE",
        help="cell profile TOML (default: the paper's cell, examples/cells/default.toml)",
    )
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    parser.add_argument(
        "--job-id", default=None, help="job id (default: J + 12 hex of the curve's SHA-256)"
    )
    parser.add_argument("--order-id", default="", help="MES order id for the program header")
    parser.add_argument(
        "--created-at",
        default=None,
        help="ISO 8601 time for the program header (default: now, UTC); fixes the output",
    )
    parser.add_argument(
        "--method", choices=("robust", "paper"), default=None, help="registration method"
    )
    parser.set_defaults(handler=cmd_process, one_job=True)


def cmd_process(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    from aligner_engine import __version__
    from aligner_engine.cell import CellProfile, load_cell_profile
    from aligner_engine.config import RegistrationConfig
    from aligner_engine.errors import (
        AlignerError,
        AlignerInputError,
        PathPlanningError,
        RobotReachError,
    )
    from aligner_engine.io import (
        read_curve_directions,
        read_model,
        sha256_file,
        write_bytes,
        write_json,
    )
    from aligner_engine.pipeline import (
        ProgramInfo,
        directions_on_model,
        plan_and_post,
        registration_artifacts,
    )
    from aligner_engine.registration import register
    from aligner_engine.toolpath.planner import path_surface

    imported = time.perf_counter()
    try:
        cell = load_cell_profile(args.cell) if args.cell is not None else CellProfile()
        model = read_model(args.model)
        sent = read_curve_directions(args.curve)
        config = RegistrationConfig.from_dict({"method": args.method} if args.method else {})
    except AlignerInputError as exc:
        print(f"aligner: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    hashes = {"model": sha256_file(args.model), "curve": sha256_file(args.curve)}
    if args.cell is not None:
        hashes["cell"] = sha256_file(args.cell)
    job_id = args.job_id or f"J{hashes['curve'][:12]}"
    created_at = args.created_at or datetime.now(UTC).replace(microsecond=0).isoformat()
    info = ProgramInfo(job_id, args.order_id, created_at, hashes, __version__)
    loaded = time.perf_counter()

    try:
        result = register(model, sent.points, config)
    except AlignerInputError as exc:
        print(f"aligner: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    registered = time.perf_counter()
    out: dict[str, Any] = result.to_dict()
    timings = {k: v for k, v in result.timings_s.items() if k != "total"}
    out["job_id"] = job_id
    status, reasons = result.status, list(result.reasons)
    artifacts = []
    surface = None
    if result.status == "failed":
        out["path"] = {"error": "registration failed: no program written"}
    else:
        try:
            # One surface for the path and the z profile (each would build its own).
            surface = path_surface(model)
            path = plan_and_post(
                surface,
                result.registered_curve,
                cell,
                info,
                registration=result,
                directions=directions_on_model(sent.directions, result),
            )
        except PathPlanningError as exc:
            print(f"aligner: path planning failed: {exc}", file=sys.stderr)
            out["path"] = {"error": str(exc), "uncleared_points": list(exc.points)}
            if isinstance(exc, RobotReachError):
                out["robot"] = {
                    "model": cell.robot.model,
                    "base_frame": {
                        "xyz_mm": list(cell.robot.base_frame.xyz_mm),
                        "quat_wxyz": list(cell.robot.base_frame.quat_wxyz),
                    },
                    "feasible": False,
                    "reasons": [str(exc)],
                }
            status = "failed"
        except AlignerError as exc:
            # e.g. the registered curve has a gap (a partial trim line) or is not on the model:
            # the registration's outputs are still written, for the operator.
            print(f"aligner: error: {exc}", file=sys.stderr)
            out["path"] = {"error": str(exc)}
            status = "failed"
        else:
            out["path"] = dict(path.summary)
            out["robot"] = path.summary["robot"]
            artifacts = list(path.artifacts)
            timings.update(path.timings_s)
            if path.status == "needs_review" and status == "ok":
                status = "needs_review"
            reasons += list(path.reasons)
    # The job's verdict: the worse of the registration's and the path's.
    out["job_status"] = status
    out["job_reasons"] = reasons
    code = EXIT_BY_STATUS[status]
    planned = time.perf_counter()
    # The registration's own outputs, once: with a path its picture came from plan_and_post
    # (coloured by the path's fit).
    artifacts += registration_artifacts(
        model,
        result,
        surface=None if surface is None else surface.surface,
        picture=not artifacts,
    )
    timings["registration_pictures"] = time.perf_counter() - planned
    # Where the time went: the engine's steps, and the command's own (the total before the
    # writes: result.json is one of them).
    timings.update(
        imports=imported - started,
        load=loaded - imported,
        register=registered - loaded,
        path_and_pictures=time.perf_counter() - registered,
        total=time.perf_counter() - started,
    )
    out["timings_s"] = timings
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        for artifact in artifacts:
            write_bytes(args.out / artifact.name, artifact.data)
        write_json(args.out / "result.json", out)  # last: its presence means complete
    except OSError as exc:
        print(f"aligner: error: {args.out}: cannot write the results ({exc})", file=sys.stderr)
        return EXIT_ERROR
    summary = {
        "job_id": job_id,
        "status": status,
        "reasons": reasons,
        "scores": out["scores"],
        "path": out["path"],
        "outputs": sorted([a.name for a in artifacts] + ["result.json"]),
        "out_dir": str(args.out),
    }
    print(json.dumps(summary, indent=2, sort_keys=True, allow_nan=False))
    return code
