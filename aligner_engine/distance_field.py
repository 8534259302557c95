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
        """Nearest voxel index (..., 3) int64 of points (..., 3), not clipped."""
        return np.floor((points - self.origin) / self.voxel_mm + 0.5).astype(np.int64)

    def windows(self, shifts: tuple[np.ndarray, np.ndarray, np.ndarray], cap_mm: float) -> Windows:
        """The distances capped at ``cap_mm`` around any voxel, at whole-voxel ``shifts``.

        shifts : (kx,), (ky,), (kz,) int64 per axis. ``cap_mm`` must not exceed the build
        margin: off the grid reads as the cap, as the border (at least the margin) would.
        """
        reach = np.array([int(np.abs(s).max()) for s in shifts])
        pad = 2 * reach + 1  # a base clamped to reach + 1 off the grid sees only padding
        capped = np.pad(
            np.minimum(self.values, np.float32(cap_mm)),
            [(p, p) for p in pad],
            constant_values=np.float32(cap_mm),
        )
        strides = np.array(capped.strides, dtype=np.int64) // capped.itemsize
        offsets = sum(
            np.asarray(s, dtype=np.int64).reshape([-1 if a == axis else 1 for a in range(3)])
            * strides[axis]
            for axis, s in enumerate(shifts)
        )
        return Windows(
            field=self,
            flat=capped.ravel(),
            low=-reach - 1,
            high=np.array(self.values.shape) + reach,
            start=int(pad @ strides),
            strides=strides,
            offsets=np.asarray(offsets, dtype=np.intp).ravel(),
            shape=tuple(len(s) for s in shifts),
        )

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


@dataclass(frozen=True)
class Windows:
    """A field's capped distances on a fixed grid of whole-voxel shifts around any voxel
    (:meth:`DistanceField.windows`): built once, then one gather per pose.

    flat : the padded, capped field, raveled; offsets : (kx * ky * kz,) flat offsets of the
    shifts; low / high : (3,) the voxel index range outside which every shift is padding.
    """

    field: DistanceField
    flat: np.ndarray
    low: np.ndarray
    high: np.ndarray
    start: int
    strides: np.ndarray
    offsets: np.ndarray
    shape: tuple[int, ...]

    def mean_at(self, points: np.ndarray) -> np.ndarray:
        """Mean over points (..., m, 3) of the capped distance at each point's voxel shifted
        by every shift; (..., kx, ky, kz) float64 (one table per stack of points)."""
        ijk = self.field.voxel_index(points)
        starts = np.clip(ijk, self.low, self.high) @ self.strides + self.start
        values = np.take(self.flat, starts[..., None] + self.offsets)
        means = values.sum(axis=-2, dtype=np.float64) / points.shape[-2]
        return means.reshape(*points.shape[:-2], *self.shape)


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
