"""Lead-in and lead-out: safe approach along the tool axis, plunge, overlap, retract."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

APPROACH = "approach"
PLUNGE = "plunge"
CUT = "cut"
OVERLAP = "overlap"
RETRACT = "retract"


@dataclass(frozen=True)
class LeadPlan:
    """Index into the loop poses for every target of the program, plus the out-of-surface
    offsets of the approach and retract targets.

    loop_index : (k,) int, the loop pose each target uses (approach / retract use the first /
        last cut pose's frame). kinds : (k,) the role of each target. lift_mm : (k,) distance
        out along the tool axis (approach_mm, retract_mm, 0 on the surface). start : the loop
        pose the cut starts and ends at.
    """

    loop_index: np.ndarray
    kinds: tuple[str, ...]
    lift_mm: np.ndarray
    start: int = 0


def overlap_steps(spacing_mm: float, overlap_mm: float) -> int:
    """Loop steps the cut runs on past its start (``overlap_mm`` rounded up to whole steps):
    the retract is above pose start + this (mod n)."""
    return int(np.ceil(overlap_mm / spacing_mm - 1e-9))


def plan_leads(
    n_loop: int,
    spacing_mm: float,
    overlap_mm: float,
    approach_mm: float,
    retract_mm: float,
    start: int = 0,
) -> LeadPlan:
    """Approach point above pose ``start``, plunge to it, cut once round the loop from there,
    cut on past the start for ``overlap_mm`` (rounded up to whole steps), retract above the
    last pose. Loop indices are taken mod n_loop."""
    n_over = overlap_steps(spacing_mm, overlap_mm)
    steps = [0, 0, *range(1, n_loop), *range(0, n_over + 1)]
    steps.append(steps[-1])
    kinds = [APPROACH, PLUNGE] + [CUT] * (n_loop - 1) + [OVERLAP] * (n_over + 1) + [RETRACT]
    lift = np.zeros(len(steps))
    lift[0] = approach_mm
    lift[-1] = retract_mm
    idx = (start + np.asarray(steps, dtype=np.int64)) % n_loop
    return LeadPlan(idx, tuple(kinds), lift, start % n_loop)
