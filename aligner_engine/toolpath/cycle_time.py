"""Cycle-time estimate of one trimming program.

Every move at its programmed speed (the speed of the move ending at each target, slowed
where the controller's target interval asks for it; the controller's acceleration and corner
zones are ignored, so this is slightly optimistic), plus the spindle spin-up wait. The move
from wherever the robot stands to the approach point is not included (it depends on the
cell's previous position); see docs/toolpath_and_rapid.md. The arm's joint-limited time
(aligner_engine/robot/arm.py) times the same moves at the same speeds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aligner_engine.toolpath.leads import CUT, OVERLAP, PLUNGE, RETRACT


@dataclass(frozen=True)
class CycleTime:
    """Seconds per phase and in total; slowed_s : the part of cut_s spent beyond the feed
    where moves run slower than it (included in cut_s)."""

    spin_up_s: float
    plunge_s: float
    cut_s: float
    retract_s: float
    slowed_s: float = 0.0

    @property
    def total_s(self) -> float:
        return self.spin_up_s + self.plunge_s + self.cut_s + self.retract_s


def estimate_cycle_time(
    positions: np.ndarray,
    speed_mm_s: np.ndarray,
    kinds: tuple[str, ...],
    feed_mm_s: float,
    spin_up_s: float,
) -> CycleTime:
    """positions : (k, 3) the programmed targets in order; speed_mm_s : (k,) the speed of the
    move ending at each; kinds their roles. The plunge is the move ending at the plunge
    target, the cut every move ending at a cut or overlap target, the retract the move ending
    at the retract target."""
    d = np.zeros(len(positions))
    d[1:] = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    t = np.zeros(len(positions))
    t[1:] = d[1:] / speed_mm_s[1:]
    kind = np.asarray(kinds)
    cut = np.isin(kind, (CUT, OVERLAP))
    return CycleTime(
        spin_up_s=spin_up_s,
        plunge_s=float(t[kind == PLUNGE].sum()),
        cut_s=float(t[cut].sum()),
        retract_s=float(t[kind == RETRACT].sum()),
        slowed_s=float((t[cut] - d[cut] / feed_mm_s).sum()),
    )
