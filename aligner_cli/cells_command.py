"""`aligner cells check CELL SCAN.ply...`: can the cell's arm run real arches?

Traces the trim line on each labelled scan (reference arches), plans it with the cell and
solves it for the cell's arm; prints one line per arch and the smallest margin per axis
(``--json``: the whole report). Exit 0: every arch inside the margins; 3: every arch
feasible, some only inside the margins (a job like it would wait for review); 4: an arch the
arm cannot run; 2: bad input (cell or scan). Only the standard library is imported here.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from aligner_cli.main import EXIT_BAD_INPUT, EXIT_BY_STATUS


def add_check(cells_sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    check = cells_sub.add_parser(
        "check",
        help="check that the cell's arm reaches reference arches with margins",
        description="Solve the trim line of each labelled scan for the cell's robot. Exit 0 "
        "all within margins, 3 some only inside the margins, 4 some unreachable, 2 bad input.",
    )
    check.add_argument("cell", type=Path, help="cell profile TOML")
    check.add_argument(
        "scans", type=Path, nargs="+", help="labelled scans SCAN.ply (next to SCAN_labels.json)"
    )
    check.add_argument("--json", action="store_true", help="print the report as JSON")
    check.set_defaults(handler=cmd_cells_check)


def cmd_cells_check(args: argparse.Namespace) -> int:
    from aligner_engine.cell import load_cell_profile
    from aligner_engine.errors import AlignerInputError
    from aligner_engine.robot.cell_check import check_cell, reference_lines, reference_paths

    try:
        cell = load_cell_profile(args.cell)
        lines = reference_lines(args.scans)
        report = check_cell(cell, reference_paths(cell, lines))
    except AlignerInputError as exc:
        print(f"aligner: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    status = "ok" if report.within_margins else "needs_review" if report.feasible else "failed"
    if args.json:
        print(json.dumps({**report.to_dict(), "status": status}, indent=2, sort_keys=True))
    else:
        print(f"cell {report.cell}: {report.model}, {len(report.arches)} reference arches")
        for a in report.arches:
            verdict = "ok" if a.within_margins else "inside margins only" if a.feasible else "FAILS"
            parts = [f"{a.name}: {verdict}"]
            if a.margin_deg is not None and a.min_abs_j5_deg is not None:
                parts.append(
                    f"min margin {a.margin_deg.min():.1f}°, min |J5| {a.min_abs_j5_deg:.1f}°"
                )
            line = "  " + "  ".join(parts)
            print(f"{line} — {a.problem}" if a.problem else line)
        margins = report.min_margin_deg()
        if margins:
            print("smallest margin per axis: " + ", ".join(f"{k} {v}°" for k, v in margins.items()))
        print(f"status: {status}")
    return EXIT_BY_STATUS[status]
