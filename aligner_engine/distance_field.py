"""A precomputed distance field of the model: distance to the nearest model point on a grid.

Built once per registration, then looked up for thousands of pose hypotheses at the cost of an
array gather each. The field only has to be exact up to the build margin (the search truncates
distances below it), so it is a separable squared-distance transform over a window of that
many voxels per axis, in numpy: as fast as scipy.ndimage's full transform here, and the
registration does not import scipy.ndimage (0.1-0.2 s of every CLI start).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DistanceField:
    """Distances (mm) at voxel centres of an axis-aligned grid in some frame.

    values : (nx, ny, nz) float32; origin : (3,) centre of voxel (0, 0, 0); voxel_mm : size.
    The distance is to the nearest occupied voxel centre, so it is exact to about half a
    voxel: meant for coarse scoring, not for final figures. Distances beyond the build
    margin read as (at least) the margin.
    """

    values: np.ndarray
    origin: np.ndarray
    voxel_mm: float

    @classmethod
    def build(cls, points: np.ndarray, voxel_mm: float, margin_mm: float) -> DistanceField:
        """points : (n, 3) float64 in the field's frame; the grid spans them plus margin_mm."""
        lo = points.min(axis=0) - margin_mm
        hi = points.max(axis=0) + margin_mm
        shape = np.ceil((hi - lo) / voxel_mm).astype(np.int64) + 1
        ijk = np.floor((points - lo) / voxel_mm + 0.5).astype(np.int64)
        reach = max(1, math.ceil(margin_mm / voxel_mm))  # window, voxels per axis
        beyond = np.float32((reach + 1) ** 2)
        squared = np.full(tuple(shape), beyond, dtype=np.float32)
        squared[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = 0.0
        for axis in range(3):
            squared = _window_min_plus_squares(squared, axis, reach)
        # Exact where the distance is within reach voxels; capped at the margin beyond.
        values = np.sqrt(np.minimum(squared, np.float32(reach**2))) * np.float32(voxel_mm)
        values = np.minimum(values, np.float32(margin_mm))
        return cls(values=values, origin=lo, voxel_mm=float(voxel_mm))

    def voxel_index(self, points: np.ndarray) -> np.ndarray:
        """Nearest voxel index (n, 3) int64 of points (n, 3), not clipped."""
        return np.floor((points - self.origin) / self.voxel_mm + 0.5).astype(np.int64)

    def lookup_shifted(
        self, base: np.ndarray, shifts_x: np.ndarray, shifts_y: np.ndarray, shifts_z: np.ndarray
    ) -> np.ndarray:
        """Distances of points at voxel ``base`` (m, 3) shifted by whole voxels.

        shifts_* : (kx,), (ky,), (kz,) int64. Returns (kx, ky, kz, m) float32; indices off the
        grid are clamped to its border, where the distance is at least the build margin.
        """
        nx, ny, nz = self.values.shape
        # int32 indices: half the memory traffic of int64 (a field has far fewer than 2^31 cells)
        b = base.astype(np.int32)
        ix = np.clip(b[None, :, 0] + shifts_x[:, None].astype(np.int32), 0, nx - 1) * (ny * nz)
        iy = np.clip(b[None, :, 1] + shifts_y[:, None].astype(np.int32), 0, ny - 1) * nz
        iz = np.clip(b[None, :, 2] + shifts_z[:, None].astype(np.int32), 0, nz - 1)
        flat = ix[:, None, None, :] + iy[None, :, None, :] + iz[None, None, :, :]
        return self.values.ravel()[flat]

    def sample(self, points: np.ndarray) -> np.ndarray:
        """Trilinear distance at points (n, 3); (n,) float64, border-clamped."""
        coords = (points - self.origin) / self.voxel_mm
        top = np.array(self.values.shape) - 1
        coords = np.clip(coords, 0, top)
        i0 = np.minimum(np.floor(coords).astype(np.int64), np.maximum(top - 1, 0))
        f = coords - i0
        i1 = np.minimum(i0 + 1, top)
        out = np.zeros(len(points))
        for corner in range(8):
            pick = [(corner >> axis) & 1 for axis in range(3)]
            idx = tuple(np.where(pick[a], i1[:, a], i0[:, a]) for a in range(3))
            weight = np.prod([f[:, a] if pick[a] else 1 - f[:, a] for a in range(3)], axis=0)
            out += weight * self.values[idx]
        return out


def _window_min_plus_squares(squared: np.ndarray, axis: int, reach: int) -> np.ndarray:
    """One pass of the separable squared distance transform along ``axis``:
    out[i] = min over |k| <= reach of squared[i + k] + k² (Felzenszwalb-Huttenlocher's
    recurrence, brute force over the short window)."""
    out = squared.copy()
    n = squared.shape[axis]

    def cut(start: int, stop: int) -> tuple[slice, ...]:
        index = [slice(None)] * squared.ndim
        index[axis] = slice(start, stop)
        return tuple(index)

    for k in range(1, min(reach, n - 1) + 1):
        step = np.float32(k * k)
        ahead, behind = out[cut(0, n - k)], out[cut(k, n)]
        np.minimum(ahead, squared[cut(k, n)] + step, out=ahead)
        np.minimum(behind, squared[cut(0, n - k)] + step, out=behind)
    return out
