"""Interference of the cutter and its holder with the model grown by the sheet thickness.

The tool is a stack of coaxial cylinders along the tool axis ``a`` (pointing out of the
surface, from the tip up): the cutter (radius r_c, up to the flute length) then the holder.
Growing the model by the sheet thickness t is the same as growing the tool radii by t, so a
model point q interferes with the tool at tip p, axis a when, with h = (q - p)·a and
rho = |q - p - h·a|,

    -t <= h <= h_top + t   and   rho < r(h) + t
    and   (q - p_h)·n_h > margin   and   |q - p_h| > kerf_radius.

The last two conditions are the kerf: the cutter's flutes are cutting edges and are in the
material on purpose around the cut point p_h (they cut the sheet and, with the default offset,
1.25 mm of the printed model). Material under the tangent plane of the surface at p_h (normal
n_h) or rising above it by at most ``margin`` (a flat or convex neighbourhood, whatever the
tilt), and material within ``kerf_radius`` of p_h (the flank of the gum valley the line runs
in, which the engaged flutes cut through), is what the cut removes. Anything else inside the
grown tool (a crown bulging over the line, the opposite side of the arch or the palate under
the holder) is interference: it would be gouged or hit.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import chain

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class ToolShape:
    """Cylinders (h_from_mm, h_to_mm, radius_mm) along the axis from the tip, and the growth.

    grow_mm : sheet thickness added to every radius and to the top.
    """

    cylinders: tuple[tuple[float, float, float], ...]
    grow_mm: float

    @staticmethod
    def from_cutter(
        diameter_mm: float,
        flute_length_mm: float,
        holder_diameter_mm: float,
        holder_length_mm: float,
        sheet_thickness_mm: float,
    ) -> ToolShape:
        return ToolShape(
            cylinders=(
                (0.0, flute_length_mm, diameter_mm / 2),
                (flute_length_mm, flute_length_mm + holder_length_mm, holder_diameter_mm / 2),
            ),
            grow_mm=sheet_thickness_mm,
        )


_GRID_SPLIT = 2  # may_hold's cells per ball radius


@dataclass(frozen=True)
class PointSet:
    """Model sample points (m, 3) and their KD-tree (plus, per ball radius asked for, the
    occupancy grid ``may_hold`` uses; built once, reused by every later check)."""

    points: np.ndarray
    tree: cKDTree
    _grids: dict[float, tuple[np.ndarray, np.ndarray]] = field(
        default_factory=dict, compare=False, repr=False
    )

    def may_hold(self, centres: np.ndarray, radius: float) -> np.ndarray:
        """(k,) bool: False where the ball of ``radius`` about each of centres (k, 3) surely
        holds no point. Conservative: on a grid of cells of half the radius, a point within
        radius of a centre lies at most two cells from the centre's along each axis, so the
        occupied cells grown by two cover every ball that holds one (0.6 of the volume that
        cells of the radius grown by one cover). Most of the holder's balls are in the air
        above the model, and many of the cutter's beside it; this skips their tree queries."""
        size = radius / _GRID_SPLIT
        grid = self._grids.get(radius)
        if grid is None:
            # free cells below and above every point, as far as the growth reaches
            origin = self.points.min(axis=0) - radius - size
            cell = np.floor((self.points - origin) / size).astype(np.int64)
            occupied = np.zeros(cell.max(axis=0) + 2 * _GRID_SPLIT + 2, dtype=bool)
            occupied[tuple(cell.T)] = True
            grid = (origin, _grown(occupied, _GRID_SPLIT))
            self._grids[radius] = grid
        origin, grown = grid
        cell = np.floor((centres - origin) / size).astype(np.int64)
        inside = ((cell >= 0) & (cell < np.asarray(grown.shape))).all(axis=1)
        out = np.zeros(len(centres), dtype=bool)
        out[inside] = grown[tuple(cell[inside].T)]
        return out


def _grown(occupied: np.ndarray, cells: int) -> np.ndarray:
    """A 3D bool grid grown by ``cells`` cells in every direction (diagonals too): the cube is
    one pass per axis of the shifts up to ``cells`` each way. In numpy, so the path stage
    imports no scipy.ndimage (tens of milliseconds of every CLI start)."""
    grown = occupied
    for axis in range(3):
        step = grown.copy()
        for k in range(1, cells + 1):
            up = [slice(None)] * 3
            down = [slice(None)] * 3
            up[axis], down[axis] = slice(k, None), slice(None, -k)
            step[tuple(up)] |= grown[tuple(down)]
            step[tuple(down)] |= grown[tuple(up)]
        grown = step
    return grown


