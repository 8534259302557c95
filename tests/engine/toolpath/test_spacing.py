"""Thinning the cutting targets to the controller's interval, and the speeds: known geometry."""

from __future__ import annotations

import numpy as np
import pytest

from aligner_engine.toolpath import spacing
from aligner_engine.toolpath.cycle_time import estimate_cycle_time
from aligner_engine.toolpath.spacing import (
    FeedLimits,
    Thinning,
    _quickest_targets,
    cutting_speeds,
    slow_stretches,
    thin_targets,
)

# The default cell: 22 mm/s, 0.04 s between targets (0.88 mm at the feed), 8 mm/s slowest,
# 4 mm/s change per target, speeds on a 0.5 mm/s grid.
LIMITS = FeedLimits(
    feed_mm_s=22.0, min_interval_s=0.04, min_feed_mm_s=8.0, max_change_mm_s=4.0, step_mm_s=0.5
)
NO_INTERVAL = FeedLimits(22.0, 0.0, 8.0, 4.0, 0.5)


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
    out = thin_targets(positions, axes, kinds, LIMITS, 0.1, 1.0)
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
    out = thin_targets(positions, axes, kinds, LIMITS, 0.1, 1.0)
    apex = 1 + 10  # plunge is target 1; the corner point is 10 steps further
    assert out.keep[apex]
    assert out.chord_error_mm.max() <= 0.1 + 1e-9
    dense = thin_targets(positions, axes, kinds, NO_INTERVAL, 1e-6, 1e-6)
    assert dense.keep.all() or dense.chord_error_mm.max() < 1e-6


def test_a_dropped_target_whose_interpolated_pose_interferes_is_kept() -> None:
    line = np.column_stack([np.arange(0, 10.01, 0.5), np.zeros(21), np.zeros(21)])
    positions, axes, kinds = program(line)
    seen: list[np.ndarray] = []

    def interferes(idx: np.ndarray, p: np.ndarray, a: np.ndarray) -> np.ndarray:
        seen.append(idx)
        return idx == 7

    out = thin_targets(positions, axes, kinds, LIMITS, 0.1, 1.0, interferes)
    assert out.keep[7]
    assert 7 in np.concatenate(seen)


def arc(radius_mm: float = 5.0, turn_deg: float = 300.0, step_mm: float = 0.5) -> np.ndarray:
    """Points (n, 3) step_mm apart on a circle's arc in the xy plane, centred on the origin."""
    t = np.arange(0.0, np.deg2rad(turn_deg), step_mm / radius_mm)
    return np.column_stack([radius_mm * np.cos(t), radius_mm * np.sin(t), 0 * t])


def test_on_an_arc_the_moves_straddle_the_line_and_leave_it_by_half_as_much() -> None:
    positions, axes, kinds = program(arc())
    on_line = thin_targets(positions, axes, kinds, LIMITS, 0.1, 1.0, straddle_line=False)
    out = thin_targets(positions, axes, kinds, LIMITS, 0.1, 1.0)
    assert (out.keep == on_line.keep).all()  # the same targets, so the same time
    assert not on_line.shift.any()
    assert 0.08 < on_line.chord_error_mm.max() <= 0.1 + 1e-9
    # Both ends of a move out by half its sagitta: the worst planned target is half as far.
    interior = np.flatnonzero(out.keep)[2:-3]  # past the plunge, before the overlap's end
    worst = on_line.chord_error_mm.max()
    assert out.chord_error_mm[interior[1] : interior[-1]].max() < 0.6 * worst
    # Next to a fixed target a move has one end to shift: it balances that end against its
    # middle, both at about 2/3 of the sagitta.
    assert out.chord_error_mm.max() < 0.7 * worst
    # Out of the curve (away from the centre), in its plane.
    radial = positions[interior] / np.linalg.norm(positions[interior], axis=1, keepdims=True)
    outward = np.einsum("ij,ij->i", out.shift[interior], radial)
    assert (outward > 0.03).all()
    assert np.allclose(out.shift[interior, 2], 0.0)
    # The leads, the plunge point and the fine point at the overlap's end stay where planned.
    fixed = [0, 1, len(kinds) - 2, len(kinds) - 1]
    assert not out.shift[fixed].any()
    assert not out.shift[~out.keep].any()
    assert np.allclose(out.chord_error_mm[out.keep], np.linalg.norm(out.shift[out.keep], axis=1))


