"""Target spacing for the controller: thin the cutting targets and slow the feed where they
must stay dense.

An ABB controller stops a program whose targets come too close together in time for its path
planner (event 50078 "too many closely spaced positions"; the cure is a sparser trajectory,
../shared/docs/abb_controller_interface.md §6a). The limit is on targets per second: a move
of length d at speed v takes d / v, and that must be at least the cell's
``min_target_interval_s`` (UNVERIFIED default 0.04 s: 0.88 mm at the 22 mm/s feed). The loop
is planned at 0.5 mm; here (``thin_targets``) dynamic programming keeps the targets whose
straight moves stay within ``chord_tolerance_mm`` of every dropped target (and the tool axis,
interpolated between kept targets, within ``axis_tolerance_deg`` of the planned one) and
that take the least time: a move shorter than interval × feed is allowed, but runs slower
(speed d / interval), down to the minimum feed (``FeedLimits``). So on a smooth line the
targets are ≥ 0.88 mm apart at the full feed, and at a scallop tip the targets stay as dense
as the tolerance needs and the feed drops there. ``cutting_speeds`` then gives each move its
speed: the fastest the interval allows, on a grid of a few speeds (so the program names a few
speeddata), with the change from one move to the next bounded so the feed ramps down before
a slow stretch and up after it (the controller changes speed at the target, so the bound is
per target; long moves next to a slow stretch are split at planned targets so the ramp
does not slow a whole 8 mm move). The approach, plunge, the return to the
plunge point, the last overlap (fine point) and the retract targets are always kept. Where
even the minimum feed does not let targets be close enough for the tolerance, the longer move
is kept and the larger chord error reported (the caller decides what that means).

The moves then straddle the line (``straddle``): a straight move between two targets on a
curve lies inside it, up to its sagitta s at the middle. Each kept target is moved out of the
curve by half its moves' sagitta, so on an arc a move leaves the line by s/2 on either side
instead of s on one (the inner and outer tolerance band of APT's INTOL/OUTTOL): the same
targets and time. A shift that would take a move beyond the chord tolerance (or beyond its own
unmoved error), or a pose into the model, is not made; where neighbouring moves bulge to
opposite sides (from tooth to gap) a shared target cannot serve both fully, and further
passes balance the two, so on real trim lines the gain is about a third of the deviation,
not half.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from aligner_engine.nearest import segment_distance, segment_offset
from aligner_engine.toolpath.leads import CUT, OVERLAP, PLUNGE

_WINDOW = 16  # longest run of planned targets one thinned move may span (8 mm at 0.5 mm)
# Among target choices of about the same time, the one with fewer targets: a target is worth
# 1 ms (less load on the controller's planner, a shorter program).
_TARGET_COST_S = 1e-3
# Moves whose excess is certainly over 1 µm (the DP's resolution) are not measured in full
# (see thin_targets); they get this excess instead.
_PRUNE_MM = 1e-3
_PRUNED_MM = 1e3
# Passes of the straddle (see straddle). On the factory lines one pass takes the deviation's
# p95 from 0.104 to 0.081 mm, six to 0.071 (0.1 mm chord, the loop on the line); more gain
# nothing.
_STRADDLE_SWEEPS = 6


@dataclass(frozen=True)
class FeedLimits:
    """How fast each cutting move may run.

    feed_mm_s : the process feed, the speed of every move the spacing allows it for.
    min_interval_s : the controller's shortest time between consecutive targets (0: none).
    min_feed_mm_s : the slowest a cutting move may be programmed (where targets are dense).
    max_change_mm_s : bound on the change of speed from one cutting move to the next.
    step_mm_s : programmed speeds are feed − j·step (a few named speeddata, not one per move).
    """

    feed_mm_s: float
    min_interval_s: float
    min_feed_mm_s: float
    max_change_mm_s: float
    step_mm_s: float

    def __post_init__(self) -> None:
        for name in ("feed_mm_s", "min_feed_mm_s", "max_change_mm_s", "step_mm_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.min_interval_s >= 0:
            raise ValueError(f"min_interval_s must be ≥ 0, got {self.min_interval_s}")

    def floor(self, v: np.ndarray) -> np.ndarray:
        """The largest programmable speed ≤ v (elementwise): feed − j·step, or, below the
        grid's lowest positive step, v itself to 0.001 mm/s."""
        v = np.minimum(np.asarray(v, dtype=np.float64), self.feed_mm_s)
        j = np.ceil((self.feed_mm_s - v) / self.step_mm_s - 1e-9)
        grid = self.feed_mm_s - j * self.step_mm_s
        fine = np.floor(np.maximum(v, 1e-3) * 1e3 + 1e-6) / 1e3
        return np.asarray(np.where(grid > 0.5 * self.step_mm_s, grid, fine))

    def floor_of(self, v: float) -> float:
        """``floor`` of one speed, in Python floats (the same arithmetic, without numpy's cost
        per call: the speed ramps call it once per move, twice per pass)."""
        v = min(v, self.feed_mm_s)
        grid = (
            self.feed_mm_s
            - math.ceil((self.feed_mm_s - v) / self.step_mm_s - 1e-9) * self.step_mm_s
        )
        if grid > 0.5 * self.step_mm_s:
            return grid
        return math.floor(max(v, 1e-3) * 1e3 + 1e-6) / 1e3

    @property
    def slowest_mm_s(self) -> float:
        """The lowest speed programmed where the spacing asks for it: the smallest grid speed
        at or above the minimum feed (never above the feed)."""
        if self.min_feed_mm_s >= self.feed_mm_s:
            return self.feed_mm_s
        j = np.floor((self.feed_mm_s - self.min_feed_mm_s) / self.step_mm_s + 1e-9)
        return float(self.floor(np.array(self.feed_mm_s - j * self.step_mm_s)))

    @property
    def min_spacing_mm(self) -> float:
        """The shortest cutting move: min interval × the slowest speed."""
        return self.min_interval_s * self.slowest_mm_s

    def cap(self, d: np.ndarray) -> np.ndarray:
        """The fastest programmable speed (mm/s) of moves of length d (mm): the feed, or d over
        the minimum interval where that is slower."""
        d = np.asarray(d, dtype=np.float64)
        if self.min_interval_s <= 0:
            return np.full(d.shape, self.feed_mm_s)
        return self.floor(d / self.min_interval_s)


