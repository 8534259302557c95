"""Lead-in / lead-out targets around a closed loop."""

from __future__ import annotations

import numpy as np

from aligner_engine.toolpath.leads import (
    APPROACH,
    CUT,
    OVERLAP,
    PLUNGE,
    RETRACT,
    overlap_steps,
    plan_leads,
)


def test_from_pose_0_round_the_loop_and_past_the_start() -> None:
    leads = plan_leads(10, 0.5, 1.2, 10.0, 8.0)  # overlap: 1.2 mm = 3 steps rounded up
    assert overlap_steps(0.5, 1.2) == 3 and overlap_steps(0.5, 1.0) == 2
    assert leads.start == 0
    assert leads.loop_index.tolist() == [0, 0, *range(1, 10), 0, 1, 2, 3, 3]
    assert leads.kinds == (APPROACH, PLUNGE, *[CUT] * 9, *[OVERLAP] * 4, RETRACT)
    assert leads.lift_mm[0] == 10.0 and leads.lift_mm[-1] == 8.0
    assert (leads.lift_mm[1:-1] == 0).all()


def test_a_later_start_wraps_round_the_seam() -> None:
    leads = plan_leads(10, 0.5, 1.2, 10.0, 8.0, start=8)
    assert leads.start == 8
    assert leads.loop_index.tolist() == [8, 8, 9, *range(0, 8), 8, 9, 0, 1, 1]
    assert leads.kinds == plan_leads(10, 0.5, 1.2, 10.0, 8.0).kinds
    cut = leads.loop_index[[k for k, kd in enumerate(leads.kinds) if kd in (PLUNGE, CUT)]]
    assert sorted(cut.tolist()) == list(range(10))  # every pose once


def test_no_overlap_still_closes_the_loop() -> None:
    leads = plan_leads(6, 1.0, 0.0, 5.0, 5.0, start=2)
    assert leads.loop_index.tolist() == [2, 2, 3, 4, 5, 0, 1, 2, 2]
    assert leads.kinds[-2:] == (OVERLAP, RETRACT)
    assert np.array_equal(leads.lift_mm[[0, -1]], [5.0, 5.0])