def thinned_wave() -> tuple[np.ndarray, Thinning, Thinning]:
    """S bends of changing size (neighbouring moves bulge to opposite sides), thinned at
    0.1 mm: the planned positions, the moves on the line, the moves straddling it."""
    s = np.arange(0.0, 60.0, 0.5)
    wave = np.column_stack([s, (0.5 + s / 30) * np.sin(s * (0.6 + s / 60)), 0 * s])
    positions, axes, kinds = program(wave)
    on_line = thin_targets(positions, axes, kinds, NO_INTERVAL, 0.1, 1.0, straddle_line=False)
    return positions, on_line, thin_targets(positions, axes, kinds, NO_INTERVAL, 0.1, 1.0)


def test_straddling_never_takes_a_move_beyond_the_tolerance() -> None:
    positions, on_line, out = thinned_wave()
    assert out.shift.any()
    assert out.chord_error_mm.max() <= max(0.1, on_line.chord_error_mm.max()) + 1e-9
    # measured independently: each planned target from the programmed polyline
    kept = np.flatnonzero(out.keep)
    moved = positions + out.shift
    for k in np.flatnonzero(~out.keep):
        a, b = kept[kept < k][-1], kept[kept > k][0]
        ab = moved[b] - moved[a]
        t = np.clip(np.dot(positions[k] - moved[a], ab) / np.dot(ab, ab), 0.0, 1.0)
        assert np.linalg.norm(positions[k] - moved[a] - t * ab) <= 0.1 + 1e-9


def test_where_neighbouring_moves_bulge_to_opposite_sides_the_straddle_balances_them() -> None:
    # One pass of quarter shifts leaves the wave's p95 at 0.78 of the moves on the line (they
    # cancel from bend to bend); the passes after it take it to 0.65.
    _, on_line, out = thinned_wave()
    assert (out.keep == on_line.keep).all()
    p95 = np.percentile(out.chord_error_mm, 95)
    assert p95 < 0.7 * np.percentile(on_line.chord_error_mm, 95)


def test_a_moved_target_whose_pose_interferes_stays_where_it_was_planned() -> None:
    positions, axes, kinds = program(arc())
    free = thin_targets(positions, axes, kinds, LIMITS, 0.1, 1.0)
    blocked = int(np.flatnonzero(free.keep & np.any(free.shift != 0, axis=1))[3])

    def interferes(idx: np.ndarray, p: np.ndarray, a: np.ndarray) -> np.ndarray:
        # the pose at `blocked` interferes anywhere but where it was planned
        return (idx == blocked) & (np.linalg.norm(p - positions[idx], axis=1) > 1e-9)

    out = thin_targets(positions, axes, kinds, LIMITS, 0.1, 1.0, interferes)
    assert out.keep[blocked]
    assert not out.shift[blocked].any()
    assert out.shift[free.keep].any()  # the others still move
    assert out.chord_error_mm.max() <= 0.1 + 1e-9


def zigzag_between_straights(
    flank_mm: float = 0.6, turn_deg: float = 140.0, n_teeth: int = 10, straight_mm: float = 20.0
) -> tuple[np.ndarray, slice]:
    """A straight run at 0.5 mm, a zig-zag (scallops: flanks of flank_mm turning turn_deg at
    every tip), a straight run again: (n, 3), and the slice of the zig-zag's points."""
    lead = np.arange(0.0, straight_mm, 0.5)
    half = np.deg2rad(turn_deg / 2)  # flanks at ±half from the run: they turn 2·half
    dx, dy = flank_mm * np.cos(half), flank_mm * np.sin(half)
    k = np.arange(1, 2 * n_teeth + 1)
    zig = np.column_stack([straight_mm + k * dx, np.where(k % 2 == 1, dy, 0.0)])
    end = zig[-1, 0]
    tail = end + np.arange(0.5, straight_mm + 0.01, 0.5)
    pts = np.vstack([np.column_stack([lead, 0 * lead]), zig, np.column_stack([tail, 0 * tail])])
    return np.column_stack([pts, np.zeros(len(pts))]), slice(len(lead), len(lead) + len(zig))