@dataclass(frozen=True)
class Thinning:
    """keep : (k,) bool over the planned targets. shift : (k, 3) how far each kept target is
    moved off its planned position so the moves straddle the line (0 for the others; see
    ``straddle``). chord_error_mm : (k,) distance of each planned target from the programmed
    move that passes it (for a kept one, its shift). axis_error_deg : (k,) the same for the
    interpolated tool axis."""

    keep: np.ndarray
    chord_error_mm: np.ndarray
    axis_error_deg: np.ndarray
    shift: np.ndarray


def _point_errors(
    positions: np.ndarray, axes: np.ndarray, inner: np.ndarray, start: np.ndarray, end: np.ndarray
) -> np.ndarray:
    """Chord and axis error (2, m) of the targets ``inner`` for the moves start -> end (m,)."""
    chord = segment_distance(positions[inner], positions[start], positions[end])
    s = (inner - start) / (end - start)
    a = (1 - s)[:, None] * axes[start] + s[:, None] * axes[end]
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    cos = np.clip(np.einsum("ij,ij->i", a, axes[inner]), -1.0, 1.0)
    return np.stack([chord, np.rad2deg(np.arccos(cos))])


def _deviations(
    positions: np.ndarray, axes: np.ndarray, i: np.ndarray, j: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Chord and axis error (m,) of every target strictly between i and j (flattened), with
    its index, for moves i -> j."""
    owner, inner = _inner_targets(i, j)
    return _point_errors(positions, axes, inner, i[owner], j[owner]), np.stack([owner, inner])


def _inner_targets(i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every target strictly inside the moves i -> j (m,), in order: (owner, index), the move
    (row of i) each lies in and its own index."""
    lengths = j - i - 1
    owner = np.repeat(np.arange(len(i)), lengths)
    offset = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    return owner, np.repeat(i, lengths) + 1 + offset


def _worst_deviations(
    positions: np.ndarray, axes: np.ndarray, i: np.ndarray, j: np.ndarray
) -> np.ndarray:
    """The largest chord and axis error (2, m) of the targets strictly between i and j of each
    move i -> j (0 for a move with none)."""
    worst = np.zeros((2, len(i)))
    spans = np.flatnonzero(j - i > 1)
    if len(spans):
        err, (owner, _) = _deviations(positions, axes, i[spans], j[spans])
        # owner runs in order, one run per move: the max of each run
        firsts = np.flatnonzero(np.diff(owner, prepend=-1))
        worst[:, spans] = np.maximum.reduceat(err, firsts, axis=1)
    return worst


def _move_excess(
    positions: np.ndarray,
    axes: np.ndarray,
    i: np.ndarray,
    j: np.ndarray,
    chord_tolerance_mm: float,
    axis_tolerance_deg: float,
    prune: bool,
) -> np.ndarray:
    """How far each move i -> j (m,) leaves the line beyond the tolerances (0 if within), in
    mm (the axis error weighted by chord tolerance / axis tolerance).

    prune : a move whose middle inner target alone is more than ``_PRUNE_MM`` beyond the
    tolerances is not measured further; its excess is ``_PRUNED_MM`` (a lower bound of the
    true excess, the middle target's, exceeds the µm the DP tells apart: see thin_targets).
    """
    scale = chord_tolerance_mm / max(axis_tolerance_deg, 1e-9)

    def excess_of(worst: np.ndarray) -> np.ndarray:
        return np.asarray(
            np.maximum(worst[0] - chord_tolerance_mm, 0.0)
            + np.maximum(worst[1] - axis_tolerance_deg, 0.0) * scale
        )

    measure = np.ones(len(i), dtype=bool)
    if prune:
        long = np.flatnonzero(j - i > 1)
        mid = (i[long] + j[long]) // 2
        bound = excess_of(_point_errors(positions, axes, mid, i[long], j[long]))
        measure[long[bound > _PRUNE_MM]] = False  # NaN bounds are measured
    out = np.full(len(i), _PRUNED_MM)
    out[measure] = excess_of(_worst_deviations(positions, axes, i[measure], j[measure]))
    return out


def thin_targets(
    positions: np.ndarray,
    axes: np.ndarray,
    kinds: tuple[str, ...],
    limits: FeedLimits,
    chord_tolerance_mm: float,
    axis_tolerance_deg: float,
    interferes: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
    straddle_line: bool = True,
) -> Thinning:
    """Choose the cutting targets to keep, and how far to move each (see the module
    docstring).

    positions : (k, 3), axes : (k, 3) of the planned program targets in order; kinds their
    roles. limits : the feed and the controller's interval (a move shorter than
    ``limits.min_spacing_mm`` is not taken where a longer one can be). interferes(indices,
    positions, axes) -> bool per planned target, for the pose the controller will pass there
    (interpolated at a dropped one, moved at a kept one); a dropped one that interferes is
    kept, a kept one is not moved. straddle_line : move the kept targets so the moves
    straddle the line (False: every target where it was planned).
    """
    k = len(positions)
    cut = np.array([kd in (PLUNGE, CUT, OVERLAP) for kd in kinds])
    first, last = int(np.argmax(cut)), int(k - 1 - np.argmax(cut[::-1]))
    moving = np.array([kd in (CUT, OVERLAP) for kd in kinds])
    keep = ~cut
    keep[first] = keep[last] = True
    # The return to the plunge point closes the loop exactly where it began: always a target.
    seam = [t for t, kd in enumerate(kinds) if kd == OVERLAP]
    if seam:
        keep[seam[0]] = True
    if last > first:
        # Candidate moves i -> i + w for w = 1..W, evaluated at once.
        idx = np.arange(first, last)
        W = min(_WINDOW, last - first)
        w = np.arange(1, W + 1)
        src = np.repeat(idx, W)
        dst = src + np.tile(w, len(idx))
        valid = dst <= last
        src, dst = src[valid], dst[valid]
        dist = np.linalg.norm(positions[dst] - positions[src], axis=1)
        table_d = np.zeros((last - first, W))
        table_t = np.zeros((last - first, W))  # its time at the fastest speed it may have
        table_d[src - first, dst - src - 1] = dist
        table_t[src - first, dst - src - 1] = dist / limits.cap(dist) + _TARGET_COST_S
        stops = sorted({first, last, *([seam[0]] if seam else [])})
        # First with the moves far beyond the tolerances pruned: while every target the DP
        # reaches is reached within the tolerances (to the µm its key resolves), a pruned
        # move, whose excess is more than that, cannot have been chosen anywhere, so the
        # result is the one with every move measured. Otherwise measure every move and plan
        # again.
        for prune in (True, False):
            table_x = np.full((last - first, W), np.inf)  # excess of the move i -> i + w
            table_x[src - first, dst - src - 1] = _move_excess(
                positions, axes, src, dst, chord_tolerance_mm, axis_tolerance_deg, prune
            )
            chosen = [
                _quickest_targets(
                    table_x, table_d, table_t, first, start, stop, limits.min_spacing_mm
                )
                for start, stop in itertools.pairwise(stops)
            ]
            if all(within for _, within in chosen):
                break
        for targets, _ in chosen:
            keep[targets] = True
        _split_ramps(positions, axes, keep, moving, limits, chord_tolerance_mm, axis_tolerance_deg)
    # The loop's fixed points stay where they were planned: the leads, the plunge point and
    # the return to it, the fine point at the end of the overlap.
    fixed = ~moving
    fixed[[first, last, *seam[:1]]] = True
    # Interpolated poses at dropped targets that interfere: keep those targets; moved kept
    # targets that interfere: leave them where they were planned. Again, until none does.
    shift = np.zeros_like(positions)
    for _ in range(10):
        shift = straddle(positions, keep, fixed, chord_tolerance_mm) if straddle_line else shift
        moved = positions + shift
        dropped = np.flatnonzero(~keep)
        shifted = np.flatnonzero(keep & np.any(shift != 0.0, axis=1))
        if interferes is None or len(dropped) + len(shifted) == 0:
            break
        p_i, a_i = _interpolated(moved, axes, keep, dropped)
        idx = np.concatenate([dropped, shifted])
        hit = interferes(
            idx, np.concatenate([p_i, moved[shifted]]), np.concatenate([a_i, axes[shifted]])
        )
        if not hit.any():
            break
        keep[dropped[hit[: len(dropped)]]] = True
        fixed[shifted[hit[len(dropped) :]]] = True
    chord, axis_err = _errors(positions + shift, axes, keep)
    chord[keep] = np.linalg.norm(shift[keep], axis=1)
    return Thinning(keep, chord, axis_err, shift)


def straddle(
    positions: np.ndarray, keep: np.ndarray, fixed: np.ndarray, tolerance_mm: float
) -> np.ndarray:
    """How far (k, 3) to move each kept target of the planned ones positions : (k, 3) (keep,
    fixed : (k,) bool) so the straight moves between them straddle the planned line.

    Each move's worst dropped target lies off it by a vector e (on a curve: its sagitta,
    towards the outside); a kept target moves by a quarter of each of its two moves' e, so on
    an arc both ends of a move go out by s/2 and the move leaves the line by s/2 at its middle
    and at its ends. Where neighbouring moves bulge to opposite sides the two quarters cancel
    and leave each move off the line by most of its e, so the pass is repeated on what is
    left (``_STRADDLE_SWEEPS`` in all): each move's band runs from its ends' planned positions
    to its worst inner target, and each end moves by half of what would bring each of its two
    moves to the middle of its band (on an arc, after the first pass, nothing: it is balanced).
    The shift is undone at both ends of any move it takes further from the line (its targets,
    inner and ends) than tolerance_mm, or than the move was unmoved if that is more (a turn the
    other way: an S bend), until none does. Fixed targets do not move.
    """
    kept = np.flatnonzero(keep)
    shift = np.zeros_like(positions)
    if len(kept) < 3:
        return shift
    a, b = kept[:-1], kept[1:]
    s = np.zeros((len(kept), 3))
    offsets_for = largest_offsets(positions, a, b)
    before, worst = offsets_for(s)
    still = fixed[kept]
    # A move's band reaches its ends' planned positions: on average, half of both shifts; next
    # to a fixed end, the whole shift of the other (the fixed one has none).
    end_share = np.where(still[:-1] | still[1:], 1.0, 0.5)[:, None]
    for _ in range(_STRADDLE_SWEEPS):
        centre = (worst - (s[:-1] + s[1:]) * end_share) / 2
        s[1:] += centre / 2
        s[:-1] += centre / 2
        s[still] = 0.0
        after, worst = offsets_for(s)
    for _ in range(len(kept)):
        ends_moved = np.maximum(np.linalg.norm(s[:-1], axis=1), np.linalg.norm(s[1:], axis=1))
        worse = np.maximum(after, ends_moved) > np.maximum(before, tolerance_mm) + 1e-9
        if not worse.any():
            break
        s[:-1][worse] = 0.0
        s[1:][worse] = 0.0
        after, _ = offsets_for(s)
    shift[kept] = s
    return shift


def largest_offsets(
    positions: np.ndarray, a: np.ndarray, b: np.ndarray
) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """For the moves a -> b (n,): a function of end_shift (n + 1, 3), how far their ends are
    moved (move i runs from end i to end i + 1), giving the largest distance (n,) of a target
    strictly inside each move from it, and that target's offset (n, 3) from it (0 for a move
    with none). The moves' inner targets are found once: the straddle asks for every pass."""
    owner, inner = _inner_targets(a, b)
    points = positions[inner]
    starts, ends = positions[a][owner], positions[b][owner]
    firsts = np.flatnonzero(np.diff(owner, prepend=-1))  # owner runs in order, one per move
    moves = owner[firsts]

    def offsets_for(end_shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        largest, vector = np.zeros(len(a)), np.zeros((len(a), 3))
        if len(inner) == 0:
            return largest, vector
        offsets = segment_offset(
            points, starts + end_shift[:-1][owner], ends + end_shift[1:][owner]
        )
        norm = np.linalg.norm(offsets, axis=1)
        largest[moves] = np.maximum.reduceat(norm, firsts)
        at = np.flatnonzero(norm == largest[owner])
        at = at[np.diff(owner[at], prepend=-1) != 0]  # the first of equals, one per move
        vector[owner[at]] = offsets[at]
        return largest, vector

    return offsets_for


def _quickest_targets(
    table_x: np.ndarray,
    table_d: np.ndarray,
    table_t: np.ndarray,
    first: int,
    start: int,
    stop: int,
    min_spacing_mm: float,
) -> tuple[list[int], bool]:
    """The targets to keep from ``start`` to ``stop`` (both kept): by dynamic programming,
    the sequence whose worst move leaves the line least beyond the tolerances, and among
    those the quickest (table_t: each move's time, plus the cost of a target); every move at
    least ``min_spacing_mm`` long where the stretch allows it (a move may be shorter only when
    no longer one reaches the stop). Also whether every target the DP reached, it reached
    within the tolerances (to the µm the key resolves, in under 1e4 s)."""
    n = stop - start
    W = table_x.shape[1]
    # The candidate moves into each start + j (rows j - 1), from start + j - w for w = W..1
    # (earliest first, as the tie-break wants), gathered at once; none from before start.
    w = np.arange(W, 0, -1)
    src = np.arange(1, n + 1)[:, None] - w[None, :]  # (n, W)
    exists = src >= 0
    rows = np.where(exists, start + src - first, 0)
    cols = np.broadcast_to(w - 1, src.shape)
    move_x = np.where(exists, table_x[rows, cols], np.inf)
    move_t = table_t[rows, cols]
    long_x = np.where(table_d[rows, cols] < min_spacing_mm, np.inf, move_x)
    # The loop runs over Python floats: ~W candidates at each of a few hundred targets, where
    # numpy's cost per call would dominate. The arithmetic is the vectorised one's, candidate
    # for candidate: round() of a float is half-to-even like np.round, and the first least key
    # wins like np.argmin.
    inf = math.inf
    worst = [inf] * (n + 1)  # best worst-excess reaching start + j
    elapsed = [0.0] * (n + 1)  # the time of that sequence
    prev = [-1] * (n + 1)
    worst[0] = 0.0
    within = True
    isfinite = math.isfinite
    long_rows, move_rows, t_rows = long_x.tolist(), move_x.tolist(), move_t.tolist()
    nan_t = np.isnan(move_t).any(axis=1).tolist()

    def least(i0: int, lo: int, xs: list[float], ts: list[float], skip: float) -> tuple[float, int]:
        """The first least key of the candidates c = lo..W-1 (from i0 + c) and its c (-1:
        none), leaving out those with x ≥ skip."""
        best_key, best_c = inf, -1
        for c in range(lo, W):
            x = xs[c]
            if x >= skip:
                continue
            wi = worst[i0 + c]
            cand = wi if wi >= x else x  # np.maximum: NaN if x is NaN
            if not isfinite(cand):
                continue
            # Lexicographic: least worst excess (to 1 µm), then least time (a program is
            # minutes at most, far under the 1e4 s one µm of excess weighs).
            key = round(cand * 1e3) * 1e4 + (elapsed[i0 + c] + ts[c])
            if key < best_key:
                best_key, best_c = key, c
            elif key != key:  # np.argmin picks a NaN: no move is taken
                return inf, -1
        return best_key, best_c

    for j in range(1, n + 1):
        lo = max(0, W - j)  # candidates from before start do not exist
        i0 = j - W  # the source of column 0
        xs = long_rows[j - 1]
        if j == n and not any(isfinite(worst[i0 + c]) and isfinite(xs[c]) for c in range(lo, W)):
            xs = move_rows[j - 1]  # into the stop: short only if nothing longer ends there
        ts = t_rows[j - 1]
        # A move 0.1 m beyond the tolerances (the pruned ones) has a key of at least 1e9 (the
        # times are ≥ 0): it can only be the least where no other key is under that, so it
        # is looked at only then (and wherever a time is NaN, as np.argmin would).
        skip = inf if nan_t[j - 1] else 1e2
        best_key, best_c = least(i0, lo, xs, ts, skip)
        if skip < inf and not best_key < 1e9:
            best_key, best_c = least(i0, lo, xs, ts, inf)
        if best_c >= 0:
            i = i0 + best_c
            wi, x = worst[i], xs[best_c]
            worst[j] = wi if wi >= x else x
            elapsed[j] = elapsed[i] + ts[best_c]
            prev[j] = i
            within = within and best_key < 1e4
    if prev[n] < 0:  # no sequence of valid moves: keep every target of the stretch
        return list(range(start, stop + 1)), within
    out, j = [], n
    while j > 0:
        out.append(start + j)
        j = prev[j]
    return [start, *out[::-1]], within


def _neighbours(keep: np.ndarray, dropped: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    kept = np.flatnonzero(keep)
    pos = np.searchsorted(kept, dropped)
    return kept[pos - 1], kept[pos]


def _interpolated(
    positions: np.ndarray, axes: np.ndarray, keep: np.ndarray, dropped: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Where the controller's straight move puts the TCP and the tool axis at each dropped
    target (position on the chord, axis interpolated by the share of the move)."""
    a, b = _neighbours(keep, dropped)
    s = (dropped - a) / (b - a)
    p = (1 - s)[:, None] * positions[a] + s[:, None] * positions[b]
    ax = (1 - s)[:, None] * axes[a] + s[:, None] * axes[b]
    return p, ax / np.linalg.norm(ax, axis=1, keepdims=True)


def _errors(
    positions: np.ndarray, axes: np.ndarray, keep: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    chord = np.zeros(len(positions))
    axis_err = np.zeros(len(positions))
    dropped = np.flatnonzero(~keep)
    if len(dropped):
        a, b = _neighbours(keep, dropped)
        chord[dropped] = segment_distance(positions[dropped], positions[a], positions[b])
        _, ax = _interpolated(positions, axes, keep, dropped)
        cos = np.clip(np.einsum("ij,ij->i", ax, axes[dropped]), -1.0, 1.0)
        axis_err[dropped] = np.rad2deg(np.arccos(cos))
    return chord, axis_err


def cutting_speeds(positions: np.ndarray, kinds: tuple[str, ...], limits: FeedLimits) -> np.ndarray:
    """Speed (k,) mm/s of the move ending at each cutting target (cut, overlap) of the
    programmed targets positions : (k, 3); NaN at the others (the caller sets the approach,
    plunge and retract speeds).

    Each move runs at the fastest programmable speed its length allows (``FeedLimits.cap``:
    at least ``min_interval_s`` from target to target), and no move differs from the one
    before it by more than ``max_change_mm_s``: a forward pass bounds the speeding up, a
    backward pass the slowing down. Both only lower speeds, so every move keeps its interval.
    The run starts after the plunge, a fine point (the controller accelerates from standstill
    itself)."""
    speed = np.full(len(positions), np.nan)
    cut = np.flatnonzero([kd in (CUT, OVERLAP) for kd in kinds])
    if len(cut) == 0:
        return speed
    speed[cut] = _ramped(
        limits.cap(np.linalg.norm(positions[cut] - positions[cut - 1], axis=1)), limits
    )
    return speed


def _ramped(cap: np.ndarray, limits: FeedLimits) -> np.ndarray:
    v = cap.tolist()
    dv = limits.max_change_mm_s
    for m in range(1, len(v)):
        v[m] = min(v[m], limits.floor_of(v[m - 1] + dv))
    for m in range(len(v) - 1, 0, -1):
        v[m - 1] = min(v[m - 1], limits.floor_of(v[m] + dv))
    return np.asarray(v)


def _split_ramps(
    positions: np.ndarray,
    axes: np.ndarray,
    keep: np.ndarray,
    cut: np.ndarray,
    limits: FeedLimits,
    chord_tolerance_mm: float,
    axis_tolerance_deg: float,
) -> None:
    """Keep more planned targets (in place) where a long move runs slower than its length
    allows only because a neighbour is slow (the ramp into or out of a slow stretch): a piece
    as short as its speed allows is split off at the slow end, so the rest may run one step
    faster; repeated until no move gains. A split that would take the two shorter moves
    further from the line than the tolerances (or the move's own error) is not made. Without
    this, the move before a scallop tip could run its whole length at the ramp's lowest
    speed."""
    if limits.min_interval_s <= 0:
        return
    T = limits.min_interval_s
    for _ in range(int(np.ceil(limits.feed_mm_s / limits.max_change_mm_s)) + 2):
        kept = np.flatnonzero(keep)
        moving = cut[kept]
        moving[0] = False  # the move into the first kept target starts nowhere
        idx = np.flatnonzero(moving)  # positions in `kept` of targets ending a cutting move
        if len(idx) < 2:
            return
        ends, starts = kept[idx], kept[idx - 1]
        d = np.linalg.norm(positions[ends] - positions[starts], axis=1)
        cap = limits.cap(d)
        v = _ramped(cap, limits)
        # The moves are independent within a round (each looks only at its own targets and
        # the speeds at the round's start): all of them at once.
        slow = np.flatnonzero((v < cap) & (ends - starts >= 2))
        if len(slow) == 0:
            return
        before = np.where(slow > 0, v[np.maximum(slow - 1, 0)], np.inf)
        after = np.where(slow + 1 < len(v), v[np.minimum(slow + 1, len(v) - 1)], np.inf)
        at_start = before <= after  # slow at the start: split just past a, else before b
        a, b = starts[slow], ends[slow]
        owner, inner = _inner_targets(a, b)
        near_end = np.where(at_start[owner], a[owner], b[owner])
        far_end = np.where(at_start[owner], b[owner], a[owner])
        far = np.linalg.norm(positions[inner] - positions[near_end], axis=1)
        rest = np.linalg.norm(positions[far_end] - positions[inner], axis=1)
        speed = v[slow][owner]
        ok = (far >= speed * T) & (rest >= (speed + limits.max_change_mm_s) * T)
        cand = np.flatnonzero(ok)
        ok[cand] = _split_within(
            positions, axes, a, b, owner[cand], inner[cand], chord_tolerance_mm, axis_tolerance_deg
        )
        found = np.flatnonzero(ok)
        if len(found) == 0:
            return
        # Per move, the candidate nearest its slow end.
        key = np.where(at_start[owner[found]], inner[found], -inner[found])
        order = np.lexsort((key, owner[found]))
        first = order[np.diff(owner[found][order], prepend=-1) != 0]
        keep[inner[found[first]]] = True


def _split_within(
    positions: np.ndarray,
    axes: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    move: np.ndarray,
    split: np.ndarray,
    chord_tolerance_mm: float,
    axis_tolerance_deg: float,
) -> np.ndarray:
    """For each candidate split target split (m,) of the move a[move] -> b[move] (moves a -> b
    (n,)): whether the moves a -> t and t -> b stay within the tolerances, or within the
    move's own errors if those are larger."""
    own = _worst_deviations(positions, axes, a, b)
    chord_lim = np.maximum(chord_tolerance_mm, own[0]) + 1e-9
    axis_lim = np.maximum(axis_tolerance_deg, own[1]) + 1e-9
    w = np.maximum(
        _worst_deviations(positions, axes, a[move], split),
        _worst_deviations(positions, axes, split, b[move]),
    )
    return np.asarray((w[0] <= chord_lim[move]) & (w[1] <= axis_lim[move]))


@dataclass(frozen=True)
class SlowStretch:
    """A run of consecutive cutting moves slower than the feed.

    first / last : indices of the targets ending its first and last move; length_mm : the
    moves' length; min_feed_mm_s : the slowest of them; extra_s : the time the stretch takes
    beyond running it at the feed."""

    first: int
    last: int
    length_mm: float
    min_feed_mm_s: float
    extra_s: float


def slow_stretches(
    positions: np.ndarray, kinds: tuple[str, ...], speed: np.ndarray, feed_mm_s: float
) -> tuple[SlowStretch, ...]:
    """The runs of cutting moves (cut, overlap) whose speed is below ``feed_mm_s``."""
    cut = np.array([kd in (CUT, OVERLAP) for kd in kinds])
    slow = cut & (np.nan_to_num(speed, nan=feed_mm_s) < feed_mm_s - 1e-9)
    d = np.zeros(len(positions))
    d[1:] = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], slow.astype(np.int8), [0]])))
    out = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        run = slice(int(a), int(b))
        out.append(
            SlowStretch(
                first=int(a),
                last=int(b) - 1,
                length_mm=float(d[run].sum()),
                min_feed_mm_s=float(speed[run].min()),
                extra_s=float((d[run] / speed[run] - d[run] / feed_mm_s).sum()),
            )
        )
    return tuple(out)
