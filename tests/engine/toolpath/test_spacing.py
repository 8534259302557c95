"""Thinning the cutting targets to the controller's spacing: known geometry."""

from __future__ import annotations

import numpy as np

from aligner_engine.toolpath.spacing import thin_targets


def program(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """approach, plunge = points[0], cut through the rest, one overlap point, retract."""
    lift = np.array([0.0, 0.0, 10.0])
    cut = np.vstack([points, points[-1:]])
    positions = np.vstack([cut[:1] + lift, cut, cut[-1:] + lift])
    axes = np.tile([0.0, 0.0, 1.0], (len(positions), 1))
    kinds = ("approach", "plunge", *(["cut"] * (len(points) - 1)), "overlap", "retract")
    return positions, axes, kinds


def test_a_straight_line_keeps_its_ends_and_respects_the_spacing() -> None:
    line = np.column_stack([np.arange(0, 20.01, 0.5), np.zeros(41), np.zeros(41)])
    positions, axes, kinds = program(line)
    out = thin_targets(positions, axes, kinds, 0.88, 0.1, 1.0)
    kept = np.flatnonzero(out.keep)
    assert kept[0] == 0 and kept[1] == 1 and kept[-1] == len(positions) - 1
    steps = np.linalg.norm(np.diff(positions[kept[1:-1]], axis=0), axis=1)
    assert (steps[steps > 0] >= 0.88 - 1e-9).all()
    # Straight: the moves are as long as the window allows (8 mm), the error is zero.
    assert out.chord_error_mm.max() < 1e-12
    assert len(kept) < 10


def test_a_corner_keeps_its_apex_and_the_chord_error_is_reported() -> None:
    leg = np.arange(0, 5.01, 0.5)
    corner = np.vstack(
        [
            np.column_stack([leg, 0 * leg, 0 * leg]),
            np.column_stack([5 + 0 * leg[1:], leg[1:], 0 * leg[1:]]),
        ]
    )
    positions, axes, kinds = program(corner)
    out = thin_targets(positions, axes, kinds, 0.88, 0.1, 1.0)
    apex = 1 + 10  # plunge is target 1; the corner point is 10 steps further
    assert out.keep[apex]
    assert out.chord_error_mm.max() <= 0.1 + 1e-9
    dense = thin_targets(positions, axes, kinds, 0.0, 1e-6, 1e-6)
    assert dense.keep.all() or dense.chord_error_mm.max() < 1e-6


def test_a_dropped_target_whose_interpolated_pose_interferes_is_kept() -> None:
    line = np.column_stack([np.arange(0, 10.01, 0.5), np.zeros(21), np.zeros(21)])
    positions, axes, kinds = program(line)
    seen: list[np.ndarray] = []

    def interferes(idx: np.ndarray, p: np.ndarray, a: np.ndarray) -> np.ndarray:
        seen.append(idx)
        return idx == 7

    out = thin_targets(positions, axes, kinds, 0.88, 0.1, 1.0, interferes)
    assert out.keep[7]
    assert 7 in np.concatenate(seen)