def programmed(
    limits: FeedLimits, chord_tolerance_mm: float = 0.1, **zigzag: float
) -> tuple[np.ndarray, tuple[str, ...], np.ndarray, np.ndarray, slice]:
    line, zig = zigzag_between_straights(**zigzag)  # type: ignore[arg-type]
    positions, axes, kinds = program(line)
    out = thin_targets(positions, axes, kinds, limits, chord_tolerance_mm, 1.0)
    kept = positions[out.keep]
    kinds_kept = tuple(kd for kd, k in zip(kinds, out.keep, strict=True) if k)
    return kept, kinds_kept, cutting_speeds(kept, kinds_kept, limits), out.chord_error_mm, zig


@pytest.mark.parametrize(("flank_mm", "turn_deg"), [(0.4, 100.0), (0.6, 140.0), (0.9, 170.0)])
def test_scallops_slow_the_feed_so_dense_targets_keep_the_interval(
    flank_mm: float, turn_deg: float
) -> None:
    kept, kinds, speed, chord, _ = programmed(LIMITS, flank_mm=flank_mm, turn_deg=turn_deg)
    cut = np.array([kd in ("cut", "overlap") for kd in kinds])
    d = np.linalg.norm(np.diff(kept, axis=0), axis=1)[cut[1:]]
    v = speed[cut]
    # The programmed cut stays within the chord tolerance: every scallop tip is a target.
    assert chord.max() <= 0.1 + 1e-9
    # At least the controller's interval between targets, at each move's own speed.
    assert (d / v >= LIMITS.min_interval_s - 1e-9).all()
    # Bounded: never above the feed, never below the minimum feed; smooth: ≤ 4 mm/s a target.
    assert v.max() <= 22.0 and v.min() >= 8.0
    assert np.abs(np.diff(v)).max() <= 4.0 + 1e-9
    # Slowed where the flanks are shorter than the 0.88 mm a target at the feed needs; the
    # straight runs are back at the feed.
    assert v.min() == min(22.0, LIMITS.cap(np.array(flank_mm))[()])  # 10, 15, 22 mm/s
    assert v[:3].tolist() == [22.0] * 3 and v[-3:].tolist() == [22.0] * 3
    stretches = slow_stretches(kept, kinds, speed, 22.0)
    if flank_mm < 0.88:
        assert len(stretches) == 1
        (s,) = stretches
        assert s.min_feed_mm_s == v.min() < 22.0
        assert s.length_mm > 2 * 10 * flank_mm * 0.9  # the zig-zag and its ramps
        assert s.extra_s > 0
    else:
        assert v.min() == 22.0 and not stretches


def test_the_ramp_splits_the_long_move_next_to_a_slow_stretch() -> None:
    kept, kinds, speed, _, _ = programmed(LIMITS, flank_mm=0.3, turn_deg=100.0)
    cut = np.array([kd in ("cut", "overlap") for kd in kinds])
    d = np.linalg.norm(np.diff(kept, axis=0), axis=1)[cut[1:]]
    v = speed[cut]
    cap = LIMITS.cap(d)
    # A move slowed below what its length allows (by the ramp) is at most one planned step
    # (0.5 mm) longer than one step faster would need: no 8 mm move crawls into a scallop.
    ramped = v < cap
    assert ramped.any()
    assert (d[ramped] <= (v[ramped] + LIMITS.max_change_mm_s) * LIMITS.min_interval_s + 0.5).all()


def test_with_the_old_fixed_spacing_the_scallop_tips_are_cut_across() -> None:
    # The feed may not drop (minimum feed = feed): targets ≥ 0.88 mm apart, tips cut across.
    fixed = FeedLimits(22.0, 0.04, 22.0, 4.0, 0.5)
    _, _, speed, chord, _ = programmed(fixed, flank_mm=0.6, turn_deg=140.0)
    assert chord.max() > 0.3
    assert np.nanmax(speed) == np.nanmin(speed) == 22.0


def test_where_the_minimum_feed_is_not_slow_enough_the_chord_error_is_reported() -> None:
    # 0.1 s between targets: 0.3 mm flanks would need 3 mm/s, under the 8 mm/s floor.
    slow_controller = FeedLimits(22.0, 0.1, 8.0, 4.0, 0.5)
    kept, kinds, speed, chord, _ = programmed(slow_controller, flank_mm=0.3, turn_deg=100.0)
    cut = np.array([kd in ("cut", "overlap") for kd in kinds])
    d = np.linalg.norm(np.diff(kept, axis=0), axis=1)[cut[1:]]
    assert chord.max() > 0.1  # reported, not hidden
    assert speed[cut].min() >= 8.0
    assert (d / speed[cut] >= 0.1 - 1e-9).all()


