"""`aligner cases make`: a realistic registration case with ground truth from a labelled scan.

Writes ``DIR/model.ply`` (the scan mesh, or with ``--cloud`` the dense upsampled point cloud),
``DIR/curve.csv`` (the trim line in its own frame: the registration input),
``DIR/truth.json`` (``T_model_curve_true``, the spec, the scan, the inlier mask) and
``DIR/curve_on_model.csv`` (the clean trim line on the model, before damage), then prints the
paths. Only the standard library is imported here; the engine is imported by the handler.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from aligner_cli.main import EXIT_BAD_INPUT, EXIT_OK


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    cases = subparsers.add_parser("cases", help="generate test cases from labelled scans")
    sub = cases.add_subparsers(dest="cases_command", metavar="SUBCOMMAND", required=True)
    make = sub.add_parser(
        "make",
        help="make a case (model, curve in its own frame, ground truth) from a labelled scan",
        description="Trace a realistic trim line on SCAN.ply (labels from SCAN_labels.json), "
        "move it by a random rigid transform, optionally damage it, and write the case.",
    )
    make.add_argument("scan", type=Path, help="a labelled scan: SCAN.ply next to SCAN_labels.json")
    make.add_argument("--out", type=Path, required=True, help="output folder")
    make.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    make.add_argument("--noise", type=float, default=0.0, metavar="MM", help="noise sigma, mm")
    make.add_argument(
        "--missing", type=float, default=0.0, metavar="FRAC", help="missing stretch, 0..0.5"
    )
    make.add_argument(
        "--outliers", type=float, default=0.0, metavar="FRAC", help="outlier fraction, 0..0.5"
    )
    make.add_argument("--offset", type=float, default=None, metavar="MM", help="gum offset, mm")
    make.add_argument(
        "--scallop",
        type=float,
        default=0.0,
        metavar="MM",
        help="V cusps of this depth towards the teeth between every two teeth (1-2 mm usual)",
    )
    make.add_argument(
        "--jitter", type=float, default=None, metavar="MM", help="export jitter sigma (= --noise)"
    )
    make.add_argument(
        "--uneven",
        type=float,
        default=0.0,
        metavar="FRAC",
        help="share of points dropped in runs (uneven spacing, steps up to 5.5 mm)",
    )
    make.add_argument(
        "--border-gap",
        type=float,
        default=0.0,
        metavar="MM",
        help="remove this much of the line where it is nearest the scan border (open line)",
    )
    make.add_argument("--curve-points", type=int, default=None, metavar="N")
    make.add_argument("--model-points", type=int, default=None, metavar="N")
    kind = make.add_mutually_exclusive_group()
    kind.add_argument(
        "--cloud",
        dest="cloud",
        action="store_true",
        help="write the dense upsampled point cloud as model.ply",
    )
    kind.add_argument(
        "--mesh", dest="cloud", action="store_false", help="write the scan mesh (default)"
    )
    make.set_defaults(handler=cmd_make, cloud=False)

    plot = sub.add_parser(
        "plot",
        help="draw the trim line on labelled scans into a PNG, for looking at",
        description="Trace the trim line of each case (as `cases make` would) and draw it on "
        "its scan: occlusal and front views; red dots are line points on tooth faces.",
    )
    plot.add_argument("scans", type=Path, nargs="+", help="labelled scans (SCAN.ply)")
    plot.add_argument("--out", type=Path, required=True, help="the PNG to write")
    plot.add_argument("--seed", type=int, default=0, help="seed of the first scan's case")
    plot.add_argument("--offset", type=float, default=None, metavar="MM", help="gum offset, mm")
    plot.set_defaults(handler=cmd_plot)


def cmd_make(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from aligner_engine import __version__
    from aligner_engine.cases import CaseSpec, load_scan, make_case
    from aligner_engine.errors import AlignerInputError
    from aligner_engine.io import (
        sha256_file,
        write_curve_csv,
        write_json,
        write_mesh_ply,
        write_point_cloud_ply,
    )

    try:
        mesh, labels = load_scan(args.scan)
        spec = CaseSpec(
            seed=args.seed,
            n_curve_points=args.curve_points,
            n_model_points=args.model_points,
            gum_offset_mm=args.offset,
            noise_sigma_mm=args.jitter if args.jitter is not None else args.noise,
            missing_fraction=args.missing,
            outlier_fraction=args.outliers,
            scallop_depth_mm=args.scallop,
            uneven_fraction=args.uneven,
            border_gap_mm=args.border_gap,
        )
        case = make_case(mesh, labels, spec, name=f"{args.scan.stem}-seed{args.seed}")
    except AlignerInputError as exc:
        print(f"aligner: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT

    out: Path = args.out
    model_path, curve_path, truth_path = out / "model.ply", out / "curve.csv", out / "truth.json"
    model = case.model_cloud if args.cloud else case.mesh
    if args.cloud:
        write_point_cloud_ply(model_path, model.points, model.normals)
    else:
        assert model.triangles is not None
        write_mesh_ply(model_path, model.points, model.triangles, model.normals)
    write_curve_csv(curve_path, case.curve)
    write_curve_csv(out / "curve_on_model.csv", case.curve_on_model)
    write_json(
        truth_path,
        {
            "case": case.name,
            "scan": args.scan.name,
            "scan_sha256": sha256_file(args.scan),
            "model": "cloud" if args.cloud else "mesh",
            "model_points": len(model.points),
            "model_name": model.name,
            "curve_points": len(case.curve),
            "gum_offset_mm": case.gum_offset_mm,
            "spec": asdict(case.spec),
            "T_model_curve_true": case.T_model_curve_true.tolist(),
            "inlier_mask": case.inlier_mask.tolist(),
            "engine_version": __version__,
        },
    )
    for path in (model_path, curve_path, truth_path, out / "curve_on_model.csv"):
        print(path)
    return EXIT_OK


def cmd_plot(args: argparse.Namespace) -> int:
    from aligner_engine.cases import CaseSpec, load_scan, make_case, render_trim_lines
    from aligner_engine.errors import AlignerInputError
    from aligner_engine.io import write_bytes

    drawn = []
    try:
        for k, scan in enumerate(args.scans):
            mesh, labels = load_scan(scan)
            # the smallest allowed model sample: only the line is drawn
            spec = CaseSpec(seed=args.seed + k, gum_offset_mm=args.offset, n_model_points=1000)
            case = make_case(mesh, labels, spec)
            title = f"{scan.stem} seed {spec.seed}, offset {case.gum_offset_mm:.2f} mm"
            drawn.append((title, mesh, labels, case.curve_on_model))
    except AlignerInputError as exc:
        print(f"aligner: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    write_bytes(args.out, render_trim_lines(drawn))
    print(args.out)
    return EXIT_OK
