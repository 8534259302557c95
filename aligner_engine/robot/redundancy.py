"""The free rotation about the tool axis, chosen for the arm (redundancy resolution).

The cutter is round, so every target may turn about its TCP z axis (the cutter axis) by any
angle ψ without changing the cut. For each target, ``rotation_samples`` angles (default 36,
10° apart) × the eight IK branches are solved (``kinematics.inverse_all``). Dynamic programming
over the program's targets, one IK branch for the whole program (the arm keeps ONE
configuration: no elbow, shoulder or wrist flip; a branch without a usable state at some target
is dropped before the search), then picks ψ along the path:

- a state outside a joint's limits is forbidden; inside the limit margin (default 5°) or with
  |J5| under the singularity margin (default 10°) it costs a penalty, so the search stays
  inside the margins where it can and reports where it cannot;
- ψ may change by at most ``max_rotation_step`` samples between neighbouring targets and not at
  all on the approach and retract moves (they run along the tool axis);
- a move costs the time the joints need beyond the feed (each joint's angle over its maximum
  speed) plus a small weight on the total joint motion, so joint motion stays smooth and fast;
- multi-turn axes (range over 360°, e.g. J4 ±200° and J6 ±400° on the IRB 1600) are followed
  unwrapped along each state's best predecessor: a path whose travel no longer fits the range
  (for any whole number of turns at the start, i.e. the approach) is forbidden, one that fits
  only without the margin is penalised. The start turn is then chosen to centre the travel.

The chosen ψ staircase (10° steps) is smoothed along the path and solved again exactly for the
chosen branch; the smoothed result is kept when it is as good (it is what the program carries).
Everything is arrays: the IK of ~200 targets × 36 rotations takes ~0.015 s (without the
library's Jacobian conditioning, see kinematics.py), the DP about a third of that, a loop
over the targets whose time is its numpy calls (bench/robot.py).

The search runs first on every third target (``target_stride``; ψ may change three samples
on such a move, a joint three times as far), ψ in between interpolated and solved exactly:
the targets of a trimming program are a millimetre or two apart and the joints change
smoothly between them. That solution is kept when it lies inside the limits and margins at
every target with no flip; otherwise the search runs on every target (a tight cell decides,
and reports, on the full search). A third of the IK and of the DP's steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from aligner_engine.robot.catalogue import JOINT_NAMES, RobotModel
from aligner_engine.robot.kinematics import confdata, inverse_all, wrap_deg
from aligner_engine.toolpath.smoothing import smooth_open

_PENALTY = 1e3  # cost of one degree inside a margin, in seconds: margins win over speed
# Cost of one degree inside the comfort zone (three margins from a limit, or from J5 = 0):
# where it costs no time, the search keeps the joints well away from their limits.
_COMFORT = 1e-3
_FORBIDDEN = np.inf


@dataclass(frozen=True)
class RedundancyConfig:
    """Tunables of the tool-rotation search (the margins are the cell's, see RobotProfile).

    rotation_samples : angles ψ tried per target (360° / samples apart).
    target_stride : the search runs first on every this-many-th target (1: on every one; see
        resolve).
    max_rotation_step : samples ψ may change between neighbouring targets.
    max_joint_step_deg : a move turning any joint more than this between two neighbouring
        targets is a flip, not a move, and is forbidden.
    motion_weight : weight of the total joint motion (s per s of joint time) against the time
        the joints add beyond the feed.
    smoothing_sigma_targets : Gaussian smoothing of the chosen ψ along the path.
    """

    rotation_samples: int = 36
    target_stride: int = 3
    max_rotation_step: int = 1
    max_joint_step_deg: float = 30.0
    motion_weight: float = 0.05
    smoothing_sigma_targets: float = 2.0


@dataclass(frozen=True)
class Frames:
    """The fixed frames that turn a target (TCP pose in the object frame) into a flange pose
    in the robot base frame: flange = left · target^(±1) · right.

    workpiece_on_robot : left = base⁻¹ · tool, right = oframe⁻¹ · uframe⁻¹, target inverted.
    tool_on_robot : left = base⁻¹ · uframe · oframe, right = tool⁻¹, target as is.
    """

    left: np.ndarray
    right: np.ndarray
    invert_target: bool


@dataclass(frozen=True)
class ArmSolution:
    """The arm's joints for every program target, and what they mean for the cell.

    joints_deg : (k, 6) unwrapped joint angles (J4/J6 with their turns), the solution the
        robconf encodes. confdata : (k, 4) int [cf1, cf4, cf6, cfx]. rotation_deg : (k,) ψ about
        the TCP z axis applied to each target. rotations : (k, 3, 3) the targets' TCP
        orientations after ψ. branch : the IK branch slot kept along the path.
    feasible : every target inside the joint limits (hard). within_margins : also inside the
        limit margin and |J5| over the singularity margin everywhere.
    margin_deg : (6,) smallest distance to a limit per axis over the path.
    min_abs_j5_deg, travel_deg : (6,) max - min per axis.
    problems : one line per margin violation (first target and axis), empty when clean.
    """

    joints_deg: np.ndarray
    confdata: np.ndarray
    rotation_deg: np.ndarray
    rotations: np.ndarray
    branch: int
    feasible: bool
    within_margins: bool
    margin_deg: np.ndarray
    min_abs_j5_deg: float
    travel_deg: np.ndarray
    problems: tuple[str, ...] = field(default=())


class ArmReachError(Exception):
    """No tool rotation and no single arm configuration runs the path (one-line message that
    names the first target and axis). The pipeline raises it as a PathPlanningError."""

    def __init__(self, message: str, target: int) -> None:
        self.target = target
        super().__init__(message)


def _rz(psi: np.ndarray) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    R = np.zeros((len(psi), 4, 4))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1] = c, -s, s, c
    R[:, 2, 2] = R[:, 3, 3] = 1.0
    return R


def _rigid_inverse(T: np.ndarray) -> np.ndarray:
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _target_matrices(positions: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    T = np.zeros((len(positions), 4, 4))
    T[:, :3, :3] = rotations
    T[:, :3, 3] = positions
    T[:, 3, 3] = 1.0
    return T


def _compose(frames: Frames, G: np.ndarray) -> np.ndarray:
    """flange = left · G^(±1) · right for turned targets G (..., 4, 4)."""
    if frames.invert_target:
        G = _rigid_inverse(G)
    return np.asarray(frames.left @ G @ frames.right)


def flange_poses(
    frames: Frames, positions: np.ndarray, rotations: np.ndarray, psi_rad: np.ndarray
) -> np.ndarray:
    """Flange poses (k, m, 4, 4) in the base frame for targets (k, 3) / (k, 3, 3) turned by
    each ψ (m,) about their TCP z axis."""
    T = _target_matrices(positions, rotations)
    Rz = _rz(np.asarray(psi_rad, dtype=np.float64))
    k, m = len(T), len(Rz)
    # The factors of one target and of one ψ are multiplied out first (k + m small products),
    # then all k · m pairs at once: one (4 · m, 4) @ (4, 4 · k) matrix product (or k and m
    # swapped), its blocks reordered to (k, m, 4, 4).
    if frames.invert_target:
        # left · (T · Rz)⁻¹ · right = (left · Rz⁻¹) · (T⁻¹ · right)
        per_psi = frames.left @ _rigid_inverse(Rz)  # (m, 4, 4)
        per_target = _rigid_inverse(T) @ frames.right  # (k, 4, 4)
        pairs = per_psi.reshape(4 * m, 4) @ per_target.transpose(1, 0, 2).reshape(4, 4 * k)
        return np.ascontiguousarray(pairs.reshape(m, 4, k, 4).transpose(2, 0, 1, 3))
    per_target = frames.left @ T  # (k, 4, 4)
    per_psi = Rz @ frames.right  # (m, 4, 4)
    pairs = per_target.reshape(4 * k, 4) @ per_psi.transpose(1, 0, 2).reshape(4, 4 * m)
    return np.ascontiguousarray(pairs.reshape(k, 4, m, 4).transpose(0, 2, 1, 3))


def _limits(model: RobotModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lo, hi = np.asarray(model.lower_deg), np.asarray(model.upper_deg)
    return lo, hi, (hi - lo) > 360.0


def _usable(J: np.ndarray, lo: np.ndarray, hi: np.ndarray, multi: np.ndarray) -> np.ndarray:
    """States (...,) bool of joint states J (..., 6) from inverse_all that the search may use:
    a solution (inverse_all makes a missing one NaN in every joint, which fails the
    comparisons) inside every single-turn limit."""
    # Joint by joint on the strided columns: no (..., 6) temporaries and no reduction over six.
    ok = np.ones(J.shape[:-1], dtype=bool)
    for j in np.flatnonzero(~multi):  # J2, J3 and J5 at least
        ok &= J[..., j] >= lo[j]
        ok &= J[..., j] <= hi[j]
    return ok


def _state_cost(
    J: np.ndarray,
    usable: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    multi: np.ndarray,
    margin: float,
    sing: float,
) -> np.ndarray:
    """Cost (...,) of joint states J (..., 6): inf where not ``usable`` (...,) (outside a
    single-turn limit or without a solution, see _usable), a penalty per degree inside the
    margins."""
    # Joint by joint into (...,) buffers, no (..., n_single) temporaries; the degrees are
    # summed axis after axis.
    shape = J.shape[:-1]
    inside = np.zeros(shape)  # degrees inside the limit margin, summed over the axes
    comfort = np.zeros(shape)  # the same for three margins
    m = np.empty(shape)
    tmp = np.empty(shape)
    for j in np.flatnonzero(~multi):
        q = J[..., j]
        np.subtract(q, lo[j], out=m)
        np.subtract(hi[j], q, out=tmp)
        np.minimum(m, tmp, out=m)  # to the nearer limit
        np.subtract(margin, m, out=tmp)
        inside += np.maximum(tmp, 0.0, out=tmp)
        np.subtract(3 * margin, m, out=tmp)
        comfort += np.maximum(tmp, 0.0, out=tmp)
    abs_j5 = np.abs(J[..., 4], out=m)
    cost = np.multiply(inside, _PENALTY, out=inside)
    cost += _weighted_gap(sing, abs_j5, _PENALTY, tmp)
    cost += np.multiply(comfort, _COMFORT, out=comfort)
    cost += _weighted_gap(3 * sing, abs_j5, _COMFORT, tmp)
    cost[~usable] = _FORBIDDEN
    return cost


def _weighted_gap(zone: float, v: np.ndarray, weight: float, out: np.ndarray) -> np.ndarray:
    """weight · max(zone - v, 0), elementwise into ``out``."""
    np.subtract(zone, v, out=out)
    np.clip(out, 0.0, None, out=out)
    out *= weight
    return out


def resolve(
    model: RobotModel,
    frames: Frames,
    positions: np.ndarray,
    rotations: np.ndarray,
    fixed_rotation_after: np.ndarray,
    feed_time_s: np.ndarray,
    limit_margin_deg: float,
    singularity_margin_deg: float,
    config: RedundancyConfig = RedundancyConfig(),
) -> ArmSolution:
    """Choose ψ per target and one IK branch for the whole program.

    positions : (k, 3), rotations : (k, 3, 3) the TCP targets in the object frame, in program
    order. fixed_rotation_after : (k - 1,) bool, True where the move k -> k+1 must keep ψ (the
    approach and retract moves). feed_time_s : (k - 1,) time of each move at its programmed
    speed. Raises ArmReachError naming the first target and axis that no rotation and no
    configuration can run.

    First on every ``target_stride``-th target (ψ between them interpolated, then solved at
    every target): the targets are a millimetre or two apart and the arm's joints change
    smoothly between them, so that solution is kept when it is inside the limits and margins
    everywhere. Otherwise (a tight cell, a path near a limit) the search is run on every
    target, which also names what fails.
    """
    margins = (limit_margin_deg, singularity_margin_deg)
    program = _Targets(
        positions,
        rotations,
        np.asarray(fixed_rotation_after, dtype=bool),
        np.asarray(feed_time_s, dtype=np.float64),
        np.ones(len(positions) - 1, dtype=np.int64),
    )
    stride = config.target_stride
    if stride > 1 and len(positions) > 4 * stride:
        sparse, picked = program.every(stride)
        try:
            psi, _, b = _search(model, frames, sparse, margins, config)
        except ArmReachError:
            pass
        else:
            psi_all = np.interp(np.arange(len(positions)), picked, np.unwrap(psi))
            q = _solved_at(model, frames, program, psi_all, b)
            if q is not None:
                solution = _settled(model, frames, program, psi_all, q, b, margins, config)
                if solution.within_margins and _steps(solution) <= config.max_joint_step_deg:
                    return solution
    psi, q, b = _search(model, frames, program, margins, config)
    return _settled(model, frames, program, psi, q, b, margins, config)


@dataclass(frozen=True)
class _Targets:
    """The targets a search runs on: positions (k, 3), rotations (k, 3, 3),
    fixed_rotation_after (k - 1,) bool, feed_time_s (k - 1,) and spans (k - 1,) int, how many
    program moves each move between them stands for (ψ and every joint may turn that many
    times as far on it)."""

    positions: np.ndarray
    rotations: np.ndarray
    fixed_rotation_after: np.ndarray
    feed_time_s: np.ndarray
    spans: np.ndarray

    def every(self, stride: int) -> tuple[_Targets, np.ndarray]:
        """Every stride-th target, the last, and both ends of every move that must keep ψ (so
        those moves stay single moves); and their indices (sorted)."""
        k = len(self.positions)
        fixed = np.flatnonzero(self.fixed_rotation_after)
        picked = np.unique(np.r_[np.arange(0, k, stride), k - 1, fixed, fixed + 1])
        spans = np.diff(picked)
        return (
            _Targets(
                self.positions[picked],
                self.rotations[picked],
                self.fixed_rotation_after[picked[:-1]] & (spans == 1),
                np.add.reduceat(self.feed_time_s, picked[:-1]),
                spans,
            ),
            picked,
        )


def _search(
    model: RobotModel,
    frames: Frames,
    targets: _Targets,
    margins: tuple[float, float],
    config: RedundancyConfig,
) -> tuple[np.ndarray, np.ndarray, int]:
    """The dynamic programming over ψ samples and branches (see the module docstring) on the
    targets given. Returns ψ (k,) radians, the joints (k, 6) there (wrapped) and the IK slot
    of the branch."""
    positions, rotations = targets.positions, targets.rotations
    k = len(positions)
    M = config.rotation_samples
    psi = np.arange(M) * (2 * np.pi / M)
    lo, hi, multi = _limits(model)
    speed = np.asarray(model.max_speed_deg_s)
    J = inverse_all(model, flange_poses(frames, positions, rotations, psi).reshape(-1, 4, 4))
    J = J.reshape(k, M, 8, 6)
    ok = _usable(J, lo, hi, multi)  # (k, M, 8)
    reachable = ok.any(axis=(1, 2))
    if not reachable.all():
        t = int(np.argmin(reachable))
        raise ArmReachError(_unreachable_message(model, J[t], t, lo, hi, multi), t)
    # One configuration for the whole program: a branch with no usable state at some target
    # cannot be it, so the search runs over the others only (usually one or two of eight),
    # and only their states are costed.
    usable = np.asarray(ok.any(axis=1))  # (k, 8)
    branches = np.flatnonzero(usable.all(axis=0))
    if len(branches) == 0:
        raise ArmReachError(_no_single_branch_message(usable), _first_gap(usable))
    J = J[:, :, branches]
    cost = _state_cost(J, ok[:, :, branches], lo, hi, multi, *margins)
    NB = len(branches)
    moves = _moves(
        J, multi, speed, targets.feed_time_s, targets.fixed_rotation_after, targets.spans, config
    )
    start_multi = J[0][..., multi].reshape(M * NB, -1).T
    try:
        states = _best_path(
            cost.reshape(k, M * NB), moves, start_multi, lo[multi], hi[multi], margins[0]
        )
    except _DeadEndError as end:
        raise ArmReachError(
            _dead_end_message(
                model,
                end.target,
                end.moves.reshape(M, NB),
                end.qmin.reshape(M, NB, -1),
                end.qmax.reshape(M, NB, -1),
                multi,
                lo,
                hi,
                config,
            ),
            end.target,
        ) from None
    samples, branches_along = np.divmod(states, NB)
    branch = int(branches_along[0])  # one branch along the whole path
    return psi[samples], J[np.arange(k), samples, branch], int(branches[branch])


def _settled(
    model: RobotModel,
    frames: Frames,
    targets: _Targets,
    psi: np.ndarray,
    q: np.ndarray,
    b: int,
    margins: tuple[float, float],
    config: RedundancyConfig,
) -> ArmSolution:
    """The solution for ψ (k,) and its joints q (k, 6) in IK slot b, or, when as good, for ψ
    smoothed along the path and solved again exactly (it is what the program carries)."""
    lo, hi, multi = _limits(model)
    rotations = targets.rotations
    chosen = _finish(model, _candidate(q, psi, rotations, b, multi), lo, hi, multi, *margins)
    smooth_psi = _smoothed(psi, targets.fixed_rotation_after, config.smoothing_sigma_targets)
    q_smooth = _solved_at(model, frames, targets, smooth_psi, b)
    if q_smooth is not None:
        smooth = _finish(
            model, _candidate(q_smooth, smooth_psi, rotations, b, multi), lo, hi, multi, *margins
        )
        if (
            smooth.feasible
            and smooth.within_margins >= chosen.within_margins
            and _steps(smooth) <= config.max_joint_step_deg
        ):
            chosen = smooth
    return chosen


def _solved_at(
    model: RobotModel, frames: Frames, targets: _Targets, psi: np.ndarray, b: int
) -> np.ndarray | None:
    """The joints (k, 6) of IK slot b with each target turned by its ψ (k,), or None where
    the slot has no solution at some target."""
    q = inverse_all(model, _flanges_at(frames, targets.positions, targets.rotations, psi))[:, b]
    return None if np.isnan(q).any() else q


def _steps(solution: ArmSolution) -> float:
    """The largest turn of any joint between neighbouring targets (degrees)."""
    return float(np.abs(np.diff(solution.joints_deg, axis=0)).max(initial=0.0))


@dataclass(frozen=True)
class _Moves:
    """Every move of the search between neighbouring targets, by state: a state is a sample
    of ψ in one branch, s = sample · NB + branch (S = M · NB states per target), and a move
    into state s comes from one of D shifts of ψ; (s, d) is flattened to s · D + d (the D
    moves into a state side by side, for the search's argmin over them).

    source : (S · D,) the state each move starts from (same branch, ψ shifted by d).
    cost : (k - 1, S · D) seconds, the move from target t to t + 1 (inf for a flip or a turn
        of ψ on a move that must keep it; NaN where either state has no solution).
    dq_multi : (k - 1, n_multi, S · D) degrees the multi-turn axes turn on it (the short way).
    """

    source: np.ndarray
    cost: np.ndarray
    dq_multi: np.ndarray


def _moves(
    J: np.ndarray,
    multi: np.ndarray,
    speed: np.ndarray,
    feed_time_s: np.ndarray,
    fixed_rotation_after: np.ndarray,
    spans: np.ndarray,
    config: RedundancyConfig,
) -> _Moves:
    """Every move's cost for every shift of ψ at once, from joints J (k, M, NB, 6) degrees.

    A move costs the time its slowest joint needs beyond the feed time (k - 1,) plus
    ``motion_weight`` times the summed joint times (joint speeds (6,) deg/s), in float32.
    spans : (k - 1,) program moves each move stands for: ψ may shift by up to
    ``max_rotation_step`` samples, and a joint turn by up to ``max_joint_step_deg``, per
    program move.
    """
    k, M, NB, _ = J.shape
    S = M * NB
    reach = config.max_rotation_step * int(spans.max(initial=1))
    shifts = np.arange(-reach, reach + 1)
    D = len(shifts)
    src_of = (np.arange(M)[:, None] - shifts[None, :]) % M  # (M, D) predecessor sample
    source = (src_of[:, None, :] * NB + np.arange(NB)[:, None]).reshape(S, D)
    into = np.repeat(np.arange(S), D).reshape(S, D)
    # Joint-major layout (6, k, S): the reductions over the joints are then elementwise.
    Jt = np.ascontiguousarray(J.reshape(k, S, 6).transpose(2, 0, 1), dtype=np.float32)
    shape = (k - 1, S, D)
    t_max = np.zeros(shape, dtype=np.float32)
    t_sum = np.zeros(shape, dtype=np.float32)
    jump = np.zeros(shape, dtype=bool)
    dq_multi = np.zeros((k - 1, int(multi.sum()), S, D))
    # One set of buffers for every joint: fresh pages for each temporary cost more than the
    # arithmetic on them.
    dq = np.empty(shape, dtype=np.float32)
    tmp = np.empty(shape, dtype=np.float32)
    over = np.empty(shape, dtype=bool)
    flip = (config.max_joint_step_deg * spans).astype(np.float32)[:, None, None]
    i_multi = 0
    for j in range(6):
        # dq = the state's joint - its predecessor's, (k - 1, S, D); both gathered, as a
        # subtraction broadcast over the short last axis runs slowly
        Jt[j, 1:].take(into, axis=1, out=dq, mode="clip")
        dq -= Jt[j, :-1].take(source, axis=1, out=tmp, mode="clip")
        if multi[j]:
            np.divide(dq, np.float32(360.0), out=tmp)
            np.round(tmp, out=tmp)
            tmp *= np.float32(360.0)
            dq -= tmp
            dq_multi[:, i_multi] = dq
            i_multi += 1
        adq = np.abs(dq, out=dq)
        jump |= np.greater(adq, flip, out=over)
        adq /= np.float32(speed[j])
        np.maximum(t_max, adq, out=t_max)
        t_sum += adq
    trans = np.subtract(t_max, feed_time_s[:, None, None].astype(np.float32), out=t_max)
    np.clip(trans, 0.0, None, out=trans)
    t_sum *= np.float32(config.motion_weight)
    trans += t_sum
    cost = trans.astype(np.float64)
    cost[jump] = np.inf
    cost[np.ix_(fixed_rotation_after, np.arange(S), shifts != 0)] = np.inf
    too_far = np.abs(shifts)[None, :] > config.max_rotation_step * spans[:, None]  # (k - 1, D)
    if too_far.any():
        cost[np.broadcast_to(too_far[:, None, :], shape)] = np.inf
    return _Moves(
        source=source.reshape(-1),
        cost=cost.reshape(k - 1, -1),
        dq_multi=dq_multi.reshape(k - 1, i_multi, -1),
    )


class _DeadEndError(Exception):
    """No state continues the path at ``target``. moves : (S,) bool, states reached by a
    finite move; qmin, qmax : (S, n_multi) the multi-turn axes' unwrapped travel so far."""

    def __init__(self, target: int, moves: np.ndarray, qmin: np.ndarray, qmax: np.ndarray):
        super().__init__(f"dead end at target {target}")
        self.target, self.moves, self.qmin, self.qmax = target, moves, qmin, qmax


def _best_path(
    state_cost: np.ndarray,
    moves: _Moves,
    start_multi: np.ndarray,
    lo_multi: np.ndarray,
    hi_multi: np.ndarray,
    margin: float,
) -> np.ndarray:
    """The cheapest state per target (k,) int, by dynamic programming over the targets.

    state_cost : (k, S) each state's own cost (inf: forbidden). start_multi : (n_multi, S)
    the multi-turn axes at the first target; lo_multi, hi_multi : (n_multi,) their limits.
    The multi-turn axes are followed unwrapped along each state's best predecessor: a state
    whose travel no longer fits the range for any whole number of turns is forbidden, one
    that fits only without the margin costs ``margin`` degrees of penalty. Raises _DeadEndError
    where no state is left.
    """
    # A loop over the targets on arrays of a few hundred values: its time is the number of
    # numpy calls, so every step is one call into a preallocated buffer where it can be, by
    # method (np.take's wrapper costs more than the gather) and without bounds checks
    # (mode="clip": every index is in range).
    k, S = state_cost.shape
    D = len(moves.source) // S
    n = len(start_multi)
    source = moves.source
    first = np.arange(S) * D  # the first move into each state
    totals = np.empty(S * D)
    by_state = totals.reshape(S, D)
    move = np.empty(S, dtype=np.intp)  # the best move into each state, flat (s, d)
    src = np.empty(S, dtype=np.intp)
    acc = state_cost[0].copy()  # (S,) cost of the best path to each state
    # Unwrapped value and running extremes of the multi-turn axes along each state's best
    # path, side by side: Q[0] current, 1 min, 2 max; (3, n_multi, 2, S), each value twice, for
    # the hard and the margin test below, so that no step broadcasts.
    Q = np.repeat(np.repeat(start_multi[None, :, None], 2, axis=2), 3, axis=0)
    back = np.zeros((k, S), dtype=np.intp)  # the shift each state is reached by
    # Turn fit as a bound on the span: for a range [lo, hi] the travel [qmin, qmax] fits some
    # whole number of turns iff qmax + 360·ceil((lo + g - qmin) / 360) <= hi - g; (n_multi, 2,
    # S) for g = 0 (hard) and g = margin.
    lo_g = np.repeat(np.stack([lo_multi, lo_multi + margin], axis=1)[..., None], S, axis=2)
    hi_g = np.repeat(np.stack([hi_multi, hi_multi - margin], axis=1)[..., None] + 1e-9, S, axis=2)
    span = np.empty((n, 2, S))
    fits = np.empty((n, 2, S), dtype=bool)
    margin_cost = _PENALTY * margin
    for t in range(1, k):
        acc.take(source, out=totals, mode="clip")
        totals += moves.cost[t - 1]
        arg = back[t]
        by_state.argmin(axis=1, out=arg)
        np.add(first, arg, out=move)
        source.take(move, out=src, mode="clip")
        Q = Q.take(src, axis=3, mode="clip")
        q, qmin, qmax = Q[0], Q[1], Q[2]
        q += moves.dq_multi[t - 1].take(move, axis=1, mode="clip")[:, None]
        np.minimum(qmin, q, out=qmin)
        np.maximum(qmax, q, out=qmax)
        np.subtract(lo_g, qmin, out=span)
        span /= 360.0
        span -= 1e-9
        np.ceil(span, out=span)  # the turns
        span *= 360.0
        span += qmax
        np.less_equal(span, hi_g, out=fits)
        fit = np.logical_and.reduce(fits, axis=0)  # (2, S)
        step = totals.take(move, mode="clip")
        step += state_cost[t]
        acc = np.where(fit[0], np.where(fit[1], step, step + margin_cost), np.inf)
        # fmin skips NaN: not below inf where every state is inf or NaN
        if not np.fmin.reduce(acc) < np.inf:
            raise _DeadEndError(t, np.isfinite(step), qmin[:, 0].T, qmax[:, 0].T)
    states = np.zeros(k, dtype=np.int64)
    states[-1] = np.argmin(acc)
    for t in range(k - 1, 0, -1):
        states[t - 1] = source[states[t] * D + int(back[t, states[t]])]
    return states


def _smoothed(psi: np.ndarray, fixed_after: np.ndarray, sigma: float) -> np.ndarray:
    """ψ (k,) unwrapped and Gaussian-smoothed along the path, still constant across the moves
    that must keep it (approach at the start, retract at the end)."""
    s = np.unwrap(psi)
    if sigma > 0 and len(s) >= 3:
        s = smooth_open(s, sigma)
    for t in np.flatnonzero(fixed_after):
        if t < len(s) // 2:
            s[: t + 1] = s[t + 1]
        else:
            s[t + 1 :] = s[t]
    return np.asarray(s)


@dataclass(frozen=True)
class _Candidate:
    joints: np.ndarray  # (k, 6) unwrapped, start turn not yet chosen
    psi: np.ndarray
    rotations: np.ndarray  # (k, 3, 3) targets turned by ψ
    branch: int


def _flanges_at(
    frames: Frames, positions: np.ndarray, rotations: np.ndarray, psi: np.ndarray
) -> np.ndarray:
    """Flange poses (k, 4, 4) for each target turned by its own ψ (k,)."""
    return _compose(frames, _target_matrices(positions, rotations) @ _rz(psi))


def _candidate(
    q: np.ndarray, psi: np.ndarray, rotations: np.ndarray, branch: int, multi: np.ndarray
) -> _Candidate:
    """Joints (k, 6) wrapped -> unwrapped along the path on the multi-turn axes."""
    dq = np.diff(q, axis=0)
    dq[:, multi] = wrap_deg(dq[:, multi])
    un = np.vstack([q[:1], q[:1] + np.cumsum(dq, axis=0)])
    Rz = _rz(psi)[:, :3, :3]
    return _Candidate(un, np.asarray(psi), rotations @ Rz, branch)


def _place_turns(q: np.ndarray, lo: np.ndarray, hi: np.ndarray, multi: np.ndarray) -> np.ndarray:
    """Shift each multi-turn axis by whole turns so its travel sits best inside its range."""
    q = q.copy()
    for j in np.flatnonzero(multi):
        qmin, qmax = q[:, j].min(), q[:, j].max()
        options = np.arange(-3, 4) * 360.0
        margins = np.minimum(qmin + options - lo[j], hi[j] - (qmax + options))
        q[:, j] += options[int(np.argmax(margins))]
    return q


def _margins(q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.asarray(np.minimum(q - lo, hi - q).min(axis=0))


def _finish(
    model: RobotModel,
    c: _Candidate,
    lo: np.ndarray,
    hi: np.ndarray,
    multi: np.ndarray,
    margin: float,
    sing: float,
) -> ArmSolution:
    q = _place_turns(c.joints, lo, hi, multi)
    per_target = np.minimum(q - lo, hi - q)  # (k, 6)
    margins = per_target.min(axis=0)
    abs_j5 = np.abs(q[:, 4])
    feasible = bool((per_target >= -1e-9).all())
    problems: list[str] = []
    for j in range(6):
        low = np.flatnonzero(per_target[:, j] < margin)
        if len(low):
            t = int(low[0])
            side = "-" if q[t, j] - lo[j] < hi[j] - q[t, j] else "+"
            limit = lo[j] if side == "-" else hi[j]
            problems.append(
                f"target {t}: {JOINT_NAMES[j]} {q[t, j]:.1f}° within {margin:g}° of "
                f"{side}{abs(limit):g}°"
            )
    weak = np.flatnonzero(abs_j5 < sing)
    if len(weak):
        t = int(weak[0])
        problems.append(f"target {t}: |J5| {abs_j5[t]:.1f}° under the {sing:g}° singularity margin")
    return ArmSolution(
        joints_deg=q,
        confdata=confdata(model, q),
        rotation_deg=np.rad2deg(c.psi),
        rotations=c.rotations,
        branch=c.branch,
        feasible=feasible,
        within_margins=feasible and not problems,
        margin_deg=margins,
        min_abs_j5_deg=float(abs_j5.min()),
        travel_deg=q.max(axis=0) - q.min(axis=0),
        problems=tuple(problems),
    )


def _violation(q: np.ndarray, lo: np.ndarray, hi: np.ndarray, multi: np.ndarray) -> np.ndarray:
    """Degrees (..., 6) beyond the limits of wrapped joint states (0 inside); multi-turn axes
    can always be brought inside by a turn, so they never violate here."""
    v = np.maximum(lo - q, q - hi)
    v[..., multi] = 0.0
    return np.asarray(np.where(np.isnan(q), np.inf, np.clip(v, 0.0, None)))


def _unreachable_message(
    model: RobotModel, J_t: np.ndarray, t: int, lo: np.ndarray, hi: np.ndarray, multi: np.ndarray
) -> str:
    """'target 212: J4 203.1° beyond +200° for every tool rotation' for the least bad state."""
    if np.isnan(J_t).all():
        return (
            f"target {t}: out of the {model.name}'s reach (no arm solution) for every tool rotation"
        )
    v = _violation(J_t, lo, hi, multi)  # (M, 8, 6)
    total = v.sum(axis=-1)
    m, b = np.unravel_index(int(np.argmin(total)), total.shape)
    j = int(np.argmax(v[m, b]))
    q = J_t[m, b, j]
    side, limit = ("+", hi[j]) if q > hi[j] else ("-", lo[j])
    return (
        f"target {t}: {JOINT_NAMES[j]} {q:.1f}° beyond {side}{abs(limit):g}° for every tool "
        "rotation"
    )


def _first_gap(usable: np.ndarray) -> int:
    """The target where the branch that lasts longest first has no usable state."""
    runs = [int(np.argmin(usable[:, b])) for b in range(usable.shape[1])]
    return max(runs)


def _no_single_branch_message(usable: np.ndarray) -> str:
    t = _first_gap(usable)
    return (
        f"target {t}: no single arm configuration reaches every target (each one fails at "
        "some target for every tool rotation)"
    )


def _dead_end_message(
    model: RobotModel,
    t: int,
    moves: np.ndarray,
    qmin: np.ndarray,
    qmax: np.ndarray,
    multi: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    config: RedundancyConfig,
) -> str:
    """Every target has solutions, but none continues the path at target t in one
    configuration: either a multi-turn axis would wind past its range or every move is a
    flip."""
    if moves.any():
        axes = np.flatnonzero(multi)
        travel = np.where(moves[..., None], qmax - qmin, np.inf)  # (M, 8, n_multi)
        best = np.unravel_index(int(np.argmin(travel.max(axis=-1))), moves.shape)
        i = int(np.argmax(travel[best] - (hi[axes] - lo[axes])))
        j = int(axes[i])
        span = float(travel[best][i])
        return (
            f"target {t}: {JOINT_NAMES[j]} travel {span:.1f}° beyond its "
            f"{lo[j]:g}..{hi[j]:g}° range for every tool rotation"
        )
    return (
        f"target {t}: no single arm configuration continues the path here (a joint would "
        f"jump more than {config.max_joint_step_deg:g}°, a flip) for every tool rotation"
    )
