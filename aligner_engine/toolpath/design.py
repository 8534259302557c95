"""From the trim line as designed (the points a factory sends) to the loop the cutter follows.

``fit_loop(surface, points, config)``:

1. **Off the model**: a point farther than ``on_surface_tolerance_mm`` from the surface is an
   outlier (a cut point must lie on the model).
2. **Stray points, by statistics**: each remaining point is predicted from its neighbours three
   ways — the chord of its two neighbours, the ray continuing the two points before it, the
   ray continuing the two after it — and its residual is the smallest of the three. A smooth
   stretch, the flank of a scallop and the tip of a V-shaped scallop each have one predictor
   that passes through the point (the tip lies on the continuation of either flank), so a
   genuine scallop leaves a residual of the order of the export noise; a lone point that left
   the line has none. The noise scale is read from the data (1.4826 × the median residual,
   MAD); a point is dropped when its residual is a local peak beyond ``outlier_mad_factor``
   times that scale and beyond ``outlier_floor_mm`` (0.5 mm: a point that close to its
   neighbours' prediction may be the design, and following it costs at most that much).
   Repeated, so a dropped point's neighbours are judged again.
3. **Gaps**: a step longer than ``gap_mm`` between consecutive kept points is a missing
   stretch. Up to ``max_bridge_fraction`` of the loop is bridged by a cubic Hermite curve that
   meets both ends with the line's direction there (fitted over 6 mm of each side), shaped
   like the arc the two directions ask, put on the surface; the bridged points are marked.
   A larger gap is a line open at the scan border: refused with one line.
4. **Corners kept, noise removed**: corners (turn above ``corner_angle_deg`` over
   ``corner_scale_mm`` either side: scallop tips, cusps) are found and pinned; the stretches
   between them are smoothed by a Gaussian as wide as the noise read from the line asks,
   put back on the surface, and resampled at ``spacing_mm`` or closer so every corner is a
   loop point. A step on a curve lies inside it by its sagitta, so each loop point moves out
   by a quarter of each of its steps' (``straddle_loop``): the steps straddle the smoothed
   line, as the thinned moves straddle the loop (spacing.straddle). The cutter centre
   follows the line; the controller's corner zone rounds what the robot cannot turn sharply
   (within its zone radius).
5. **Where the line turns tighter than the cutter allows**: with a lateral offset y of the
   tool centre from the line (the cutter's side on the line), a stretch whose radius of
   curvature is below |y| has no offset curve the tool centre can follow; there the line is
   rounded (curvature-limited smoothing, only at those points) until its radius is |y|, and
   the tool centre follows that envelope. Where the planner finds the tool cannot follow the
   loop at all (interference no tilt clears, a tool-axis turn too fast for the robot),
   ``retreat`` smooths the loop there, more each time, and the deviation is measured again.
6. **Deviation from the design**: for every designed point (outliers excluded), the distance
   to the loop; for every loop point the distance to the designed line (bridged stretches
   have none). Reported as max, p95 and the spots beyond the tolerance.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from aligner_engine.errors import AlignerInputError
from aligner_engine.nearest import distance_to_closed, nearest, segment_distance
from aligner_engine.toolpath.smoothing import (
    closed_arc_length,
    densify_closed,
    periodic_window,
    resample_closed,
    smooth_closed,
)
from aligner_engine.toolpath.spacing import largest_offsets


class _Projects(Protocol):
    def project(self, points: np.ndarray) -> Any: ...


@dataclass(frozen=True)
class DesignConfig:
    """Tunables of ``fit_loop`` (see the module docstring for what each step does).

    spacing_mm : step of the loop between corners (0.5 mm).
    on_surface_tolerance_mm : a point farther than this from the model is off the model.
    max_outlier_fraction : more outliers than this share and the line is not usable.
    outlier_mad_factor / outlier_floor_mm / outlier_passes : the stray-point test.
    gap_mm : a step longer than this between kept points is a missing stretch (factory exports
        space points up to ~5.5 mm apart on straight stretches).
    max_bridge_fraction : the largest share of the loop that may be bridged (default 25 %).
    corner_angle_deg / corner_scale_mm : what counts as a corner to keep.
    curve_smoothing_sigma_mm / smoothing_per_noise : Gaussian (arc length) against export
        jitter, between corners: ``smoothing_per_noise`` × the noise read from the line, at
        least 0.1 mm, at most ``curve_smoothing_sigma_mm`` (a clean line is barely touched).
    min_turn_radius_mm : tightest radius the tool centre may follow; None: |lateral offset|.
    straddle_loop : move the loop's points so its steps straddle the smoothed line (False:
        every loop point on it).
    """

    spacing_mm: float = 0.5
    on_surface_tolerance_mm: float = 0.5
    max_outlier_fraction: float = 0.1
    outlier_mad_factor: float = 8.0
    outlier_floor_mm: float = 0.5
    outlier_passes: int = 6
    gap_mm: float = 6.0
    max_bridge_fraction: float = 0.25
    corner_angle_deg: float = 40.0
    corner_scale_mm: float = 1.0
    curve_smoothing_sigma_mm: float = 0.3
    smoothing_per_noise: float = 3.0
    min_turn_radius_mm: float | None = None
    straddle_loop: bool = True


@dataclass(frozen=True)
class Gap:
    """A bridged missing stretch: between input points ``after`` and ``before`` (indices of
    the sent curve), straight distance ``chord_mm``, bridge length ``length_mm``."""

    after: int
    before: int
    chord_mm: float
    length_mm: float


@dataclass(frozen=True)
class LoopFit:
    """The loop and how it relates to the design.

    loop : (n, 3) float64 on the surface. loop_bridged : (n,) bool, on a bridge.
    loop_deviation_mm : (n,) distance of each loop point to the designed line (NaN on bridges).
    loop_source : (n,) int, nearest designed point (input index) of each loop point.
    design_deviation_mm : (m,) per sent point, distance to the loop (NaN for outliers).
    off_surface : (m,) bool; stray : (m,) bool (the outliers, by cause).
    input_distance_mm : (m,) distance of each sent point to the surface.
    gaps : the bridged stretches. noise_mm : robust noise scale of the sent line.
    min_turn_radius_mm : the radius limit applied (0: none). n_corners : corners kept.
    design : (k, 3) the designed line the loop was fitted to (kept points and bridges, in
    order); design_bridged : (k,) bool, its bridge points. n_retreats : local retreats of the
    loop where the tool could not follow the design (see ``retreat``). bridge_rank : the
    bridge shape used (0: the least bending). n_detours : steps a bridge was moved aside
    from material the tool could not clear (see ``detour``).
    """

    loop: np.ndarray
    loop_bridged: np.ndarray
    loop_deviation_mm: np.ndarray
    loop_source: np.ndarray
    design_deviation_mm: np.ndarray
    off_surface: np.ndarray
    stray: np.ndarray
    input_distance_mm: np.ndarray
    gaps: tuple[Gap, ...]
    noise_mm: float
    min_turn_radius_mm: float
    n_corners: int
    design: np.ndarray
    design_bridged: np.ndarray
    n_retreats: int = 0
    bridge_rank: int = 0
    n_detours: int = 0

    @property
    def outliers(self) -> np.ndarray:
        return np.asarray(self.off_surface | self.stray)

    @property
    def bridged_length_mm(self) -> float:
        return float(sum(g.length_mm for g in self.gaps))


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.asarray(v / np.maximum(n, 1e-12))


def _ray_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of p from the ray that starts at b and continues the step a -> b for two more
    such steps or 1 mm, whichever is longer (a line goes on about as it came, and a scallop
    tip lies within a step or so of the last point of its flank)."""
    d = b - a
    dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
    t = np.einsum("ij,ij->i", p - b, d) / dd
    reach = np.maximum(2.0, 1.0 / np.sqrt(dd))
    return np.asarray(np.linalg.norm(p - (b + np.clip(t, 0.0, reach)[:, None] * d), axis=1))


