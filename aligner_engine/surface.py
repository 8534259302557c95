"""The model surface: closest point, normal, distance (and face id on a mesh) of query points.

A mesh is answered exactly, in float64 (libigl's AABB tree: closest point on the triangles,
the face's normal and id, barycentric coordinates for interpolating vertex values; Open3D's
``RaycastingScene`` did this before, but importing any part of Open3D costs about 0.9 s).
A point cloud with normals is answered by the tangent plane of its nearest sample, or by a
local surface fitted to its k nearest samples (see :meth:`Surface.match`). Also the voxel grid
that thins point sets (:func:`voxel_downsample`, :func:`voxel_first_points`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aligner_engine.icp import PointTarget
from aligner_engine.io import Model
from aligner_engine.memo import PerObject

CLOUD_FITS = ("normals", "plane", "quadric")
# How a cloud's k nearest samples are weighted: "gaussian" (width 1.5 x the nearest distance:
# local, for scoring and registration) or "inverse_distance" (1 / (d + softening): smoother
# normals, for the path planner's tool axes).
CLOUD_WEIGHTS = ("gaussian", "inverse_distance")
INVERSE_DISTANCE_SOFTENING_MM = 0.05


@dataclass(frozen=True)
class SurfaceMatch:
    """Closest surface point of each query: closest, normals : (n, 3); distances : (n,).

    On a mesh also face_ids : (n,) int64 (row of the triangles) and uvs : (n, 2) float64, the
    barycentric coordinates of the closest point on that face (for :meth:`Surface.interpolate`);
    None on a cloud.
    """

    closest: np.ndarray
    normals: np.ndarray
    distances: np.ndarray
    face_ids: np.ndarray | None = None
    uvs: np.ndarray | None = None


class Surface:
    """The model surface: mesh (point-to-triangle) or cloud with normals (point-to-plane).

    points : (m, 3) float64; normals : (m, 3) unit or None (a cloud needs them); triangles :
    (f, 3) int or None. On a cloud with ``neighbours`` = 1 the surface is the nearest sample's
    tangent plane; with more, the local surface fitted as ``fit`` says to the samples weighted
    as ``weights`` says (see :meth:`match`).
    """

    def __init__(
        self,
        points: np.ndarray,
        normals: np.ndarray | None,
        triangles: np.ndarray | None,
        neighbours: int = 1,
        fit: str = "normals",
        weights: str = "gaussian",
    ) -> None:
        if fit not in CLOUD_FITS:
            raise ValueError(f"cloud surface fit must be one of {CLOUD_FITS}, not {fit!r}")
        if weights not in CLOUD_WEIGHTS:
            raise ValueError(f"cloud weights must be one of {CLOUD_WEIGHTS}, not {weights!r}")
        self.is_mesh = triangles is not None
        self.neighbours = neighbours
        self.fit = fit
        self.weights = weights
        if triangles is not None:
            import igl  # only meshes need it

            tri = np.ascontiguousarray(triangles, dtype=np.int64)
            p = points[tri]
            n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
            length = np.linalg.norm(n, axis=1, keepdims=True)
            self._triangles = tri
            self._vertices = np.ascontiguousarray(points, dtype=np.float64)
            self._face_normals = n / np.where(length > 0, length, 1.0)
            self._tree = igl.AABB()
            self._tree.init(self._vertices, tri)
        else:
            if normals is None:
                raise ValueError("a point-cloud surface needs normals")
            self._cloud = PointTarget.build(points, normals)

    @classmethod
    def from_target(cls, target: PointTarget) -> Surface:
        """A cloud surface over an existing KD-tree (nearest samples' tangent planes)."""
        surface = object.__new__(cls)
        surface.is_mesh, surface.neighbours, surface.fit = False, 1, "normals"
        surface.weights = "gaussian"
        surface._cloud = target
        return surface

    def coarse(self) -> Surface:
        """The same surface answered cheaply: a cloud by its nearest sample's tangent plane
        (a mesh is exact and cheap already). Used to converge before the fine fit."""
        if self.is_mesh or self.neighbours <= 1:
            return self
        view = object.__new__(Surface)
        view.__dict__.update(self.__dict__)
        view.neighbours, view.fit = 1, "normals"
        return view

    def interpolate(self, match: SurfaceMatch, vertex_values: np.ndarray) -> np.ndarray:
        """Per-vertex values (m, d) of a mesh interpolated at the matched points -> (n, d)."""
        if match.face_ids is None or match.uvs is None:
            raise ValueError("only a mesh match carries faces to interpolate over")
        uv = match.uvs.astype(np.float64)
        w = np.column_stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])
        return np.einsum("ij,ijk->ik", w, vertex_values[self._triangles[match.face_ids]])

    def match(self, query: np.ndarray) -> SurfaceMatch:
        """Closest surface points of query (n, 3) float64."""
        if self.is_mesh:
            query = np.ascontiguousarray(query, dtype=np.float64)
            _, face_ids, closest = self._tree.squared_distance(
                self._vertices, self._triangles, query
            )
            face_ids = np.asarray(face_ids, dtype=np.int64).reshape(-1)
            closest = np.asarray(closest, dtype=np.float64).reshape(-1, 3)
            return SurfaceMatch(
                closest,
                self._face_normals[face_ids],
                np.linalg.norm(query - closest, axis=1),
                face_ids,
                _barycentric_uv(closest, self._vertices[self._triangles[face_ids]]),
            )
        if self.neighbours <= 1:
            euclid, indices = self._cloud.nearest(query)
            closest = self._cloud.points[indices]
            assert self._cloud.normals is not None
            normals = self._cloud.normals[indices]
        else:
            # The surface near the query from its k nearest samples (weighted):
            # "normals": their mean point and mean normal; "plane": their weighted PCA plane
            # (oriented like their normals); "quadric": a quadratic height field over it.
            d, idx = self._cloud.neighbours(query, self.neighbours)
            if self.weights == "gaussian":
                h = np.maximum(d[:, :1], 1e-9) * 1.5
                w = np.exp(-((d / h) ** 2))
            else:
                w = 1.0 / (d + INVERSE_DISTANCE_SOFTENING_MM)
            w /= w.sum(axis=1, keepdims=True)
            # Weighted sums as batched matmuls: several times faster than einsum here.
            nb = self._cloud.points[idx]
            closest = (w[:, None, :] @ nb)[:, 0]
            assert self._cloud.normals is not None
            normals = (w[:, None, :] @ self._cloud.normals[idx])[:, 0]
            normals /= np.linalg.norm(normals, axis=1, keepdims=True)
            if self.fit in ("plane", "quadric"):
                centred = nb - closest[:, None, :]
                cov = np.swapaxes(centred * w[:, :, None], 1, 2) @ centred
                _, vecs = np.linalg.eigh(cov)
                fitted = vecs[:, :, 0]
                sign = np.sign((fitted * normals).sum(axis=1, keepdims=True))
                normals = fitted * np.where(sign == 0, 1.0, sign)
                if self.fit == "quadric":
                    closest, normals = _quadric_foot(query, nb, w, closest, vecs, normals)
            euclid = d[:, 0]
        along = np.abs(((query - closest) * normals).sum(axis=1))
        # The tangent-plane distance holds while the point is over the sampled patch; past
        # a few sample spacings sideways the Euclidean distance is the honest figure.
        sideways = np.sqrt(np.maximum(euclid**2 - along**2, 0.0))
        distances = np.where(sideways < 0.5, along, euclid)
        # Project onto the local plane, so point-to-plane steps see the plane's foot point.
        foot = query - ((query - closest) * normals).sum(axis=1, keepdims=True) * normals
        return SurfaceMatch(np.where((sideways < 0.5)[:, None], foot, closest), normals, distances)