def test_a_straight_line_is_not_slowed() -> None:
    line = np.column_stack([np.arange(0, 40.01, 0.5), np.zeros(81), np.zeros(81)])
    positions, axes, kinds = program(line)
    out = thin_targets(positions, axes, kinds, LIMITS, 0.1, 1.0)
    kept = positions[out.keep]
    kinds_kept = tuple(kd for kd, k in zip(kinds, out.keep, strict=True) if k)
    speed = cutting_speeds(kept, kinds_kept, LIMITS)
    cut = np.array([kd in ("cut", "overlap") for kd in kinds_kept])
    # All at the feed except a last move into the fine overlap point that the end of the
    # line makes short.
    d = np.linalg.norm(np.diff(kept, axis=0), axis=1)[cut[1:]]
    assert (speed[cut][d >= 0.88] == 22.0).all()
    assert not slow_stretches(kept[:-2], kinds_kept[:-2], speed[:-2], 22.0)
    assert np.isnan(speed[~cut]).all()


def test_programmable_speeds_lie_on_the_grid_below_the_feed() -> None:
    assert LIMITS.floor(np.array([22.0, 21.99, 12.5, 12.49, 100.0])).tolist() == [
        22.0,
        21.5,
        12.5,
        12.0,
        22.0,
    ]
    assert LIMITS.slowest_mm_s == 8.0
    assert FeedLimits(22.0, 0.04, 8.2, 4.0, 0.5).slowest_mm_s == 8.5
    assert LIMITS.min_spacing_mm == pytest.approx(0.32)
    assert LIMITS.cap(np.array([0.88, 0.5, 2.0])).tolist() == [22.0, 12.5, 22.0]
    assert NO_INTERVAL.cap(np.array([0.01])).tolist() == [22.0]
    with pytest.raises(ValueError, match="min_feed_mm_s must be > 0"):
        FeedLimits(22.0, 0.04, 0.0, 4.0, 0.5)


def test_cycle_time_is_the_programmed_moves_at_their_speeds() -> None:
    positions = np.array([[0, 0, 10], [0, 0, 0], [1, 0, 0], [1.5, 0, 0], [1.5, 0, 10.0]])
    kinds = ("approach", "plunge", "cut", "overlap", "retract")
    speed = np.array([100.0, 10.0, 22.0, 12.5, 100.0])
    c = estimate_cycle_time(positions, speed, kinds, 22.0, 2.0)
    assert c.plunge_s == pytest.approx(1.0)
    assert c.cut_s == pytest.approx(1 / 22 + 0.5 / 12.5)
    assert c.slowed_s == pytest.approx(0.5 / 12.5 - 0.5 / 22)
    assert c.retract_s == pytest.approx(0.1)
    assert c.total_s == pytest.approx(2.0 + 1.0 + c.cut_s + 0.1)


def test_the_scalar_floor_is_the_array_floor() -> None:
    # The speed ramps use the scalar one; a programmed speed must not depend on which.
    limits = FeedLimits(
        feed_mm_s=22.0, min_interval_s=0.04, min_feed_mm_s=8.0, max_change_mm_s=4.0, step_mm_s=0.5
    )
    v = np.concatenate(
        [np.linspace(-1.0, 30.0, 3101), [0.0, 1e-4, 0.2499, 0.25, 0.2501, 21.5, 22.0, 26.0]]
    )
    assert [limits.floor_of(float(x)) for x in v] == limits.floor(v).tolist()