def line_residuals(points: np.ndarray) -> np.ndarray:
    """(n,) smallest distance of each point of a closed polyline (n, 3) from its three
    neighbour predictions: the chord of its neighbours, the ray continuing the two points
    before it, the ray continuing the two after it."""
    prev1, prev2 = np.roll(points, 1, axis=0), np.roll(points, 2, axis=0)
    next1, next2 = np.roll(points, -1, axis=0), np.roll(points, -2, axis=0)
    chord = segment_distance(points, prev1, next1)
    left = _ray_distance(points, prev2, prev1)
    right = _ray_distance(points, next2, next1)
    return np.asarray(np.minimum(chord, np.minimum(left, right)))


def _residuals_against(
    points: np.ndarray, at: np.ndarray, kept: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Residual (k,) of each point ``at`` (indices) against its nearest kept neighbours (two
    before, two after, cyclically; ``kept`` sorted indices, not containing ``at``), and the
    distance (k,) between those two nearest neighbours."""
    pos = np.searchsorted(kept, at)
    m = len(kept)
    prev1, prev2 = kept[(pos - 1) % m], kept[(pos - 2) % m]
    next1, next2 = kept[pos % m], kept[(pos + 1) % m]
    p = points[at]
    chord = segment_distance(p, points[prev1], points[next1])
    left = _ray_distance(p, points[prev2], points[prev1])
    right = _ray_distance(p, points[next2], points[next1])
    span = np.linalg.norm(points[next1] - points[prev1], axis=1)
    return np.asarray(np.minimum(chord, np.minimum(left, right))), np.asarray(span)


def _stray_points(points: np.ndarray, cfg: DesignConfig) -> tuple[np.ndarray, float]:
    """(n,) bool stray points of the closed polyline and the noise scale (mm) read from it.

    Each pass drops every point beyond the limit, then gives back those that sit on the line
    of the points kept (a good point next to an outlier looks bad only through it)."""
    keep = np.ones(len(points), bool)
    noise = 1.4826 * float(np.median(line_residuals(points)))
    base = max(cfg.outlier_floor_mm, cfg.outlier_mad_factor * noise)

    def limit(span: np.ndarray) -> np.ndarray:
        # Between sparse points the line is known less well: a quarter of the distance between
        # the point's two neighbours is allowed too (two 5 mm steps on a curved stretch).
        return np.asarray(np.maximum(base, 0.25 * span))

    for _ in range(cfg.outlier_passes):
        idx = np.flatnonzero(keep)
        if len(idx) < 8:
            break
        q = points[idx]
        span = np.linalg.norm(np.roll(q, -1, axis=0) - np.roll(q, 1, axis=0), axis=1)
        bad = line_residuals(q) > limit(span)
        if not bad.any():
            break
        keep[idx[bad]] = False
        for _ in range(3):
            dropped, kept = np.flatnonzero(~keep), np.flatnonzero(keep)
            r, gap = _residuals_against(points, dropped, kept)
            back = dropped[r <= limit(gap)]
            if len(back) == 0:
                break
            keep[back] = True
    return ~keep, noise


def _side(
    points: np.ndarray, i: int, direction: int, reach_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """Indices (k ≥ 2,) of the closed polyline walking from point i (included) in
    ``direction`` for up to reach_mm (at least one step), and their arc distances from i."""
    n = len(points)
    idx, dist = [i], [0.0]
    j = i
    for _ in range(n - 1):
        nxt = (j + direction) % n
        d = dist[-1] + float(np.linalg.norm(points[nxt] - points[j]))
        if d > reach_mm and len(idx) > 1:
            break
        idx.append(nxt)
        dist.append(d)
        j = nxt
    return np.asarray(idx), np.asarray(dist)


def _end_tangent(kept: np.ndarray, i: int, direction: int, reach_mm: float) -> np.ndarray:
    """Unit direction of the line at kept point i, towards the gap (direction +1: the line
    arriving at i, -1: leaving it), from a quadratic in arc length fitted to reach_mm of the line
    on that side (scallops and jitter average out)."""
    idx, dist = _side(kept, i, -direction, reach_mm)
    if len(idx) < 4:
        t = kept[i] - kept[idx[-1]]
    else:
        coef = np.polyfit(dist, kept[idx], 2)
        t = -coef[1]  # derivative at the end (dist = 0), turned to point towards the gap
    return _unit(t)


def _bending(points: np.ndarray) -> float:
    """Sum of squared turn angles (rad²) along an open polyline (k, 3)."""
    a, b = np.diff(points[:-1], axis=0), np.diff(points[1:], axis=0)
    cos = np.einsum("ij,ij->i", _unit(a), _unit(b))
    return float((np.arccos(np.clip(cos, -1.0, 1.0)) ** 2).sum())


def _bridge(
    surface: _Projects,
    kept: np.ndarray,
    i: int,
    j: int,
    step: float,
    rank: int = 0,
    reach_mm: float = 6.0,
) -> np.ndarray:
    """Interior points (k, 3) of a smooth bridge on the surface across the gap from kept point
    i to kept point j (the next one): a cubic Hermite leaving i and arriving at j along the
    line's direction there (fitted over 2 mm or reach_mm of each side), put on the surface and
    relaxed on it. Its tangent length is the chord or that of the circular arc the two
    directions ask (twice the chord for a U-turn round a last molar). Of these four the one
    that bends least once on the surface is kept (a projected curve can fold where the
    surface turns away); ``rank`` 1..3 takes the next ones (when the tool cannot follow it)."""
    a, b = kept[i], kept[j]
    chord = float(np.linalg.norm(b - a))
    before, after = kept[(i - 1) % len(kept)], kept[(j + 1) % len(kept)]
    candidates = []
    for reach in (2.0, reach_mm):  # the line's direction right at the end, and averaged
        ta, tb = _end_tangent(kept, i, +1, reach), -_end_tangent(kept, j, -1, reach)
        theta = float(np.arccos(np.clip(ta @ tb, -1.0, 1.0)))
        theta = min(max(theta, 1e-6), 0.95 * np.pi)
        arc = 4.0 * np.tan(theta / 4.0) * chord / (2.0 * np.sin(theta / 2.0))
        candidates += [(ta, tb, chord), (ta, tb, arc)]
    shapes: list[tuple[float, np.ndarray]] = []
    for ta, tb, length in candidates:
        k = max(int(np.ceil(1.3 * length / step)), 2)
        t = np.linspace(0.0, 1.0, k + 2)[1:-1, None]
        h00, h10 = 2 * t**3 - 3 * t**2 + 1, t**3 - 2 * t**2 + t
        h01, h11 = -2 * t**3 + 3 * t**2, t**3 - t**2
        curve = h00 * a + h10 * length * ta + h01 * b + h11 * length * tb
        pts = surface.project(curve).points
        for _ in range(2):
            full = np.vstack([a, pts, b])
            relaxed = 0.5 * full[1:-1] + 0.25 * (full[:-2] + full[2:])
            pts = surface.project(relaxed).points
        shapes.append((_bending(np.vstack([before, a, pts, b, after])), np.asarray(pts)))
    shapes.sort(key=lambda bent: bent[0])
    return shapes[rank % len(shapes)][1]


def _corners(dense: np.ndarray, step: float, cfg: DesignConfig) -> np.ndarray:
    """Indices of corner points of the closed, evenly spaced (step mm) polyline dense."""
    w = max(1, round(cfg.corner_scale_mm / step))
    a = dense - np.roll(dense, w, axis=0)
    b = np.roll(dense, -w, axis=0) - dense
    cos = np.einsum("ij,ij->i", _unit(a), _unit(b))
    turn = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    cand = turn > cfg.corner_angle_deg
    if not cand.any():
        return np.zeros(0, np.int64)
    peak = cand & (turn >= periodic_window(turn, w).max(axis=1))
    idx = np.flatnonzero(peak)
    # one corner per plateau
    if len(idx) > 1:
        keep = np.r_[True, np.diff(idx) > w]
        idx = idx[keep]
    return idx


def _merge_close(pins: np.ndarray, n: int, step: float, min_mm: float = 0.4) -> np.ndarray:
    """Sorted unique pins (indices into a closed polyline of n points spaced step mm) without
    those closer than min_mm after the previous kept one, so no loop step is a sliver."""
    if len(pins) == 0:
        return pins
    kept: list[int] = []
    gap = max(1, round(min_mm / step))
    for p in np.unique(pins):
        if kept and p - kept[-1] < gap:
            continue
        kept.append(int(p))
    if len(kept) > 1 and kept[0] + n - kept[-1] < gap:
        kept.pop()
    return np.asarray(kept, dtype=np.int64)


def _smooth_pieces(dense: np.ndarray, pins: np.ndarray, sigma: float) -> np.ndarray:
    """The closed polyline dense (n, 3) Gaussian-smoothed (sigma in samples) piece by piece
    between the pins (sorted indices), each pin held: every open piece is extended beyond
    its ends point-symmetrically (which keeps its ends and any straight run in place) and
    smoothed with its end values repeated beyond that, as ``smooth_open``; all pieces in one
    pass."""
    n = len(dense)
    bounds = np.r_[pins, pins[0] + n]
    first, length = bounds[:-1], np.diff(bounds) + 1  # each piece runs pin to pin, both in
    out = dense.copy()
    long = length >= 3
    if sigma <= 0 or not long.any():
        return out
    first, length = first[long], length[long]
    w = np.minimum(length - 1, int(np.ceil(4 * sigma)))
    ext_len = length + 2 * w
    piece = np.repeat(np.arange(len(first)), ext_len)
    ext_start = np.cumsum(ext_len) - ext_len
    j = np.arange(ext_len.sum()) - ext_start[piece] - w[piece]  # position in the piece
    last = length[piece] - 1
    # Beyond an end e the extension is 2·e minus the mirror image across it.
    end = np.where(j < 0, 0, np.where(j > last, last, j))
    mirror = np.where(j < 0, -j, np.where(j > last, 2 * last - j, j))
    outside = (j < 0) | (j > last)
    at = (first[piece][:, None] + np.stack([end, mirror], axis=1)) % n
    ext = np.where(outside[:, None], 2 * dense[at[:, 0]] - dense[at[:, 1]], dense[at[:, 0]])
    half = int(4.0 * sigma + 0.5)
    weights = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2)
    weights /= weights.sum()
    # The piece's own points, each smoothed over its extended piece (ends repeated beyond).
    inside = np.flatnonzero(~outside)
    lo, hi = ext_start[piece[inside]], ext_start[piece[inside]] + ext_len[piece[inside]] - 1
    window = np.clip(
        inside[:, None] + np.arange(-half, half + 1)[None, :], lo[:, None], hi[:, None]
    )
    smoothed = np.tensordot(weights, ext[window], axes=(0, 1))
    # Interior points only: the ends are the pins, held where they are.
    interior = (j[inside] > 0) & (j[inside] < last[inside])
    out[at[inside, 0][interior]] = smoothed[interior]
    return out


def _resample_pieces(
    dense: np.ndarray, flags: np.ndarray, corners: np.ndarray, spacing: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (m, 3) along the closed polyline ``dense`` with every corner (indices) among them
    and, between corners, even steps of about ``spacing`` (arc length; the planner's axis
    smoothing counts in steps, so they stay close to even); the flag of the nearest dense
    point of each; and their arc positions (m,) along dense, increasing from the first."""
    s = closed_arc_length(dense)
    total = s[-1]
    marks = np.sort(corners) if len(corners) else np.array([0])
    targets: list[np.ndarray] = []
    for j, c in enumerate(marks):
        start = s[c]
        end = s[marks[j + 1]] if j + 1 < len(marks) else s[marks[0]] + total
        k = max(1, round((end - start) / spacing))
        targets.append(start + (end - start) * np.arange(k) / k)
    at = np.concatenate(targets)
    t = at % total
    closed = np.vstack([dense, dense[:1]])
    pts = np.column_stack([np.interp(t, s, closed[:, d]) for d in range(3)])
    near = np.clip(np.searchsorted(s, t), 0, len(dense) - 1)
    return pts, flags[near], at


def _straddled(dense: np.ndarray, loop: np.ndarray, at: np.ndarray) -> np.ndarray:
    """The loop (m, 3), points on the closed polyline dense (n, 3) at the arc positions at (m,)
    (increasing from the first), each moved out by a quarter of the largest offset of dense
    from each of its two steps, so the steps straddle dense (the first pass of
    ``spacing.straddle``): a 0.5 mm step on a curve lies inside it by up to its sagitta s,
    and the sent points between two loop points were off the loop by up to s on one side;
    now s/2 on either. Corners move too, by at most half the sagitta of a step beside them."""
    s = closed_arc_length(dense)
    vertex_at = (s[:-1] - at[0]) % s[-1] + at[0]
    # Dense vertices where loop points are would count as offsets of the steps they start.
    ends = np.r_[at, at[0] + s[-1]]
    idx = np.clip(np.searchsorted(ends, vertex_at), 1, len(at))
    inner = np.minimum(vertex_at - ends[idx - 1], ends[idx] - vertex_at) > 1e-9
    order = np.argsort(np.concatenate([at, vertex_at[inner]]), kind="stable")
    positions = np.vstack([np.concatenate([loop, dense[inner]])[order], loop[:1]])
    kept = np.flatnonzero(np.r_[order < len(loop), True])  # the loop, back to its first point
    _, worst = largest_offsets(positions, kept[:-1], kept[1:])(np.zeros((len(kept), 3)))
    return loop + (worst + np.roll(worst, 1, axis=0)) / 4


def _limit_curvature(
    surface: _Projects, loop: np.ndarray, radius: float, fixed: np.ndarray, rounds: int = 200
) -> np.ndarray:
    """Round the closed loop (n, 3) where its radius of curvature is below ``radius``: only
    those points (and their neighbours) move, a Laplacian step at a time, back on the surface
    after each step. ``fixed`` (n,) bool points are not moved (bridge ends)."""
    pts = loop.copy()
    for _ in range(rounds):
        prev, nxt = np.roll(pts, 1, axis=0), np.roll(pts, -1, axis=0)
        a, b = pts - prev, nxt - pts
        la, lb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(la * lb, 1e-12)
        turn = np.arccos(np.clip(cos, -1.0, 1.0))
        kappa = 2 * np.sin(turn / 2) / np.maximum(np.linalg.norm(nxt - prev, axis=1), 1e-12)
        tight = (kappa * radius > 1.0 + 1e-3) & ~fixed
        if not tight.any():
            break
        move = tight | np.roll(tight, 1) | np.roll(tight, -1)
        move &= ~fixed
        target = 0.5 * pts + 0.25 * (prev + nxt)
        pts[move] = surface.project(target[move]).points
    return pts


def fit_loop(
    surface: _Projects,
    points: np.ndarray,
    config: DesignConfig = DesignConfig(),
    lateral_offset_mm: float = 0.0,
    bridge_rank: int = 0,
) -> LoopFit:
    """Fit the loop the cutter follows to the designed line ``points`` (m, 3) on the model.
    bridge_rank : which of the bridge shapes to use (0: the least bending; see _bridge).

    Raises AlignerInputError (prefixed ``curve``) when the line is not on the model, has more
    outliers than the allowed share, or is open by more than the share that may be bridged.
    """
    m = len(points)
    proj = surface.project(points)
    off = np.asarray(proj.distance > config.on_surface_tolerance_mm)
    if off.mean() > config.max_outlier_fraction:
        worst = int(np.argmax(proj.distance))
        raise AlignerInputError(
            "curve",
            f"not on the model: {int(off.sum())} of {m} points are more than "
            f"{config.on_surface_tolerance_mm} mm from the surface (point {worst} is "
            f"{proj.distance[worst]:.2f} mm away)",
        )
    on_idx = np.flatnonzero(~off)
    stray_on, noise = _stray_points(points[on_idx], config)
    stray = np.zeros(m, bool)
    stray[on_idx[stray_on]] = True
    dropped = int(off.sum() + stray.sum())
    if dropped > config.max_outlier_fraction * m:
        raise AlignerInputError(
            "curve",
            f"{dropped} of {m} points are off the model ({int(off.sum())}) or stray from the "
            f"line ({int(stray.sum())}): more than {config.max_outlier_fraction:.0%}, not a "
            "usable trim line",
        )
    kept_idx = np.flatnonzero(~(off | stray))
    kept = points[kept_idx]

    # Gaps: bridged on the surface up to the allowed share of the loop.
    seg = np.linalg.norm(np.roll(kept, -1, axis=0) - kept, axis=1)
    gap_at = np.flatnonzero(seg > config.gap_mm)
    total = float(seg.sum())
    pieces: list[np.ndarray] = []
    flags: list[np.ndarray] = []
    gaps: list[Gap] = []

    def refuse_open(share: float, i: int, length: float) -> None:
        j = (i + 1) % len(kept)
        raise AlignerInputError(
            "curve",
            f"open: gap of {length:.1f} mm between points {kept_idx[i]} and {kept_idx[j]}"
            f" ({share:.0%} of the loop missing, at most {config.max_bridge_fraction:.0%}"
            " is bridged): not a closed trim line",
        )

    if len(gap_at):  # first by the straight gaps, then by the bridges actually needed
        share = seg[gap_at].sum() / total
        if share > config.max_bridge_fraction:
            i = int(gap_at[np.argmax(seg[gap_at])])
            refuse_open(share, i, float(seg[i]))
    start = 0
    for i in (int(g) for g in gap_at):
        pieces.append(kept[start : i + 1])
        flags.append(np.zeros(i + 1 - start, bool))
        j = (i + 1) % len(kept)
        bridge = _bridge(surface, kept, i, j, 0.25, bridge_rank)
        span = np.vstack([kept[i], bridge, kept[j]])
        length = float(np.linalg.norm(np.diff(span, axis=0), axis=1).sum())
        gaps.append(Gap(int(kept_idx[i]), int(kept_idx[j]), float(seg[i]), length))
        pieces.append(bridge)
        flags.append(np.ones(len(bridge), bool))
        start = i + 1
    if start < len(kept):
        pieces.append(kept[start:])
        flags.append(np.zeros(len(kept) - start, bool))
    if gaps:
        bridged = sum(g.length_mm for g in gaps)
        share = bridged / (total - seg[gap_at].sum() + bridged)
        if share > config.max_bridge_fraction:
            worst = max(range(len(gaps)), key=lambda k: gaps[k].length_mm)
            refuse_open(share, int(gap_at[worst]), gaps[worst].length_mm)
    design = np.vstack(pieces)
    design_bridged = np.concatenate(flags)

    # Dense even resampling (corner search, smoothing), corners pinned, back on the surface.
    step = 0.1
    dense = resample_closed(design, step)
    step = closed_arc_length(dense)[-1] / len(dense)
    near = nearest(design, dense)[1]
    dense_bridged = design_bridged[near]
    corners = _corners(dense, step, config)
    # bridge ends are kept too, so a bridge never smooths into the designed line
    ends = np.flatnonzero(dense_bridged != np.roll(dense_bridged, 1))
    pins = _merge_close(np.concatenate([ends, corners]).astype(np.int64), len(dense), step)
    sigma_mm = min(config.curve_smoothing_sigma_mm, max(0.1, config.smoothing_per_noise * noise))
    sigma = sigma_mm / step
    smooth = smooth_closed(dense, sigma) if len(pins) == 0 else _smooth_pieces(dense, pins, sigma)
    smooth = np.asarray(surface.project(smooth).points)
    loop, loop_bridged, loop_at = _resample_pieces(smooth, dense_bridged, pins, config.spacing_mm)
    if config.straddle_loop:
        loop = _straddled(smooth, loop, loop_at)
    radius = (
        config.min_turn_radius_mm
        if config.min_turn_radius_mm is not None
        else abs(lateral_offset_mm)
    )
    if radius > 0:
        fixed = loop_bridged != np.roll(loop_bridged, 1)
        loop = _limit_curvature(surface, loop, radius, fixed)

    design_dev, loop_dev, loop_source = _deviations(
        loop, loop_bridged, points, ~(off | stray), design, design_bridged
    )
    return LoopFit(
        loop=loop,
        loop_bridged=loop_bridged,
        loop_deviation_mm=loop_dev,
        loop_source=loop_source,
        design_deviation_mm=design_dev,
        off_surface=off,
        stray=stray,
        input_distance_mm=np.asarray(proj.distance),
        gaps=tuple(gaps),
        noise_mm=noise,
        min_turn_radius_mm=float(radius),
        n_corners=len(corners),
        design=design,
        design_bridged=design_bridged,
        bridge_rank=bridge_rank,
    )


def _with_loop(fit: LoopFit, moved: np.ndarray, points: np.ndarray) -> LoopFit:
    """``fit`` with its loop replaced by ``moved`` (n, 3), the deviations measured again
    against the sent curve ``points``."""
    design_dev, loop_dev, loop_source = _deviations(
        moved, fit.loop_bridged, points, ~fit.outliers, fit.design, fit.design_bridged
    )
    return dataclasses.replace(
        fit,
        loop=moved,
        loop_deviation_mm=loop_dev,
        loop_source=loop_source,
        design_deviation_mm=design_dev,
    )


def _deviations(
    loop: np.ndarray,
    loop_bridged: np.ndarray,
    points: np.ndarray,
    kept: np.ndarray,
    design: np.ndarray,
    design_bridged: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per sent point its distance to the loop (NaN for outliers), per loop point its distance
    to the designed line (NaN on bridges), and per loop point its nearest kept sent point."""
    kept_idx = np.flatnonzero(kept)
    design_dev = np.full(len(points), np.nan)
    design_dev[kept_idx] = distance_to_closed(points[kept_idx], densify_closed(loop, 0.25))
    ref = densify_closed(design, 0.02, ~design_bridged & np.roll(~design_bridged, -1))
    loop_dev = nearest(ref, loop)[0]
    loop_dev[loop_bridged] = np.nan
    loop_source = kept_idx[nearest(points[kept_idx], loop)[1]]
    return design_dev, loop_dev, loop_source


def against_programmed(fit: LoopFit, programmed: np.ndarray, points: np.ndarray) -> LoopFit:
    """The fit with each sent point's deviation measured against the programmed cut: the
    closed polyline through the cut points the robot gets (programmed (k, 3), in loop order,
    after thinning to the controller's spacing), so chord errors count too."""
    kept = np.flatnonzero(~fit.outliers)
    design_dev = np.full(len(points), np.nan)
    design_dev[kept] = distance_to_closed(points[kept], densify_closed(programmed, 0.25))
    return dataclasses.replace(fit, design_deviation_mm=design_dev)


def retreat(
    surface: _Projects, fit: LoopFit, points: np.ndarray, at: np.ndarray, sigma_mm: float
) -> LoopFit:
    """The fit with its loop smoothed (Gaussian, sigma_mm of arc) around the loop points ``at``
    where the tool cannot follow it (interference that no tilt clears, a turn of the tool
    axis too fast for the robot): within 2 sigma of them fully, fading out over 2 sigma more,
    back on the surface. The tool centre then follows the envelope it can reach there; the
    deviation from the design that costs is measured again (points : the sent curve)."""
    loop = fit.loop
    s = closed_arc_length(loop)
    total, pos = s[-1], s[:-1]
    step = total / len(loop)
    d = np.abs(pos[:, None] - pos[np.asarray(at)][None, :])
    d = np.minimum(d, total - d).min(axis=1)
    w = np.clip(1.0 - (d - 2 * sigma_mm) / (2 * sigma_mm), 0.0, 1.0)
    w = 0.5 - 0.5 * np.cos(np.pi * w)
    smooth = smooth_closed(loop, sigma_mm / step)
    moved = np.asarray(surface.project(loop + w[:, None] * (smooth - loop)).points)
    return dataclasses.replace(_with_loop(fit, moved, points), n_retreats=fit.n_retreats + 1)


def detour(
    surface: _Projects,
    fit: LoopFit,
    points: np.ndarray,
    at: np.ndarray,
    material: np.ndarray,
    step_mm: float,
    reach_mm: float = 4.0,
) -> LoopFit:
    """The fit with its bridge moved aside on the surface, step_mm away from the material
    where the tool hits what no tilt clears: at the bridged loop points ``at`` (k,), against
    ``material`` (k, 3) (unit, across the surface: where the material is), fading out over
    reach_mm of arc (raised cosine); only bridged points move, so the bridge's ends on the
    sent line stay. A bridge is a guess at a stretch nobody sent, so it may go round what the
    tool cannot reach; the operator reviews it (``bridged_gap``). points : the sent curve."""
    loop = fit.loop
    s = closed_arc_length(loop)
    total, pos = s[-1], s[:-1]
    shift = np.zeros_like(loop)
    for i, m in zip(np.asarray(at), np.asarray(material), strict=True):
        d = np.abs(pos - pos[i])
        d = np.minimum(d, total - d)
        w = 0.5 + 0.5 * np.cos(np.pi * np.clip(d / reach_mm, 0.0, 1.0))
        shift -= step_mm * w[:, None] * m
    shift[~fit.loop_bridged] = 0.0
    size = np.linalg.norm(shift, axis=1)
    shift *= np.minimum(1.0, step_mm / np.maximum(size, 1e-12))[:, None]  # spots close together
    moved = np.asarray(surface.project(loop + shift).points)
    return dataclasses.replace(_with_loop(fit, moved, points), n_detours=fit.n_detours + 1)


def deviation_report(fit: LoopFit, points: np.ndarray, tolerance_mm: float) -> dict[str, Any]:
    """Summary numbers of the deviation of the loop from the design: max, p95, where (the
    worst point and the runs of points beyond the tolerance, worst first, at most 20)."""
    dev = fit.design_deviation_mm
    valid = np.isfinite(dev)
    worst = int(np.nanargmax(dev))
    over = valid & (dev > tolerance_mm)
    spots: list[dict[str, Any]] = []
    idx = np.flatnonzero(over)
    if len(idx):
        runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
        for run in runs:
            k = int(run[np.argmax(dev[run])])
            spots.append(
                {
                    "first_index": int(run[0]),
                    "last_index": int(run[-1]),
                    "worst_index": k,
                    "deviation_mm": round(float(dev[k]), 4),
                    "position_mm": [round(float(v), 3) for v in points[k]],
                }
            )
        spots.sort(key=lambda s: -s["deviation_mm"])
    return {
        "deviation_max_mm": float(dev[worst]),
        "deviation_p95_mm": float(np.percentile(dev[valid], 95)),
        "deviation_mean_mm": float(dev[valid].mean()),
        "deviation_worst_index": worst,
        "deviation_worst_position_mm": [round(float(v), 3) for v in points[worst]],
        "deviation_tolerance_mm": tolerance_mm,
        "n_points_beyond_tolerance": int(over.sum()),
        "deviation_spots": spots[:20],
    }
