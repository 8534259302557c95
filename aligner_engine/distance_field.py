"""A precomputed distance field of the model: distance to the nearest model point on a grid.

Built once per registration (an exact Euclidean distance transform of the voxelised model,
:func:`scipy.ndimage.distance_transform_edt`), then looked up for thousands of pose
hypotheses at the cost of an array gather each.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass(frozen=True)
class DistanceField:
    """Distances (mm) at voxel centres of an axis-aligned grid in some frame.

    values : (nx, ny, nz) float32; origin : (3,) centre of voxel (0, 0, 0); voxel_mm : size.
    The distance is to the nearest occupied voxel centre, so it is exact to about half a
    voxel: meant for coarse scoring, not for final figures.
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
        free = np.ones(tuple(shape), dtype=bool)
        free[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = False
        values = ndimage.distance_transform_edt(free, sampling=voxel_mm).astype(np.float32)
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
        coords = ((points - self.origin) / self.voxel_mm).T
        return np.asarray(ndimage.map_coordinates(self.values, coords, order=1, mode="nearest"))
