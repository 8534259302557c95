"""The model surface as the path planner sees it: projection, normals, interference points.

Projection goes through the engine's one :class:`aligner_engine.surface.Surface`. On a mesh:
the exact closest point on the triangles, the normal interpolated from the outward vertex
normals. On a point cloud: the foot on the local plane of the nearest points (their
inverse-distance weighted mean point and mean normal).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from aligner_engine.errors import AlignerInputError
from aligner_engine.io import Model
from aligner_engine.surface import Surface as ModelSurface
from aligner_engine.surface import voxel_first_points
from aligner_engine.toolpath.interference import PointSet


@dataclass(frozen=True)
class Projection:
    """points : (n, 3) float64 on the surface; normals : (n, 3) unit outward; distance : (n,)
    float64 from each query point to its projection."""

    points: np.ndarray
    normals: np.ndarray
    distance: np.ndarray


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.asarray(v / np.where(n > 1e-12, n, 1.0), dtype=np.float64)


class Surface:
    """Projection onto a model (its shared :class:`ModelSurface`, ``self.surface``) and the
    point sets used for interference checks.

    sample_spacing_mm : a mesh is sampled on its triangles at about this spacing (plus its
        vertices) so the interference check sees the surface between vertices; a cloud is
        thinned to it. ``fine`` is that sampling (for the thin cutter), ``coarse`` the same
        thinned to coarse_spacing_mm (enough for the wide holder). Deterministic (seeded).
    """

    def __init__(
        self,
        model: Model,
        sample_spacing_mm: float = 0.4,
        coarse_spacing_mm: float = 1.0,
        cloud_neighbours: int = 8,
    ):
        if model.normals is None:
            raise AlignerInputError(model.name, "the model has no normals for the tool axis")
        self.model = model
        self.normals = _unit(np.asarray(model.normals, dtype=np.float64))
        self.surface = ModelSurface(
            np.asarray(model.points, dtype=np.float64),
            self.normals,
            model.triangles,
            neighbours=cloud_neighbours,
            weights="inverse_distance",
        )
        if model.triangles is not None:
            dense = self._sample_mesh(sample_spacing_mm)
        else:
            dense = np.asarray(model.points, dtype=np.float64)
        fine = voxel_first_points(dense, sample_spacing_mm)
        coarse = voxel_first_points(fine, coarse_spacing_mm)
        self.fine = PointSet(fine, cKDTree(fine))
        self.coarse = PointSet(coarse, cKDTree(coarse))

    def _sample_mesh(self, spacing: float) -> np.ndarray:
        tri = self.model.points[self.model.triangles]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        # About one sample per spacing² of area, drawn in proportion to triangle area.
        count = int(area.sum() / spacing**2)
        rng = np.random.default_rng(0)
        face = rng.choice(len(tri), size=count, p=area / area.sum())
        u, v = rng.random(count), rng.random(count)
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        t = tri[face]
        pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
        return np.vstack([self.model.points, pts])

    def project(self, points: np.ndarray) -> Projection:
        """Closest surface points and outward normals for points : (n, 3)."""
        points = np.asarray(points, dtype=np.float64)
        match = self.surface.match(points)
        if self.surface.is_mesh:
            proj = match.closest
            normals = _unit(self.surface.interpolate(match, self.normals))
        else:
            # The foot on the fitted plane even when the point is off the sampled patch.
            normals = match.normals
            along = np.einsum("ij,ij->i", points - match.closest, normals)
            proj = points - along[:, None] * normals
        return Projection(proj, normals, np.linalg.norm(points - proj, axis=1))
