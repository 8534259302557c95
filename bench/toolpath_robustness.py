"""Benchmark: the path stage on trim lines as factories send them, over the 8 real scans.

Lines come from ``tests/factory_lines.py`` (made independently of the engine's case
generator: iso-distance contours round the teeth by marching, lightly smoothed on the
surface), in kinds: smooth (smoothed as the generator does), scalloped (as marched),
jittery (σ 0.05 mm), uneven (runs of points dropped, steps up to 5.5 mm), outliers (2 %),
missing 5/10/15 % (one stretch removed), and combinations. Per kind: the share that gets a
module, status counts, deviation from the design (max and p95 over the lines: reported by the
planner against the sent points, and the true one against the design line before damage —
for uneven lines the true design between sent points is unknown to anyone, so that column
measures the decimation, not us), the bridge error (largest distance of the true removed
stretch from the bridged loop), and whether any ``ok`` exceeds the tolerance.

Then the time of path + post for an 826-point line per scan, compared with bench/toolpath.py's
measurement (the generator's line) in the same run. With ``--generator-seeds K``, also the
engine's own case generator over the scans × seeds 0..K-1: status counts, the failures' first
words, and how many cuts start elsewhere than the sent line's first point (its approach or
retract would run into the model there).

    .venv/bin/python bench/toolpath_robustness.py [--scans N] [--kinds a,b] [--repeat R]
        [--generator-seeds K]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.common.threads import use_one_openmp_thread  # noqa: E402

use_one_openmp_thread()  # as the CLI and the worker run the engine

from aligner_engine.cases import CaseSpec, load_scan, make_case  # noqa: E402
from aligner_engine.cell import CellProfile  # noqa: E402
from aligner_engine.errors import AlignerError  # noqa: E402
from aligner_engine.pipeline import ProgramInfo, design_verdict  # noqa: E402
from aligner_engine.toolpath import ToolpathConfig, plan_toolpath  # noqa: E402
from aligner_engine.toolpath.design import DesignConfig  # noqa: E402
from aligner_engine.toolpath.smoothing import resample_closed  # noqa: E402
from aligner_engine.toolpath.surface import Surface  # noqa: E402
from bench.toolpath import post  # noqa: E402
from tests.factory_lines import FactoryLineSpec, factory_line  # noqa: E402

DENTAL = REPO.parent / "shared" / "data" / "dental"
N_CURVE_POINTS = 826
TARGET_S = 0.1

KINDS: dict[str, FactoryLineSpec] = {
    "smooth": FactoryLineSpec(smoothing_steps=4),
    "scalloped": FactoryLineSpec(smoothing_steps=0, offset_mm=0.7),
    "jittery": FactoryLineSpec(jitter_mm=0.05),
    "uneven": FactoryLineSpec(uneven=0.3),
    "outliers": FactoryLineSpec(outlier_fraction=0.02),
    "missing5": FactoryLineSpec(missing_fraction=0.05),
    "missing10": FactoryLineSpec(missing_fraction=0.10),
    "missing15": FactoryLineSpec(missing_fraction=0.15),
    "scallop+jitter+outliers": FactoryLineSpec(
        smoothing_steps=0, offset_mm=0.7, jitter_mm=0.05, outlier_fraction=0.02
    ),
    "all": FactoryLineSpec(jitter_mm=0.05, uneven=0.3, outlier_fraction=0.02, missing_fraction=0.1),
}


def _resampled_826(line: np.ndarray) -> np.ndarray:
    return resample_closed(line, float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum()) / 826)


def run_kind(
    kind: str,
    spec: FactoryLineSpec,
    scans: list[Path],
    surfaces: dict[str, Surface],
    cell: CellProfile,
    cfg: ToolpathConfig,
):
    rows: list[dict[str, Any]] = []
    for i, scan in enumerate(scans):
        fl = factory_line(scan, dataclasses.replace(spec, seed=100 + i))
        row: dict[str, Any] = {"scan": scan.stem, "n": len(fl.curve)}
        try:
            path = plan_toolpath(surfaces[scan.stem], fl.curve_on_model, cell, cfg)
        except AlignerError as exc:
            row.update(status="failed", error=str(exc))
            rows.append(row)
            continue
        status, reasons, _ = design_verdict(path.summary)
        s = path.summary
        row["cycle_s"] = s["cycle_time_s"]
        dense = resample_closed(path.loop_points, 0.02)
        tree = cKDTree(dense)
        true = tree.query(fl.line_on_model)[0]
        bridge_err = float(tree.query(fl.removed)[0].max()) if len(fl.removed) else np.nan
        found = path.fit.outliers
        row.update(
            status=status,
            reasons=reasons,
            dev_max=s["deviation_max_mm"],
            dev_p95=s["deviation_p95_mm"],
            plan_max=s["planned_deviation_max_mm"],
            plan_p95=s["planned_deviation_p95_mm"],
            true_max=float(true.max()),
            true_p95=float(np.percentile(true, 95)),
            bridge_err=bridge_err,
            bridged=s["bridged_length_mm"],
            outliers_found=int((found & ~fl.inlier).sum()),
            outliers_sent=int((~fl.inlier).sum()),
            good_dropped=int((found & fl.inlier).sum()),
            ok_beyond=status == "ok" and s["deviation_max_mm"] > cfg.design_tolerance_mm,
        )
        rows.append(row)
    return rows


def summarise(kind: str, rows: list[dict[str, Any]]) -> str:
    got = [r for r in rows if r["status"] != "failed"]
    counts = {k: sum(r["status"] == k for r in rows) for k in ("ok", "needs_review", "failed")}

    def agg(key: str, fn: Any) -> str:
        vals = [r[key] for r in got if np.isfinite(r[key])]
        return f"{fn(vals):.3f}" if vals else "-"

    out_s = sum(r.get("outliers_sent", 0) for r in got)
    out_f = sum(r.get("outliers_found", 0) for r in got)
    good = sum(r.get("good_dropped", 0) for r in got)
    return (
        f"{kind:<25}{len(got)}/{len(rows):<4}{counts['ok']:>4}{counts['needs_review']:>6}"
        f"{counts['failed']:>6}{agg('dev_max', max):>9}{agg('dev_p95', statistics.median):>9}"
        f"{agg('dev_p95', max):>9}{agg('plan_max', max):>9}{agg('plan_p95', statistics.median):>9}"
        f"{agg('plan_p95', max):>9}"
        f"{agg('true_max', max):>9}{agg('true_p95', statistics.median):>9}"
        f"{agg('bridge_err', max):>9}{f'{out_f}/{out_s}':>9}{good:>6}"
        f"{sum(bool(r.get('ok_beyond')) for r in rows):>7}"
        f"{sum(r.get('cycle_s', 0.0) for r in got):>9.1f}"
    )


def timing(scans: list[Path], surfaces: dict[str, Surface], repeat: int, cell: CellProfile) -> None:
    print(f"\npath + post, {N_CURVE_POINTS}-point line, best of {repeat}, target {TARGET_S} s")
    print(f"{'scan':<18}{'factory s':>10}{'generator s':>12}{'ratio':>7}")
    ours, base = [], []
    for i, scan in enumerate(scans):
        surface = surfaces[scan.stem]
        fl = factory_line(scan, FactoryLineSpec(jitter_mm=0.03, seed=100 + i))
        line = _resampled_826(fl.curve_on_model)
        mesh, labels = load_scan(scan)
        gen = make_case(mesh, labels, CaseSpec(seed=i, n_curve_points=N_CURVE_POINTS,
                                               n_model_points=1000)).curve_on_model  # fmt: skip

        def once(curve: np.ndarray, surface: Surface = surface) -> float:
            best = float("inf")
            for _ in range(repeat):
                t0 = time.perf_counter()
                post(plan_toolpath(surface, curve, cell), cell)
                best = min(best, time.perf_counter() - t0)
            return best

        a, b = once(line), once(gen)
        ours.append(a)
        base.append(b)
        print(f"{scan.stem:<18}{a:>10.3f}{b:>12.3f}{a / b:>7.2f}")
    print(
        f"median: factory line {statistics.median(ours):.3f} s, generator line "
        f"{statistics.median(base):.3f} s (bench/toolpath.py's case), ratio "
        f"{statistics.median(ours) / statistics.median(base):.2f}; "
        f"{sum(t <= TARGET_S for t in ours)}/{len(ours)} within {TARGET_S} s"
    )


def generator_survey(scans: list[Path], surfaces: dict[str, Surface], seeds: int) -> None:
    cell = CellProfile()
    counts: dict[str, int] = {"ok": 0, "needs_review": 0, "failed": 0}
    errors: dict[str, int] = {}
    moved = 0
    for scan in scans:
        mesh, labels = load_scan(scan)
        for seed in range(seeds):
            curve = make_case(mesh, labels, CaseSpec(seed=seed), name=scan.stem).curve_on_model
            try:
                path = plan_toolpath(surfaces[scan.stem], curve, cell)
            except AlignerError as exc:
                counts["failed"] += 1
                key = str(exc).split(":")[0][:70]
                errors[key] = errors.get(key, 0) + 1
                continue
            counts[design_verdict(path.summary)[0]] += 1
            moved += path.summary["start_loop_index"] != 0
    total = sum(counts.values())
    print(f"\ngenerator's lines, {len(scans)} scans x seeds 0..{seeds - 1}: {total} lines,"
          f" {counts}; cut starts moved {moved}; failures {errors or 'none'}")  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--scans", type=int, default=8)
    parser.add_argument("--kinds", default=",".join(KINDS))
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--verbose", action="store_true", help="one row per line too")
    parser.add_argument("--generator-seeds", type=int, default=0, help="the generator's lines too")
    parser.add_argument(
        "--chord-tolerance", type=float, help="the cell's chord tolerance, mm (default cell's)"
    )
    parser.add_argument(
        "--interval", type=float, help="the controller's min target interval, s (default cell's)"
    )
    parser.add_argument(
        "--no-straddle", action="store_true", help="every target and loop point on the line"
    )
    args = parser.parse_args()
    scans = sorted(DENTAL.glob("iosseg_*_*.ply"))[: args.scans]
    if not scans:
        print(f"no scans in {DENTAL}", file=sys.stderr)
        return 1
    surfaces = {s.stem: Surface(load_scan(s)[0]) for s in scans}
    cell = CellProfile()
    if args.chord_tolerance is not None:
        cell = dataclasses.replace(
            cell, process=dataclasses.replace(cell.process, chord_tolerance_mm=args.chord_tolerance)
        )
    if args.interval is not None:
        controller = dataclasses.replace(cell.controller, min_target_interval_s=args.interval)
        cell = dataclasses.replace(cell, controller=controller)
    config = ToolpathConfig(
        design=DesignConfig(straddle_loop=not args.no_straddle),
        straddle_line=not args.no_straddle,
    )
    _ = ProgramInfo  # the same planner plan_and_post calls; verdict by pipeline.design_verdict
    print(
        f"tolerance {config.design_tolerance_mm} mm; {len(scans)} scans per kind; chord"
        f" tolerance {cell.process.chord_tolerance_mm} mm, min target interval"
        f" {cell.controller.min_target_interval_s} s; moves "
        + ("on the planned line" if args.no_straddle else "straddling the planned line")
    )
    header = (
        f"{'kind':<25}{'path':<6}{'ok':>4}{'review':>6}{'failed':>6}{'dev max':>9}"
        f"{'dev p95':>9}{'p95 max':>9}{'pl max':>9}{'pl p95':>9}{'pl p95 ^':>9}{'true max':>9}"
        f"{'true p95':>9}{'bridge':>9}{'outl':>9}"
        f"{'good-':>6}"
        f"{'ok>tol':>7}"
        f"{'cycle s':>9}"
    )
    print(header)
    print("-" * len(header))
    for kind in args.kinds.split(","):
        rows = run_kind(kind, KINDS[kind], scans, surfaces, cell, config)
        print(summarise(kind, rows), flush=True)
        if args.verbose:
            for r in rows:
                print(
                    "   ", {k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()}
                )
    print("-" * len(header))
    print(
        "dev: deviation of the sent points from the programmed cut (after thinning to the"
        " controller's spacing; the verdict's), max over lines, median and max of the p95s;"
        " pl: the same from the planned loop before thinning;"
        " true: from the design line before damage; bridge: largest distance of the removed"
        " stretch from the loop; outl: outliers found/sent; good-: good points dropped;"
        " cycle s: the cuts' estimated cycle times, summed over the lines"
    )
    if args.generator_seeds > 0:
        generator_survey(scans, surfaces, args.generator_seeds)
    if args.repeat > 0:
        timing(scans, surfaces, args.repeat, cell)
    return 0


if __name__ == "__main__":
    sys.exit(main())