def _mesh_surface(model: Model) -> Surface:
    if model.triangles is None:
        raise ValueError(f"{model.name}: not a mesh")
    return Surface(np.asarray(model.points, dtype=np.float64), None, model.triangles)


# A mesh's surface (its AABB tree), built once per Model object: registration and the z
# profile after it (the registration pictures) share it.
mesh_surface_of: PerObject[Model, Surface] = PerObject(_mesh_surface)


def _barycentric_uv(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """(u, v) (n, 2) of points (n, 3) on their triangles corners (n, 3, 3):
    point = (1 - u - v) a + u b + v c."""
    e1 = corners[:, 1] - corners[:, 0]
    e2 = corners[:, 2] - corners[:, 0]
    r = points - corners[:, 0]
    d11, d12, d22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    r1, r2 = (r * e1).sum(1), (r * e2).sum(1)
    det = d11 * d22 - d12 * d12
    safe = np.where(det > 0, det, 1.0)  # a degenerate face: its first corner
    u = np.where(det > 0, (d22 * r1 - d12 * r2) / safe, 0.0)
    v = np.where(det > 0, (d11 * r2 - d12 * r1) / safe, 0.0)
    return np.column_stack([u, v])


def _quadric_foot(
    query: np.ndarray,
    nb: np.ndarray,
    w: np.ndarray,
    centre: np.ndarray,
    frames: np.ndarray,
    normals: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares height field h(u, v) (quadratic) over the fitted plane."""
    e1, e2 = frames[:, :, 2], frames[:, :, 1]
    rel = nb - centre[:, None, :]
    u = np.einsum("ijk,ik->ij", rel, e1)
    v = np.einsum("ijk,ik->ij", rel, e2)
    h = np.einsum("ijk,ik->ij", rel, normals)
    basis = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], axis=2)  # (n, k, 6)
    A = np.swapaxes(basis * w[:, :, None], 1, 2) @ basis + 1e-9 * np.eye(6)
    b = ((w * h)[:, None, :] @ basis)[:, 0]
    c = np.linalg.solve(A, b[:, :, None])[:, :, 0]
    q = query - centre
    uq = np.einsum("ij,ij->i", q, e1)
    vq = np.einsum("ij,ij->i", q, e2)
    hq = (
        c[:, 0] * uq**2
        + c[:, 1] * uq * vq
        + c[:, 2] * vq**2
        + c[:, 3] * uq
        + c[:, 4] * vq
        + c[:, 5]
    )
    hu = 2 * c[:, 0] * uq + c[:, 1] * vq + c[:, 3]
    hv = c[:, 1] * uq + 2 * c[:, 2] * vq + c[:, 4]
    foot = centre + uq[:, None] * e1 + vq[:, None] * e2 + hq[:, None] * normals
    n = normals - hu[:, None] * e1 - hv[:, None] * e2
    return foot, n / np.linalg.norm(n, axis=1, keepdims=True)


def _voxel_cells(points: np.ndarray, voxel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """The occupied voxel (grid anchored at the points' minimum) of each point: (n,) row of
    the occupied cells in key order, and (m,) the number of points in each cell."""
    # Per coordinate on contiguous rows: numpy's axis-0 reductions of an (n, 3) array are
    # about 20x slower than the same over (3, n) rows.
    rows = np.ascontiguousarray(np.asarray(points, dtype=np.float64).T)
    ijk = np.floor((rows - rows.min(axis=1, keepdims=True)) / voxel_mm).astype(np.int64)
    dims = ijk.max(axis=1) + 1
    keys = (ijk[0] * dims[1] + ijk[1]) * dims[2] + ijk[2]
    cells = int(np.prod(dims))
    if cells <= 16 * len(points):  # a dense count array is cheaper than sorting the keys
        per_cell = np.bincount(keys, minlength=cells)
        occupied = np.flatnonzero(per_cell)
        remap = np.zeros(cells, dtype=np.int64)
        remap[occupied] = np.arange(len(occupied))
        return remap[keys], per_cell[occupied]
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    return inverse, counts


def voxel_downsample(
    points: np.ndarray, normals: np.ndarray, voxel_mm: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean point and mean (unit) normal of each occupied voxel, like Open3D's
    ``voxel_down_sample``. points, normals : (n, 3) -> (m, 3), (m, 3), and (n,) the voxel
    (row of the result) of each input point."""
    inverse, counts = _voxel_cells(points, voxel_mm)
    m = len(counts)
    point_rows = np.ascontiguousarray(np.asarray(points, dtype=np.float64).T)
    normal_rows = np.ascontiguousarray(np.asarray(normals, dtype=np.float64).T)
    mean_points = (
        np.stack([np.bincount(inverse, weights=r, minlength=m) for r in point_rows], axis=1)
        / counts[:, None]
    )
    sum_normals = np.stack(
        [np.bincount(inverse, weights=r, minlength=m) for r in normal_rows], axis=1
    )
    length = np.linalg.norm(sum_normals, axis=1, keepdims=True)
    return mean_points, sum_normals / np.where(length > 0, length, 1.0), inverse


def voxel_first_points(points: np.ndarray, voxel_mm: float) -> np.ndarray:
    """The first point (in input order) of every occupied voxel, (k, 3); deterministic.
    Unlike :func:`voxel_downsample` the kept points are samples, so they stay on the surface."""
    inverse, counts = _voxel_cells(points, voxel_mm)
    first = np.full(len(counts), len(points), dtype=np.int64)
    np.minimum.at(first, inverse, np.arange(len(points)))
    return np.asarray(points[np.sort(first)])
