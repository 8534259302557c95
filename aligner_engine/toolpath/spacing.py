"""Target spacing for the controller: thin the cutting targets to what its path planner takes.

An ABB controller stops a program whose targets come too close together for its path planner
(event 50078 "too many closely spaced positions"; the cure is a sparser trajectory,
../shared/docs/abb_controller_interface.md §6a). The loop is planned at 0.5 mm, 44 targets/s
at 22 mm/s; here the cutting targets are thinned so that consecutive targets are at least
``min_spacing_mm`` apart (the cell's ``min_target_interval_s`` × feed, UNVERIFIED default) while
the straight moves between kept targets stay within ``chord_tolerance_mm`` of every dropped
target and the tool axis, interpolated between kept targets, within ``axis_tolerance_deg`` of
the planned one: dynamic programming keeps the fewest targets whose worst move departs least
from those tolerances. The approach, plunge, the return to the plunge point, the last
overlap (fine point) and the retract targets are always kept. Where the spacing forces a
longer move than the tolerance allows, the move is kept anyway and the larger chord error is
reported (the caller decides what that means).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from aligner_engine.toolpath.leads import CUT, OVERLAP, PLUNGE

_WINDOW = 16  # longest run of planned targets one thinned move may span (8 mm at 0.5 mm)


@dataclass(frozen=True)
class Thinning:
    """keep : (k,) bool over the planned targets. chord_error_mm : (k,) distance of each
    target from the programmed move that passes it (0 for kept ones). axis_error_deg : (k,)
    the same for the interpolated tool axis."""

    keep: np.ndarray
    chord_error_mm: np.ndarray
    axis_error_deg: np.ndarray


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.einsum("...j,...j->...", p - a, ab) / np.maximum(
        np.einsum("...j,...j->...", ab, ab), 1e-12
    )
    foot = a + np.clip(t, 0.0, 1.0)[..., None] * ab
    return np.asarray(np.linalg.norm(p - foot, axis=-1))


def _deviations(
    positions: np.ndarray, axes: np.ndarray, i: np.ndarray, j: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Chord and axis error (m,) of every target strictly between i and j (flattened), with
    its index, for moves i -> j."""
    lengths = j - i - 1
    owner = np.repeat(np.arange(len(i)), lengths)
    start = np.repeat(i, lengths)
    offset = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    inner = start + 1 + offset
    end = np.repeat(j, lengths)
    chord = _segment_distance(positions[inner], positions[start], positions[end])
    s = (inner - start) / (end - start)
    a = (1 - s)[:, None] * axes[start] + s[:, None] * axes[end]
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    cos = np.clip(np.einsum("ij,ij->i", a, axes[inner]), -1.0, 1.0)
    return np.stack([chord, np.rad2deg(np.arccos(cos))]), np.stack([owner, inner])


def thin_targets(
    positions: np.ndarray,
    axes: np.ndarray,
    kinds: tuple[str, ...],
    min_spacing_mm: float,
    chord_tolerance_mm: float,
    axis_tolerance_deg: float,
    interferes: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> Thinning:
    """Choose the cutting targets to keep (see the module docstring).

    positions : (k, 3), axes : (k, 3) of the planned program targets in order; kinds their
    roles. interferes(indices, positions, axes) -> bool per dropped target, for the pose the
    controller will pass there (interpolated); an interfering one is kept.
    """
    k = len(positions)
    cut = np.array([kd in (PLUNGE, CUT, OVERLAP) for kd in kinds])
    first, last = int(np.argmax(cut)), int(k - 1 - np.argmax(cut[::-1]))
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
        err, (owner, _) = _deviations(positions, axes, src, dst)
        worst = np.zeros((2, len(src)))
        np.maximum.at(worst[0], owner, err[0])
        np.maximum.at(worst[1], owner, err[1])
        # How far each candidate move leaves the line beyond the tolerances (0 if within).
        excess = np.maximum(worst[0] - chord_tolerance_mm, 0.0) + np.maximum(
            worst[1] - axis_tolerance_deg, 0.0
        ) * (chord_tolerance_mm / max(axis_tolerance_deg, 1e-9))
        dist = np.linalg.norm(positions[dst] - positions[src], axis=1)
        table_x = np.full((last - first, W), np.inf)  # excess of the move i -> i + w
        table_d = np.zeros((last - first, W))
        table_x[src - first, dst - src - 1] = excess
        table_d[src - first, dst - src - 1] = dist
        stops = sorted({first, last, *([seam[0]] if seam else [])})
        for start, stop in itertools.pairwise(stops):
            for t in _fewest_targets(table_x, table_d, first, start, stop, min_spacing_mm):
                keep[t] = True
    # Interpolated poses at dropped targets that interfere: keep those targets, again.
    for _ in range(10):
        chord, axis_err = _errors(positions, axes, keep)
        dropped = np.flatnonzero(~keep)
        if interferes is None or len(dropped) == 0:
            break
        p_i, a_i = _interpolated(positions, axes, keep, dropped)
        hit = interferes(dropped, p_i, a_i)
        if not hit.any():
            break
        keep[dropped[hit]] = True
    chord, axis_err = _errors(positions, axes, keep)
    return Thinning(keep, chord, axis_err)


def _fewest_targets(
    table_x: np.ndarray,
    table_d: np.ndarray,
    first: int,
    start: int,
    stop: int,
    min_spacing_mm: float,
) -> list[int]:
    """The targets to keep from ``start`` to ``stop`` (both kept): by dynamic programming,
    the sequence whose worst move leaves the line least beyond the tolerances, and among
    those the one with the fewest targets; every move at least ``min_spacing_mm`` long where
    the stretch allows it (a move may be shorter only when no longer one reaches the stop)."""
    n = stop - start
    W = table_x.shape[1]
    worst = np.full(n + 1, np.inf)  # best worst-excess reaching start + j
    count = np.zeros(n + 1, dtype=np.int64)
    prev = np.full(n + 1, -1, dtype=np.int64)
    worst[0] = 0.0
    for j in range(1, n + 1):
        lo = max(0, j - W)
        i = np.arange(lo, j)
        rows = start + i - first
        x = table_x[rows, j - i - 1]
        short = table_d[rows, j - i - 1] < min_spacing_mm
        if j < n:
            x = np.where(short, np.inf, x)
        else:
            # Into the stop: a short move only if nothing longer can end there.
            long_ok = np.isfinite(np.where(short, np.inf, np.maximum(worst[i], x)))
            if long_ok.any():
                x = np.where(short, np.inf, x)
        cand = np.maximum(worst[i], x)
        # Lexicographic: least worst excess (to 1 µm), then fewest targets.
        key = np.round(cand * 1e3) * 1e6 + count[i]
        key[~np.isfinite(cand)] = np.inf
        best = int(np.argmin(key))
        if np.isfinite(key[best]):
            worst[j], count[j], prev[j] = cand[best], count[i[best]] + 1, i[best]
    if prev[n] < 0:  # no sequence of valid moves: keep every target of the stretch
        return list(range(start, stop + 1))
    out, j = [], n
    while j > 0:
        out.append(start + j)
        j = int(prev[j])
    return [start, *out[::-1]]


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
        chord[dropped] = _segment_distance(positions[dropped], positions[a], positions[b])
        _, ax = _interpolated(positions, axes, keep, dropped)
        cos = np.clip(np.einsum("ij,ij->i", ax, axes[dropped]), -1.0, 1.0)
        axis_err[dropped] = np.rad2deg(np.arccos(cos))
    return chord, axis_err
