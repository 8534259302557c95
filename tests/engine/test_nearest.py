"""Nearest points on point sets, segments and closed polylines, against brute force."""

from __future__ import annotations

import numpy as np

from aligner_engine.nearest import (
    distance_to_closed,
    largest_nearest_distance,
    nearest,
    segment_distance,
)
from aligner_engine.toolpath.smoothing import densify_closed


def brute_distance_to_closed(query: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    a, b = vertices, np.roll(vertices, -1, axis=0)
    return np.asarray(segment_distance(query[:, None, :], a[None], b[None]).min(axis=1))


def wavy_loop(n: int = 400) -> np.ndarray:
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    r = 20 + 0.8 * np.sin(14 * t)  # scallops about 4.5 mm apart
    return np.column_stack([r * np.cos(t), 0.8 * r * np.sin(t), 0.5 * np.sin(3 * t)])


def test_nearest_agrees_with_brute_force() -> None:
    rng = np.random.default_rng(0)
    reference, query = rng.normal(size=(500, 3)), rng.normal(size=(200, 3))
    distance, index = nearest(reference, query)
    all_d = np.linalg.norm(query[:, None] - reference[None], axis=2)
    assert np.allclose(distance, all_d.min(axis=1))
    assert (index == all_d.argmin(axis=1)).all()


def test_the_distance_to_a_closed_polyline_is_its_closest_segments() -> None:
    rng = np.random.default_rng(1)
    loop = wavy_loop()
    query = loop[rng.integers(0, len(loop), 300)] + rng.normal(0.0, 0.3, (300, 3))
    exact = brute_distance_to_closed(query, loop)
    assert np.allclose(distance_to_closed(query, loop), exact, atol=1e-12)
    # from the vertices alone, a point off a long segment's middle is overestimated
    assert (nearest(loop, query)[0] >= exact - 1e-12).all()
    assert (nearest(loop, query)[0] > exact + 1e-3).any()


def test_densifying_keeps_every_vertex_and_the_shape() -> None:
    loop = wavy_loop(60)  # segments about 2 mm
    dense = densify_closed(loop, 0.25)
    steps = np.linalg.norm(np.diff(np.vstack([dense, dense[:1]]), axis=0), axis=1)
    assert steps.max() <= 0.25 + 1e-9
    assert np.isin(loop, dense).all(axis=1).all()  # the corners stay (a resampling cuts them)
    assert brute_distance_to_closed(dense, loop).max() < 1e-9  # every point on the polyline
    only = densify_closed(loop, 0.25, np.arange(len(loop)) % 2 == 0)
    assert len(only) < 0.6 * len(dense)


def test_the_largest_distance_along_a_line_is_that_of_every_point() -> None:
    """Measured on every fifth point and, where the bound asks, the others: a sharp peak
    between two measured points (a spike of the line off the reference) is still found."""
    rng = np.random.default_rng(2)
    reference = densify_closed(wavy_loop(), 0.05)
    for spike_at in (3, 1234, 2001):
        line = densify_closed(wavy_loop() + rng.normal(0.0, 0.01, (400, 3)), 0.05)
        line[spike_at] += [0.0, 0.0, 0.4]  # one point, not on the first stride's grid
        every = float(nearest(reference, line)[0].max())
        assert largest_nearest_distance(reference, line) == every
        assert every > 0.39
