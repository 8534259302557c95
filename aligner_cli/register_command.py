"""`aligner register MODEL CURVE`: put the trim line on the model and say whether to trust it.

``--json`` prints the result as JSON on stdout; ``--out DIR`` writes ``DIR/result.json`` and
``DIR/registered_curve.csv``. Exit 0 ok, 3 needs_review, 4 failed, 2 bad input (one line on
stderr, nothing written). Only the standard library is imported here; the engine is imported
by the handler, so ``aligner --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from aligner_cli.main import EXIT_BAD_INPUT, EXIT_BY_STATUS, EXIT_ERROR


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "register",
        help="register a trim line (curve) to a dental model",
        description="Find T_model_curve that puts CURVE on MODEL, score it and decide whether "
        "it can be trusted. Exit 0 ok, 3 needs_review, 4 failed, 2 bad input.",
    )
    parser.add_argument("model", type=Path, help="model: STL, PLY, OBJ, PCD or XYZ (mm)")
    parser.add_argument("curve", type=Path, help="trim line: CSV/TXT/XYZ, JSON or PLY (mm)")
    parser.add_argument(
        "--method",
        choices=("robust", "paper"),
        default=None,
        help="robust (default) or the paper's PCA-ICP z-layer search",
    )
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="JSON or TOML file of RegistrationConfig fields (nested tables), e.g. "
        '{"search": {"n_starts": 12}}',
    )
    parser.add_argument("--out", type=Path, default=None, metavar="DIR", help="output folder")
    parser.add_argument("--json", action="store_true", help="print the result JSON on stdout")
    parser.set_defaults(handler=cmd_register, one_job=True)


def _read_config_file(path: Path) -> dict[str, Any]:
    """The fields in a JSON or TOML file; raises AlignerInputError naming the file."""
    import tomllib

    from aligner_engine.errors import AlignerInputError
    from aligner_engine.io import read_text

    text = read_text(path, "config", (".json", ".toml"))
    try:
        if path.suffix.lower() == ".toml":
            data: Any = tomllib.loads(text)
        else:
            data = json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        kind = "TOML" if path.suffix.lower() == ".toml" else "JSON"
        raise AlignerInputError(path.name, f"invalid {kind}: {exc}") from None
    if not isinstance(data, dict):
        raise AlignerInputError(path.name, "the config must be a table of fields")
    return data


def cmd_register(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    from aligner_engine.config import RegistrationConfig
    from aligner_engine.errors import AlignerInputError
    from aligner_engine.io import read_curve, read_model, write_curve_csv, write_json
    from aligner_engine.registration import register

    imported = time.perf_counter()
    try:
        fields = _read_config_file(args.config) if args.config is not None else {}
        if args.method is not None:
            fields = {**fields, "method": args.method}
        try:
            config = RegistrationConfig.from_dict(fields)
        except AlignerInputError as exc:
            if args.config is None:
                raise
            raise AlignerInputError(args.config.name, str(exc)) from None
        model = read_model(args.model)
        curve = read_curve(args.curve)
        loaded = time.perf_counter()
        result = register(model, curve, config)
    except AlignerInputError as exc:
        print(f"aligner: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    finished = time.perf_counter()

    out = result.to_dict()
    timings = {k: v for k, v in out["timings_s"].items() if k != "total"}
    timings.update(
        imports=imported - started,
        load=loaded - imported,
        register=finished - loaded,
        total=finished - started,
    )
    out["timings_s"] = timings
    if args.out is not None:
        try:
            args.out.mkdir(parents=True, exist_ok=True)
            write_curve_csv(args.out / "registered_curve.csv", result.registered_curve)
            write_json(args.out / "result.json", out)
        except OSError as exc:
            print(f"aligner: error: {args.out}: cannot write the results ({exc})", file=sys.stderr)
            return EXIT_ERROR
    if args.json:
        print(json.dumps(out, allow_nan=False))
    else:
        s = result.scores
        reasons = f" ({', '.join(result.reasons)})" if result.reasons else ""
        print(f"status: {result.status}{reasons}")
        print(
            f"surface distance mm: mean {s.mean_mm:.4f}  p95 {s.p95_mm:.4f}  max {s.max_mm:.4f}"
            f"  inliers {100 * s.inlier_fraction:.1f}%"
        )
        print(f"method: {result.method}  time: {timings['total']:.2f} s")
        if args.out is not None:
            print(f"wrote {args.out / 'result.json'} and {args.out / 'registered_curve.csv'}")
    return EXIT_BY_STATUS[result.status]
