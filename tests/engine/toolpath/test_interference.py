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


def test_the_occupancy_grid_grows_as_a_full_cube_dilation() -> None:
    from scipy.ndimage import binary_dilation

    from aligner_engine.toolpath.interference import _grown_by_one_cell

    rng = np.random.default_rng(3)
    for shape in ((1, 1, 1), (2, 5, 3), (7, 4, 9), (9, 9, 9)):
        occupied = rng.random(shape) < 0.05
        occupied[tuple(s - 1 for s in shape)] = True  # a corner: the border is free space
        expected = binary_dilation(occupied, np.ones((3, 3, 3), dtype=bool))
        assert (_grown_by_one_cell(occupied) == expected).all()
