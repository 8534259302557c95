"""The interference check's point sets."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from aligner_engine.toolpath import interference
from aligner_engine.toolpath.interference import PointSet, ToolShape, interfering_points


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

    from aligner_engine.toolpath.interference import _grown

    rng = np.random.default_rng(3)
    for cells in (1, 2, 3):
        cube = np.ones((2 * cells + 1,) * 3, dtype=bool)
        for shape in ((1, 1, 1), (2, 5, 3), (7, 4, 9), (9, 9, 9)):
            occupied = rng.random(shape) < 0.05
            occupied[tuple(s - 1 for s in shape)] = True  # a corner: the border is free space
            expected = binary_dilation(occupied, cube)
            assert (_grown(occupied, cells) == expected).all()


def _kerf_ball_points(
    rng: np.random.Generator, offsets: np.ndarray, normals: np.ndarray, ball: float, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """n random points (n, 3) of each ball (k, 3) about its offset, the balls' extremes among
    them: its farthest point from the origin and the rim where the plane x·n = 0.5 cuts it."""
    u = rng.normal(size=(len(offsets), n, 3))
    u *= (rng.uniform(0, 1, (len(offsets), n, 1)) ** (1 / 3)) / np.linalg.norm(u, axis=2)[..., None]
    far = offsets / np.linalg.norm(offsets, axis=1)[:, None]
    u[:, 0] = far
    # rim points: on the ball's sphere and in the plane
    up = np.einsum("ij,ij->i", offsets, normals)
    h = np.clip(0.5 - up, -ball, ball) / ball
    side = np.cross(normals, rng.normal(size=(len(offsets), 3)))
    side /= np.linalg.norm(side, axis=1)[:, None]
    u[:, 1] = h[:, None] * normals + np.sqrt(1 - h**2)[:, None] * side
    pts = offsets[:, None] + ball * u
    return pts, np.einsum("ikj,ij->ik", pts, normals)


def test_a_ball_said_to_hold_only_kerf_holds_no_point_that_can_interfere() -> None:
    rng = np.random.default_rng(7)
    ball, margin, kerf = 1.65, 0.5, 2.75
    offsets = rng.uniform(-4.5, 4.5, (4000, 3))
    normals = rng.normal(size=(4000, 3))
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    useful = interference._may_hold_interference(offsets, normals, ball, margin, kerf)
    pts, rise = _kerf_ball_points(rng, offsets[~useful], normals[~useful], ball, 400)
    dist = np.linalg.norm(pts, axis=2)
    assert not ((rise > margin) & (dist > kerf)).any()  # conservative
    assert 0.1 * len(offsets) < (~useful).sum()  # and it does skip balls


def test_skipping_balls_changes_nothing_of_the_interference(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # A wavy sheet of points with the tool at random poses about it, tilted: what is found,
    # how deep and on which side (summed point by point) is what querying every ball finds.
    rng = np.random.default_rng(11)
    xy = rng.uniform(-12, 12, (20000, 2))
    points = np.column_stack([xy, 1.5 * np.sin(xy[:, 0] / 2) * np.cos(xy[:, 1] / 3)])
    fine, coarse = PointSet(points, cKDTree(points)), PointSet(points[::4], cKDTree(points[::4]))
    n = 600
    cut = np.column_stack([rng.uniform(-8, 8, (n, 2)), np.zeros(n)])
    cut[:, 2] = 1.5 * np.sin(cut[:, 0] / 2) * np.cos(cut[:, 1] / 3)
    normals = np.tile([0.0, 0.0, 1.0], (n, 1)) + rng.normal(0, 0.3, (n, 3))
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    axes = normals + rng.normal(0, 0.4, (n, 3))
    axes /= np.linalg.norm(axes, axis=1)[:, None]
    tips = cut + rng.normal(0, 0.8, (n, 3)) - 1.0 * axes
    shape = ToolShape.from_cutter(1.5, 2.0, 8.0, 20.0, 0.75)
    args = ((fine, coarse), tips, axes, cut, normals, shape, 0.5, 2.75)
    got = interfering_points(*args)
    monkeypatch.setattr(
        interference, "_may_hold_interference", lambda offsets, *_: np.ones(len(offsets), bool)
    )
    every = interfering_points(*args)
    assert got[0].any() and not got[0].all()
    for ours, theirs in zip(got, every, strict=True):
        assert np.array_equal(ours, theirs)
