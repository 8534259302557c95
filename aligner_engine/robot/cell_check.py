"""Is a cell's layout able to run real arches? ``check_cell(cell, references)``.

A reference set is a few real arches: the trim line traced on each labelled scan (the case
generator's clean line, ``cases.trim_line_points``, gum offset 1.25 mm — the middle of the
generated cases' range — 600 points) and planned with the cell's own cutter and process.
Each is solved for the cell's arm like a job (``robot.arm.plan_arm``): feasible or not,
inside the margins or not, the smallest margin per axis and |J5|. ``aligner cells check``
prints the result.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aligner_engine.cell import CellProfile
from aligner_engine.errors import AlignerError
from aligner_engine.robot.arm import plan_arm
from aligner_engine.robot.catalogue import JOINT_NAMES
from aligner_engine.robot.redundancy import ArmReachError
from aligner_engine.toolpath.planner import ToolPath, plan_toolpath
from aligner_engine.toolpath.surface import Surface

REFERENCE_GUM_OFFSET_MM = 1.25
REFERENCE_POINTS = 600


@dataclass(frozen=True)
class ArchCheck:
    """One reference arch on the cell. margin_deg : (6,) smallest distance to a limit per axis
    (None when infeasible); problem : the first failing target and axis, or the first margin
    violation, or ''."""

    name: str
    feasible: bool
    within_margins: bool
    margin_deg: np.ndarray | None
    min_abs_j5_deg: float | None
    joint_limited_cycle_time_s: float | None
    problem: str


@dataclass(frozen=True)
class CellCheck:
    cell: str
    model: str
    arches: tuple[ArchCheck, ...]

    @property
    def feasible(self) -> bool:
        return all(a.feasible for a in self.arches)

    @property
    def within_margins(self) -> bool:
        return all(a.within_margins for a in self.arches)

    def min_margin_deg(self) -> dict[str, float] | None:
        """Smallest margin per axis over the feasible arches."""
        m = [a.margin_deg for a in self.arches if a.margin_deg is not None]
        if not m:
            return None
        low = np.min(np.vstack(m), axis=0)
        return {n: round(float(v), 2) for n, v in zip(JOINT_NAMES, low, strict=True)}

    def to_dict(self) -> dict[str, object]:
        j5 = [a.min_abs_j5_deg for a in self.arches if a.min_abs_j5_deg is not None]
        return {
            "cell": self.cell,
            "model": self.model,
            "feasible": self.feasible,
            "within_margins": self.within_margins,
            "min_margin_deg": self.min_margin_deg(),
            "min_abs_j5_deg": round(min(j5), 2) if j5 else None,
            "arches": [
                {
                    "name": a.name,
                    "feasible": a.feasible,
                    "within_margins": a.within_margins,
                    "min_margin_deg": None
                    if a.margin_deg is None
                    else {
                        n: round(float(v), 2)
                        for n, v in zip(JOINT_NAMES, a.margin_deg, strict=True)
                    },
                    "min_abs_j5_deg": None
                    if a.min_abs_j5_deg is None
                    else round(a.min_abs_j5_deg, 2),
                    "cycle_time_joint_limited_s": a.joint_limited_cycle_time_s,
                    "problem": a.problem,
                }
                for a in self.arches
            ],
        }


def reference_lines(scans: Sequence[str | Path]) -> list[tuple[str, Surface, np.ndarray]]:
    """(name, surface, trim line (n, 3)) for each labelled scan (SCAN.ply + SCAN_labels.json)."""
    from aligner_engine.cases import load_scan, trim_line_points

    out = []
    for path in scans:
        mesh, labels = load_scan(path)
        line = trim_line_points(mesh, labels, REFERENCE_GUM_OFFSET_MM, REFERENCE_POINTS)
        out.append((Path(path).stem, Surface(mesh), line))
    return out


def reference_paths(
    cell: CellProfile, lines: Sequence[tuple[str, Surface, np.ndarray]]
) -> list[tuple[str, ToolPath]]:
    """The reference lines planned for the cell (its cutter, offsets, spacing)."""
    return [(name, plan_toolpath(surface, line, cell)) for name, surface, line in lines]


def check_cell(cell: CellProfile, references: Sequence[tuple[str, ToolPath]]) -> CellCheck:
    """Solve every reference path for the cell's arm."""
    arches = []
    for name, path in references:
        try:
            arm = plan_arm(path, cell)
        except ArmReachError as exc:
            arches.append(ArchCheck(name, False, False, None, None, None, str(exc)))
            continue
        except AlignerError as exc:  # pragma: no cover - a bug, reported, not hidden
            arches.append(ArchCheck(name, False, False, None, None, None, str(exc)))
            continue
        s = arm.solution
        arches.append(
            ArchCheck(
                name,
                s.feasible,
                s.within_margins,
                s.margin_deg,
                s.min_abs_j5_deg,
                round(arm.joint_limited_cycle_time_s, 3),
                s.problems[0] if s.problems else "",
            )
        )
    return CellCheck(cell.name, cell.robot.model, tuple(arches))