def _reference_quickest(
    table_x: np.ndarray,
    table_d: np.ndarray,
    table_t: np.ndarray,
    first: int,
    start: int,
    stop: int,
    min_spacing_mm: float,
) -> list[int]:
    """The DP in numpy over the candidates of each target (the arithmetic the Python-float
    loop in spacing._quickest_targets must reproduce)."""
    n = stop - start
    W = table_x.shape[1]
    w = np.arange(W, 0, -1)
    src = np.arange(1, n + 1)[:, None] - w[None, :]
    exists = src >= 0
    rows = np.where(exists, start + src - first, 0)
    cols = np.broadcast_to(w - 1, src.shape)
    move_x = np.where(exists, table_x[rows, cols], np.inf)
    move_t = table_t[rows, cols]
    long_x = np.where(table_d[rows, cols] < min_spacing_mm, np.inf, move_x)
    src = np.maximum(src, 0)
    worst = np.full(n + 1, np.inf)
    elapsed = np.zeros(n + 1)
    prev = np.full(n + 1, -1, dtype=np.int64)
    worst[0] = 0.0
    for j in range(1, n + 1):
        i = src[j - 1]
        x = long_x[j - 1]
        if j == n and not np.isfinite(np.maximum(worst[i], x)).any():
            x = move_x[j - 1]
        cand = np.maximum(worst[i], x)
        key = np.round(cand * 1e3) * 1e4 + (elapsed[i] + move_t[j - 1])
        key[~np.isfinite(cand)] = np.inf
        best = int(np.argmin(key))
        if np.isfinite(key[best]):
            worst[j], elapsed[j], prev[j] = (
                cand[best],
                elapsed[i[best]] + move_t[j - 1, best],
                i[best],
            )
    if prev[n] < 0:
        return list(range(start, stop + 1))
    out, j = [], n
    while j > 0:
        out.append(start + j)
        j = int(prev[j])
    return [start, *out[::-1]]


@pytest.mark.parametrize("seed", range(80))
def test_the_quickest_targets_are_the_vectorised_dps(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rows, W = int(rng.integers(3, 60)), int(rng.integers(1, 17))
    # Excess on a coarse µm grid (ties), some far beyond (as pruned moves are), some infinite
    # or NaN; times with ties, in some tables a NaN; distances on both sides of the minimum
    # spacing.
    table_x = rng.choice([0.0, 0.0, 0.0, 2e-4, 0.0012, 0.004, 0.3, 150.0, 1e3], size=(rows, W))
    table_x[rng.random((rows, W)) < 0.1] = np.inf
    table_x[rng.random((rows, W)) < 0.02] = np.nan
    table_d = rng.choice([0.2, 0.5, 1.0, 3.0], size=(rows, W))
    table_t = rng.choice([0.02, 0.041, 0.05], size=(rows, W))
    if seed % 4 == 0:
        table_t[rng.random((rows, W)) < 0.02] = np.nan
    start = int(rng.integers(0, rows - 1))
    stop = int(rng.integers(start + 1, rows + 1))
    got, _ = _quickest_targets(table_x, table_d, table_t, 0, start, stop, 0.32)
    assert got == _reference_quickest(table_x, table_d, table_t, 0, start, stop, 0.32)


@pytest.mark.parametrize(
    ("limits", "flank_mm", "turn_deg"),
    [
        (LIMITS, 0.6, 140.0),
        (LIMITS, 0.3, 100.0),
        (FeedLimits(22.0, 0.1, 8.0, 4.0, 0.5), 0.3, 100.0),
    ],
)
def test_pruning_far_moves_keeps_the_targets_of_measuring_every_move(
    monkeypatch: pytest.MonkeyPatch, limits: FeedLimits, flank_mm: float, turn_deg: float
) -> None:
    line, _ = zigzag_between_straights(flank_mm=flank_mm, turn_deg=turn_deg)
    positions, axes, kinds = program(line)
    axes = axes + 0.02 * np.sin(np.arange(len(axes)) / 3.0)[:, None] * [1.0, 0.0, 0.0]
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    pruned: list[bool] = []
    measure = spacing._move_excess

    def recorded(*args: object) -> np.ndarray:
        pruned.append(bool(args[-1]))
        return measure(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(spacing, "_move_excess", recorded)
    out = thin_targets(positions, axes, kinds, limits, 0.1, 1.0)
    monkeypatch.setattr(spacing, "_move_excess", lambda *a: measure(*a[:-1], False))
    full = thin_targets(positions, axes, kinds, limits, 0.1, 1.0)
    assert np.array_equal(out.keep, full.keep)
    assert np.array_equal(out.chord_error_mm, full.chord_error_mm)
    assert pruned[0]
    # Where even the slowest feed leaves a chord error, the pruned plan is not trusted.
    assert (len(pruned) == 2) == (full.chord_error_mm.max() > 0.1 + 1e-3)
