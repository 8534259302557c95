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
        out along the tool axis (approach_mm, retract_mm, 0 on the surface).
    """

    loop_index: np.ndarray
    kinds: tuple[str, ...]
    lift_mm: np.ndarray


def plan_leads(
    n_loop: int, spacing_mm: float, overlap_mm: float, approach_mm: float, retract_mm: float
) -> LeadPlan:
    """Approach point above pose 0, plunge to pose 0, cut 1..n-1, cut on past the start for
    ``overlap_mm`` (rounded up to whole steps), retract above the last pose."""
    n_over = int(np.ceil(overlap_mm / spacing_mm - 1e-9))
    cut = list(range(1, n_loop))
    over = [i % n_loop for i in range(0, n_over + 1)] if n_over > 0 else [0]
    idx = [0, 0, *cut, *over]
    kinds = [APPROACH, PLUNGE] + [CUT] * len(cut) + [OVERLAP] * len(over)
    last = idx[-1]
    idx.append(last)
    kinds.append(RETRACT)
    lift = np.zeros(len(idx))
    lift[0] = approach_mm
    lift[-1] = retract_mm
    return LeadPlan(np.asarray(idx, dtype=np.int64), tuple(kinds), lift)
