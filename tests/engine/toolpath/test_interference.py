"""The interference check's point sets."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from aligner_engine.toolpath.interference import PointSet


def test_may_hold_never_misses_a_ball_with_a_point_and_skips_far_ones() -> None:
    rng = np.random.default_rng(4)
    points = rng.uniform(-10, 10, (3000, 3)) * [1.0, 1.0, 0.1]  # a slab, like a surface
    pset = PointSet(points, cKDTree(points))
    centres = rng.uniform(-16, 16, (5000, 3))
    for radius in (0.8, 1.6, 4.1):
        holds = np.array([len(f) > 0 for f in pset.tree.query_ball_point(centres, radius)])
        may = pset.may_hold(centres, radius)
        assert may[holds].all()  # conservative
        assert (~may & ~holds).sum() > 0.5 * (~holds).sum()  # and it skips most empty ones
