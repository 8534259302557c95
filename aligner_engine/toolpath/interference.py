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

from dataclasses import dataclass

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


def interfering_points(
    tree: cKDTree,
    points: np.ndarray,
    tips: np.ndarray,
    axes: np.ndarray,
    cut_points: np.ndarray,
    cut_normals: np.ndarray,
    shape: ToolShape,
    margin_mm: float,
    kerf_radius_mm: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which poses interfere, how deep, and on which side.

    tree / points : the model's check points (m, 3) and their KD-tree; tips (n, 3), axes (n, 3)
    unit; cut_points (n, 3) and cut_normals (n, 3): p_h and n_h per pose. Returns hit (n,) bool;
    depth (n,) float64 mm: the largest radial penetration r(h) + t - rho, 0 where clear; side
    (n, 3): sum of the unit radial directions from the axis to the interfering points (where
    the material is; tilting away from it is the natural way out).
    """
    n = len(tips)
    t = shape.grow_mm
    centres: list[np.ndarray] = []
    radii: list[np.ndarray] = []
    owner: list[np.ndarray] = []
    for h0, h1, r in shape.cylinders:
        R = r + t
        step = max(R, 0.25)
        lo = np.full(n, h0 - (t if h0 == 0 else 0.0))
        hi = h1 + (t if h1 == shape.cylinders[-1][1] else 0.0)
        k = max(1, int(np.ceil((hi - lo.min()) / step)))
        # Centres every `step` along the segment; a ball of radius sqrt(R² + (step/2)²)
        # around each covers the cylinder slice between neighbouring centres.
        hs = lo[:, None] + (np.arange(k) + 0.5)[None, :] * step
        keep = hs - 0.5 * step < hi
        c = tips[:, None, :] + hs[..., None] * axes[:, None, :]
        centres.append(c[keep])
        radii.append(np.full(int(keep.sum()), np.hypot(R, step / 2)))
        owner.append(np.broadcast_to(np.arange(n)[:, None], keep.shape)[keep])
    C = np.vstack(centres)
    found = tree.query_ball_point(C, np.concatenate(radii), return_sorted=False)
    lens = np.fromiter((len(f) for f in found), dtype=np.int64, count=len(found))
    hit = np.zeros(n, dtype=bool)
    depth = np.zeros(n, dtype=np.float64)
    side = np.zeros((n, 3), dtype=np.float64)
    if lens.sum() == 0:
        return hit, depth, side
    pose = np.repeat(np.concatenate(owner), lens)
    pidx = np.concatenate([np.asarray(f, dtype=np.int64) for f in found if len(f)])
    d = points[pidx] - tips[pose]
    h = np.einsum("ij,ij->i", d, axes[pose])
    rho = np.linalg.norm(d - h[:, None] * axes[pose], axis=1)
    r_of_h = np.full(len(h), -np.inf)
    for h0, h1, r in shape.cylinders:
        top = h1 + (t if h1 == shape.cylinders[-1][1] else 0.0)
        bottom = h0 - (t if h0 == 0 else 0.0)
        inside = (h >= bottom) & (h <= top)
        r_of_h = np.where(inside, np.maximum(r_of_h, r + t), r_of_h)
    pen = r_of_h - rho
    from_cut = points[pidx] - cut_points[pose]
    rise = np.einsum("ij,ij->i", from_cut, cut_normals[pose])
    far = np.einsum("ij,ij->i", from_cut, from_cut) > kerf_radius_mm**2
    bad = (pen > 0) & (rise > margin_mm) & far
    if bad.any():
        np.maximum.at(depth, pose[bad], pen[bad])
        hit[pose[bad]] = True
        radial = d[bad] - h[bad, None] * axes[pose[bad]]
        radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
        np.add.at(side, pose[bad], radial)
    return hit, depth, side
