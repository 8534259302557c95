"""The model surface as the path planner sees it: projection, normals, interference points.

A mesh is projected onto exactly (Open3D ray-casting scene: closest point on the triangles,
normal interpolated from the outward vertex normals). A point cloud is projected onto the local
plane of its nearest points, with their normals averaged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from aligner_engine.errors import AlignerInputError
from aligner_engine.io import Model
from aligner_engine.toolpath.interference import PointSet


@dataclass(frozen=True)
class Projection:
    """points : (n, 3) float64 on the surface; normals : (n, 3) unit outward; distance : (n,)
    float64 from each query point to its projection."""

    points: np.ndarray
    normals: np.ndarray
    distance: np.ndarray


def voxel_downsample(points: np.ndarray, voxel_mm: float) -> np.ndarray:
    """The first point (in input order) of every occupied voxel, (k, 3); deterministic."""
    keys = np.floor(points / voxel_mm).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.asarray(points[np.sort(first)])


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.asarray(v / np.where(n > 1e-12, n, 1.0), dtype=np.float64)


class Surface:
    """Projection onto a model and the point sets used for interference checks.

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
        self._k = cloud_neighbours
        if model.triangles is not None:
            self._scene = o3d.t.geometry.RaycastingScene()
            self._scene.add_triangles(
                o3d.core.Tensor.from_numpy(np.ascontiguousarray(model.points, dtype=np.float32)),
                o3d.core.Tensor.from_numpy(np.ascontiguousarray(model.triangles, dtype=np.uint32)),
            )
            dense = self._sample_mesh(sample_spacing_mm)
            self._tree = None
        else:
            self._tree = cKDTree(model.points)
            dense = np.asarray(model.points, dtype=np.float64)
        fine = voxel_downsample(dense, sample_spacing_mm)
        coarse = voxel_downsample(fine, coarse_spacing_mm)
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
        if self.model.triangles is not None:
            res = self._scene.compute_closest_points(
                o3d.core.Tensor.from_numpy(np.ascontiguousarray(points, dtype=np.float32))
            )
            ids = res["primitive_ids"].numpy().astype(np.int64)
            uv = res["primitive_uvs"].numpy().astype(np.float64)
            tri = self.model.triangles[ids]
            w = np.column_stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])
            proj = np.einsum("ij,ijk->ik", w, self.model.points[tri])
            normals = _unit(np.einsum("ij,ijk->ik", w, self.normals[tri]))
        else:
            assert self._tree is not None
            dist, idx = self._tree.query(points, k=self._k)
            weights = 1.0 / (dist + 0.05)
            normals = _unit(np.einsum("ij,ijk->ik", weights, self.normals[idx]))
            centre = np.einsum("ij,ijk->ik", weights, self.model.points[idx]) / weights.sum(
                axis=1, keepdims=True
            )
            proj = points - np.einsum("ij,ij->i", points - centre, normals)[:, None] * normals
        return Projection(proj, normals, np.linalg.norm(points - proj, axis=1))