def interfering_points(
    point_sets: tuple[PointSet, ...],
    tips: np.ndarray,
    axes: np.ndarray,
    cut_points: np.ndarray,
    cut_normals: np.ndarray,
    shape: ToolShape,
    margin_mm: float,
    kerf_radius_mm: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which poses interfere, how deep, and on which side.

    point_sets : one model sampling per cylinder of ``shape`` (a fine one for the thin cutter,
    a coarser one is enough for the wide holder). tips (n, 3), axes (n, 3) unit; cut_points
    (n, 3) and cut_normals (n, 3): p_h and n_h per pose. Returns hit (n,) bool; depth (n,)
    float64 mm: the largest radial penetration r(h) + t - rho, 0 where clear; side (n, 3): sum
    of the unit radial directions from the axis to the interfering points (where the material
    is; tilting away from it is the natural way out).
    """
    n = len(tips)
    t = shape.grow_mm
    hit = np.zeros(n, dtype=bool)
    depth = np.zeros(n, dtype=np.float64)
    side = np.zeros((n, 3), dtype=np.float64)
    last = len(shape.cylinders) - 1
    for c_i, ((h0, h1, r), pset) in enumerate(zip(shape.cylinders, point_sets, strict=True)):
        R = r + t
        bottom = h0 - (t if c_i == 0 else 0.0)
        top = h1 + (t if c_i == last else 0.0)
        step = max(R, 0.25)
        k = max(1, int(np.ceil((top - bottom) / step)))
        step = (top - bottom) / k
        # Centres every `step` along the segment; a ball of radius sqrt(R² + (step/2)²)
        # around each covers the cylinder slice between neighbouring centres.
        hs = bottom + (np.arange(k) + 0.5) * step
        centres = (tips[:, None, :] + hs[None, :, None] * axes[:, None, :]).reshape(-1, 3)
        owner = np.repeat(np.arange(n), k)
        ball = float(np.hypot(R, step / 2))
        # A ball inside the kerf sphere around the cut point holds only kerf: skip it.
        outside = np.linalg.norm(centres - cut_points[owner], axis=1) + ball > kerf_radius_mm
        centres, owner = centres[outside], owner[outside]
        near = pset.may_hold(centres, ball)
        centres, owner = centres[near], owner[near]
        useful = _may_hold_interference(
            centres - cut_points[owner], cut_normals[owner], ball, margin_mm, kerf_radius_mm
        )
        centres, owner = centres[useful], owner[useful]
        # Half the balls left (most of the holder's) are empty: a nearest-point query, cheaper
        # than gathering a ball's points, drops them (grown a little: never one that holds one).
        reach = ball * (1 + 1e-9) + 1e-9
        nearest, _ = pset.tree.query(centres, k=1, distance_upper_bound=reach)
        occupied = nearest <= reach
        centres, owner = centres[occupied], owner[occupied]
        found = pset.tree.query_ball_point(centres, ball, return_sorted=False)
        lens = np.fromiter((len(f) for f in found), dtype=np.int64, count=len(found))
        if lens.sum() == 0:
            continue
        pose = np.repeat(owner, lens)
        pidx = np.fromiter(chain.from_iterable(found), dtype=np.int64, count=int(lens.sum()))
        q = pset.points[pidx]
        # The kerf tests first: most points found are kerf, the rest is measured on the others
        # only (point by point, so the same numbers, in the same order).
        from_cut = q - cut_points[pose]
        rise = np.einsum("ij,ij->i", from_cut, cut_normals[pose])
        far = np.einsum("ij,ij->i", from_cut, from_cut) > kerf_radius_mm**2
        keep = np.flatnonzero((rise > margin_mm) & far)
        q, pose = q[keep], pose[keep]
        d = q - tips[pose]
        a = axes[pose]
        h = np.einsum("ij,ij->i", d, a)
        radial = d - h[:, None] * a
        rho = np.linalg.norm(radial, axis=1)
        pen = R - rho
        bad = (h >= bottom) & (h <= top) & (pen > 0)
        if bad.any():
            np.maximum.at(depth, pose[bad], pen[bad])
            hit[pose[bad]] = True
            unit = radial[bad] / np.maximum(rho[bad, None], 1e-9)
            np.add.at(side, pose[bad], unit)
    return hit, depth, side


def _may_hold_interference(
    offsets: np.ndarray, normals: np.ndarray, ball: float, margin_mm: float, kerf_radius_mm: float
) -> np.ndarray:
    """(k,) bool: False where the ball of radius ``ball`` at offsets (k, 3) from its pose's cut
    point surely holds no point that can interfere, i.e. rising more than margin_mm above the
    tangent plane (normals (k, 3)) and farther than kerf_radius_mm from the cut point. Such a
    ball holds only kerf: its tree query is skipped (what it would find is dropped anyway, so
    the points found, in their order, are those of querying every ball less none that count).

    The points of the ball above the plane (a cap) are all within the kerf sphere when the
    farthest of them is: either the ball's own farthest point, if it is above the plane, or a
    point of the rim where the plane cuts the ball (in the plane: the rim's centre's distance
    plus its radius). Rounding: the ball is grown and the plane lowered by 1e-6 mm, the
    distance must be 1e-6 mm under the kerf radius.
    """
    eps = 1e-6
    norm = np.linalg.norm(normals, axis=1)
    unit = normals / np.maximum(norm, 1e-12)[:, None]
    m = margin_mm / np.maximum(norm, 1e-12) - eps  # the plane, along the unit normal
    b = ball + eps
    up = np.einsum("ij,ij->i", offsets, unit)
    dist = np.linalg.norm(offsets, axis=1)
    across = np.sqrt(np.maximum(dist**2 - up**2, 0.0))  # from the normal through the cut point
    rim = np.sqrt(np.maximum(b**2 - (up - m) ** 2, 0.0))
    farthest_up = up + b * up / np.maximum(dist, 1e-12)  # height of the ball's farthest point
    farthest = np.where(farthest_up >= m, dist + b, np.sqrt(m**2 + (across + rim) ** 2))
    below = up + b <= m  # no point of the ball rises above the plane
    return np.asarray(~below & ~(farthest < kerf_radius_mm - eps))
