"""Cycle-time estimate of one trimming program.

Constant speed on every segment (the controller's acceleration and corner zones are ignored,
so this is slightly optimistic on the loop), plus the spindle spin-up wait. The move from
wherever the robot stands to the approach point is not included (it depends on the cell's
previous position); see docs/toolpath_and_rapid.md.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CycleTime:
    """Seconds per phase and in total."""

    spin_up_s: float
    plunge_s: float
    cut_s: float
    retract_s: float

    @property
    def total_s(self) -> float:
        return self.spin_up_s + self.plunge_s + self.cut_s + self.retract_s


def estimate_cycle_time(
    cut_length_mm: float,
    feed_mm_s: float,
    approach_mm: float,
    plunge_speed_mm_s: float,
    retract_mm: float,
    retract_speed_mm_s: float,
    spin_up_s: float,
) -> CycleTime:
    """cut_length_mm : loop plus overlap; the plunge runs approach_mm at the plunge speed."""
    return CycleTime(
        spin_up_s=spin_up_s,
        plunge_s=approach_mm / plunge_speed_mm_s,
        cut_s=cut_length_mm / feed_mm_s,
        retract_s=retract_mm / retract_speed_mm_s,
    )
