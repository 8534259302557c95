"""The tool-rotation search's dynamic programme against a plain one, state by state; the
search on every third target against the search on every one."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from aligner_engine.cell import CellProfile
from aligner_engine.robot.arm import plan_arm
from aligner_engine.robot.redundancy import (
    _PENALTY,
    RedundancyConfig,
    _best_path,
    _DeadEndError,
    _moves,
    _Targets,
)
from aligner_engine.toolpath import plan_toolpath
from tests.engine.toolpath.synthetic import circle, plane_model


def _plain_best_path(
    state_cost: np.ndarray,
    source: np.ndarray,
    move_cost: np.ndarray,
    dq: np.ndarray,
    start: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    margin: float,
) -> list[int]:
    """The same search written out per state in Python floats: state_cost (k, S), source
    (D, S), move_cost (k - 1, D, S), dq (k - 1, D, S, n_multi), start (S, n_multi)."""
    k, S = state_cost.shape
    D = source.shape[0]

    def fits(qmin: float, qmax: float, low: float, high: float) -> bool:
        turns = math.ceil((low - qmin) / 360.0 - 1e-9)
        return qmax + 360.0 * turns <= high + 1e-9

    acc = list(state_cost[0])
    travel = [[(q, q, q) for q in start[s]] for s in range(S)]  # (current, min, max) per axis
    back = np.zeros((k, S), dtype=int)
    for t in range(1, k):
        new_acc, new_travel = [], []
        for s in range(S):
            totals = [acc[source[d, s]] + move_cost[t - 1, d, s] for d in range(D)]
            d = int(np.argmin(totals))
            back[t, s] = d
            src = source[d, s]
            axes = []
            for a, (q, qmin, qmax) in enumerate(travel[src]):
                q = q + dq[t - 1, d, s, a]
                axes.append((q, min(qmin, q), max(qmax, q)))
            new_travel.append(axes)
            step = totals[d] + state_cost[t, s]
            if not all(fits(m, x, lo[a], hi[a]) for a, (_, m, x) in enumerate(axes)):
                step = math.inf
            elif not all(
                fits(m, x, lo[a] + margin, hi[a] - margin) for a, (_, m, x) in enumerate(axes)
            ):
                step += _PENALTY * margin
            new_acc.append(step)
        acc, travel = new_acc, new_travel
    states = [int(np.argmin(acc))]
    for t in range(k - 1, 0, -1):
        states.append(int(source[back[t, states[-1]], states[-1]]))
    return states[::-1]


def _random_search(seed: int, k: int = 30, M: int = 12, NB: int = 2):
    """Joints (k, M, NB, 6) that wander, with J4/J6 (multi-turn) winding, and state costs
    with some forbidden states."""
    rng = np.random.default_rng(seed)
    along = np.cumsum(rng.normal(0.0, 3.0, (k, 1, NB, 6)), axis=0)  # the path's own motion
    across = rng.uniform(-3.0, 3.0, (1, 1, NB, 6)) * np.arange(M)[None, :, None, None]  # ψ
    J = along + across + rng.normal(0.0, 1.0, (k, M, NB, 6))
    J[..., 3] += np.linspace(0.0, 150.0, k)[:, None, None]  # J4 winds 150°
    J = J - 360.0 * np.round(J / 360.0)
    cost = rng.exponential(1.0, (k, M, NB))
    cost[rng.random((k, M, NB)) < 0.1] = np.inf
    multi = np.array([False, False, False, True, False, True])
    feed = rng.uniform(0.01, 0.05, k - 1)
    fixed = np.zeros(k - 1, dtype=bool)
    fixed[0] = fixed[-1] = True
    return J, cost, multi, feed, fixed


def _single_moves(k: int) -> np.ndarray:
    return np.ones(k - 1, dtype=np.int64)


@pytest.mark.parametrize(("seed", "sparse"), [(s, s >= 4) for s in range(6)])
def test_the_search_picks_the_states_a_plain_search_picks(seed: int, sparse: bool) -> None:
    """Sparse: moves standing for 1-3 program moves, as on every third target, where ψ may
    shift by as many samples."""
    J, cost, multi, feed, fixed = _random_search(seed)
    k, M, NB, _ = J.shape
    speed = np.array([180.0, 180.0, 185.0, 385.0, 400.0, 460.0])
    spans = np.random.default_rng(seed).integers(1, 4, k - 1) if sparse else _single_moves(k)
    spans[fixed] = 1
    moves = _moves(J, multi, speed, feed, fixed, spans, RedundancyConfig())
    lo, hi = np.array([-200.0, -400.0]), np.array([200.0, 400.0])
    start = J[0][..., multi].reshape(M * NB, -1)
    got = _best_path(cost.reshape(k, -1), moves, start.T, lo, hi, 5.0)
    D = len(moves.source) // (M * NB)
    want = _plain_best_path(
        cost.reshape(k, -1),
        moves.source.reshape(-1, D).T,  # the moves are flat (s, d)
        moves.cost.reshape(k - 1, -1, D).transpose(0, 2, 1),
        moves.dq_multi.reshape(k - 1, 2, -1, D).transpose(0, 3, 2, 1),
        start,
        lo,
        hi,
        5.0,
    )
    assert got.tolist() == want
    assert len(set((got % NB).tolist())) == 1  # one branch along the path
    steps = np.diff(got // NB)
    assert (np.minimum(steps % M, -steps % M) <= spans).all()  # ψ: a sample per program move
    D = len(moves.source) // (M * NB)
    shift = np.arange(D) - D // 2
    allowed = (np.abs(shift)[None, :] <= spans[:, None]) & ~(fixed[:, None] & (shift != 0))
    cost_by_shift = moves.cost.reshape(k - 1, M * NB, D)
    assert np.isinf(cost_by_shift.transpose(0, 2, 1)[~allowed]).all()


def test_the_search_stops_where_no_travel_fits() -> None:
    J, cost, multi, feed, fixed = _random_search(0)
    k, M, NB, _ = J.shape
    speed = np.full(6, 400.0)
    moves = _moves(J, multi, speed, feed, fixed, _single_moves(k), RedundancyConfig())
    lo, hi = np.array([-60.0, -400.0]), np.array([60.0, 400.0])  # J4 winds 150°: no fit
    start = J[0][..., multi].reshape(M * NB, -1).T
    with pytest.raises(_DeadEndError) as info:
        _best_path(cost.reshape(k, -1), moves, start, lo, hi, 5.0)
    end = info.value
    assert 0 < end.target < k
    assert end.qmin.shape == end.qmax.shape == (M * NB, 2)
    turns = 360.0 * np.arange(-3, 4)[:, None]
    qmin, qmax = end.qmin[end.moves, 0], end.qmax[end.moves, 0]
    placed = (qmin + turns >= -60.0) & (qmax + turns <= 60.0)  # (turns, states reached)
    assert len(qmin) and not placed.any()  # J4's travel fits its range by no whole turn


def test_every_third_target_keeps_every_move_that_keeps_its_rotation_whole() -> None:
    fixed = np.zeros(20, dtype=bool)
    fixed[[0, 19]] = True  # the approach and the retract
    feed = np.arange(1.0, 21.0)
    program = _Targets(np.zeros((21, 3)), np.zeros((21, 3, 3)), fixed, feed, np.ones(20, int))
    sparse, picked = program.every(3)
    assert picked.tolist() == [0, 1, 3, 6, 9, 12, 15, 18, 19, 20]
    assert sparse.spans.tolist() == [1, 2, 3, 3, 3, 3, 3, 1, 1]
    assert sparse.fixed_rotation_after.tolist() == [True] + [False] * 7 + [True]
    # each move takes as long as the program moves it stands for
    assert sparse.feed_time_s.tolist() == [1.0, 5.0, 15.0, 24.0, 33.0, 42.0, 51.0, 19.0, 20.0]


def test_the_search_on_every_third_target_is_kept_only_inside_the_margins() -> None:
    path = plan_toolpath(plane_model(), circle(radius_mm=15.0), CellProfile())
    every, third = RedundancyConfig(target_stride=1), RedundancyConfig(target_stride=3)
    fast, full = plan_arm(path, CellProfile(), third), plan_arm(path, CellProfile(), every)
    assert fast.solution.within_margins and full.solution.within_margins
    assert not np.array_equal(fast.solution.joints_deg, full.solution.joints_deg)
    # The joints change as smoothly: no larger turn between neighbouring targets.
    steps = [np.abs(np.diff(a.solution.joints_deg, axis=0)).max() for a in (fast, full)]
    assert steps[0] <= 1.5 * steps[1]
    # Margins no layout keeps: the search on every target decides (and reports).
    tight = CellProfile()
    tight = dataclasses.replace(
        tight, robot=dataclasses.replace(tight.robot, limit_margin_deg=45.0)
    )
    fast, full = plan_arm(path, tight, third), plan_arm(path, tight, every)
    assert not full.solution.within_margins
    np.testing.assert_array_equal(fast.solution.joints_deg, full.solution.joints_deg)
    assert fast.solution.problems == full.solution.problems
