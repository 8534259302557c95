"""Distances to the model surface, the result's scores, its trust figures and its status.

The surface is the mesh when triangles are given (exact closest point on a triangle, Open3D
``RaycastingScene``), otherwise the full-resolution cloud with its normals (distance to the
tangent plane of the nearest point). Thresholds live in :class:`TrustConfig`; how their
defaults were measured is in ``docs/registration.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from aligner_engine.config import TrustConfig
from aligner_engine.icp import PointTarget
from aligner_engine.se3 import PoseError

Status = Literal["ok", "needs_review", "failed"]
CLOUD_FITS = ("normals", "plane", "quadric")


@dataclass(frozen=True)
class SurfaceMatch:
    """Closest surface point of each query: closest, normals : (n, 3); distances : (n,)."""

    closest: np.ndarray
    normals: np.ndarray
    distances: np.ndarray


class Surface:
    """The model surface: mesh (point-to-triangle) or cloud with normals (point-to-plane).

    On a cloud with ``neighbours`` = 1 the surface is the nearest sample's tangent plane; with
    more, the local surface fitted as ``fit`` says (see :meth:`match`).
    """

    def __init__(
        self,
        points: np.ndarray,
        normals: np.ndarray | None,
        triangles: np.ndarray | None,
        neighbours: int = 1,
        fit: str = "normals",
    ) -> None:
        if fit not in CLOUD_FITS:
            raise ValueError(f"cloud surface fit must be one of {CLOUD_FITS}, not {fit!r}")
        self.is_mesh = triangles is not None
        self.neighbours = neighbours
        self.fit = fit
        # Open3D works in float32: centre the coordinates so they keep ~1e-5 mm resolution.
        self._centre = points.mean(axis=0)
        if triangles is not None:
            import open3d as o3d  # only meshes need it; a cloud's registration starts faster

            tri = np.asarray(triangles, dtype=np.int64)
            p = points[tri]
            n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
            length = np.linalg.norm(n, axis=1, keepdims=True)
            self._face_normals = n / np.where(length > 0, length, 1.0)
            self._scene = o3d.t.geometry.RaycastingScene()
            self._scene.add_triangles(
                o3d.core.Tensor.from_numpy((points - self._centre).astype(np.float32)),
                o3d.core.Tensor.from_numpy(tri.astype(np.uint32)),
            )
        else:
            if normals is None:
                raise ValueError("a point-cloud surface needs normals")
            self._cloud = PointTarget.build(points, normals)

    @classmethod
    def from_target(cls, target: PointTarget) -> Surface:
        """A cloud surface over an existing KD-tree (nearest samples' tangent planes)."""
        surface = object.__new__(cls)
        surface.is_mesh, surface.neighbours, surface.fit = False, 1, "normals"
        surface._centre = target.points.mean(axis=0)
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

    def match(self, query: np.ndarray) -> SurfaceMatch:
        """Closest surface points of query (n, 3) float64."""
        if self.is_mesh:
            import open3d as o3d

            local = (query - self._centre).astype(np.float32)
            answer = self._scene.compute_closest_points(o3d.core.Tensor.from_numpy(local))
            closest = answer["points"].numpy().astype(np.float64) + self._centre
            normals = self._face_normals[answer["primitive_ids"].numpy().astype(np.int64)]
            distances = np.linalg.norm(query - closest, axis=1)
            return SurfaceMatch(closest, normals, distances)
        if self.neighbours <= 1:
            euclid, indices = self._cloud.nearest(query)
            closest = self._cloud.points[indices]
            assert self._cloud.normals is not None
            normals = self._cloud.normals[indices]
        else:
            # The surface near the query from its k nearest samples (Gaussian weights):
            # "normals": their mean point and mean normal; "plane": their weighted PCA plane
            # (oriented like their normals); "quadric": a quadratic height field over it.
            d, idx = self._cloud.tree.query(query, k=self.neighbours)
            h = np.maximum(d[:, :1], 1e-9) * 1.5
            w = np.exp(-((d / h) ** 2))
            w /= w.sum(axis=1, keepdims=True)
            nb = self._cloud.points[idx]
            closest = np.einsum("ij,ijk->ik", w, nb)
            assert self._cloud.normals is not None
            normals = np.einsum("ij,ijk->ik", w, self._cloud.normals[idx])
            normals /= np.linalg.norm(normals, axis=1, keepdims=True)
            if self.fit in ("plane", "quadric"):
                centred = nb - closest[:, None, :]
                cov = np.einsum("ij,ijk,ijl->ikl", w, centred, centred)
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
    A = np.einsum("ij,ijk,ijl->ikl", w, basis, basis) + 1e-9 * np.eye(6)
    b = np.einsum("ij,ijk,ij->ik", w, basis, h)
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


@dataclass(frozen=True)
class RegistrationScores:
    """Distances (mm) from the registered curve points to the model surface."""

    mean_mm: float
    max_mm: float
    p95_mm: float
    rms_mm: float
    inlier_fraction: float
    inlier_rms_mm: float
    robust_sigma_mm: float
    n_points: int


@dataclass(frozen=True)
class TrustFigures:
    """How far the result can be trusted (docs/registration.md explains each figure).

    ambiguity_ratio : best rival score in another basin / best score (None: no rival found).
    residual_ratio : robust sigma of the surface distances (1.4826 median) / noise_mm.
    noise_mm : noise the curve itself shows (robust Savitzky-Golay residual), floored.
    constraint_ratio : min / max eigenvalue of the point-to-plane normal matrix (reported only).
    gap_fraction : largest gap between consecutive curve points / curve length.
    """

    ambiguity_ratio: float | None
    best_score_mm: float
    rival_score_mm: float | None
    residual_ratio: float
    noise_mm: float
    inlier_fraction: float
    constraint_ratio: float
    gap_fraction: float
    n_solutions: int


def inlier_threshold_mm(noise_mm: float, config: TrustConfig) -> float:
    """Distance under which a curve point counts as on the surface."""
    return max(config.inlier_mm, config.inlier_noise_factor * noise_mm)


def compute_scores(
    distances: np.ndarray, noise_mm: float, config: TrustConfig
) -> RegistrationScores:
    """distances : (n,) surface distances of the registered curve points."""
    inliers = distances <= inlier_threshold_mm(noise_mm, config)
    inlier_d = distances[inliers]
    return RegistrationScores(
        mean_mm=float(distances.mean()),
        max_mm=float(distances.max()),
        p95_mm=float(np.percentile(distances, 95)),
        rms_mm=float(np.sqrt((distances**2).mean())),
        inlier_fraction=float(inliers.mean()),
        inlier_rms_mm=float(np.sqrt((inlier_d**2).mean()))
        if len(inlier_d)
        else float(distances.mean()),
        # 1.4826 x median |d| estimates the noise sigma across the surface when the pose is
        # right; outliers and a missing stretch barely move it, a wrong pose inflates it.
        robust_sigma_mm=1.4826 * float(np.median(distances)),
        n_points=len(distances),
    )


def trimmed_score_mm(distances: np.ndarray, keep: float = 0.9) -> float:
    """Mean of the smallest ``keep`` fraction of distances: outliers do not decide rankings."""
    k = max(1, round(keep * len(distances)))
    return float(np.partition(distances, k - 1)[:k].mean())


def curve_noise_mm(curve: np.ndarray, config: TrustConfig) -> float:
    """Per-axis noise sigma the curve shows: robust residual of a local cubic along the loop.

    curve : (n, 3) ordered closed polyline. The residual of a Savitzky-Golay fit has variance
    sigma² (1 - c0) for white noise (c0 = the filter's centre weight), which is undone here.
    """
    half = max(1, min(config.noise_window, len(curve) - 1) // 2)
    order = min(config.noise_polyorder, 2 * half - 1)
    weights = savitzky_golay_weights(half, order)
    offsets = np.arange(-half, half + 1)
    neighbours = curve[(np.arange(len(curve))[:, None] + offsets[None, :]) % len(curve)]
    smooth = np.einsum("k,nkd->nd", weights, neighbours)
    c0 = float(weights[half])
    residual = (curve - smooth).ravel()
    sigma = 1.4826 * float(np.median(np.abs(residual))) / np.sqrt(max(1.0 - c0, 1e-6))
    return max(sigma, config.noise_floor_mm)


def savitzky_golay_weights(half: int, order: int) -> np.ndarray:
    """Centre-point weights (2 half + 1,) of a least-squares polynomial of ``order``.

    The same numbers as scipy.signal.savgol_coeffs(2 half + 1, order) (a test checks it);
    written out because importing scipy.signal alone costs about a second of CLI start-up.
    """
    x = np.arange(-half, half + 1, dtype=np.float64)
    vandermonde = x[:, None] ** np.arange(order + 1)[None, :]
    return np.linalg.pinv(vandermonde)[0]


def gap_fraction(curve: np.ndarray) -> float:
    """Largest step between consecutive points of the closed loop / the loop's length."""
    steps = np.linalg.norm(np.roll(curve, -1, axis=0) - curve, axis=1)
    total = float(steps.sum())
    return float(steps.max()) / total if total > 0 else 0.0


def decide_status(
    scores: RegistrationScores, trust: TrustFigures, config: TrustConfig
) -> tuple[Status, tuple[str, ...]]:
    """ok only when every figure is inside its limit; reasons name each limit that is not."""
    if scores.inlier_fraction < config.fail_inlier_fraction or (
        scores.robust_sigma_mm > config.fail_sigma_mm
    ):
        return "failed", ("no_fit",)
    reasons: list[str] = []
    if trust.ambiguity_ratio is not None and trust.ambiguity_ratio < config.min_ambiguity_ratio:
        reasons.append("ambiguous")
    if trust.residual_ratio > config.max_residual_ratio:
        reasons.append("residual_high")
    if trust.gap_fraction > config.max_gap_fraction:
        reasons.append("partial_curve")
    if scores.inlier_fraction < config.min_inlier_fraction:
        reasons.append("low_inlier_fraction")
    if scores.max_mm > config.max_distance_mm:
        reasons.append("distance_over_limit")
    return ("needs_review" if reasons else "ok"), tuple(reasons)


def pose_is_right(error: PoseError, noise_sigma_mm: float) -> bool:
    """Issue 2's success criterion against ground truth: rotation < 0.5° and max curve-point
    error < 0.2 mm + 3 sigma (sigma: the noise put on the curve)."""
    return error.rotation_deg < 0.5 and error.max_point_error_mm < 0.2 + 3.0 * noise_sigma_mm
