"""ICP: point-to-point (the paper's), robust point-to-plane, and refinement on the surface.

Every function takes a target whose nearest-neighbour structure was built ONCE (a
:class:`PointTarget` or a :class:`aligner_engine.surface.Surface`) and the curve points in
the curve frame with a start ``T_model_curve``; it returns the improved ``T_model_curve``.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from pykdtree.kdtree import KDTree

from aligner_engine.se3 import apply_T, rotvec_to_matrix


@dataclass(frozen=True)
class PointTarget:
    """Model points (and normals) with a KD-tree, built once and queried by every ICP run.

    points : (m, 3) float64; normals : (m, 3) float64 unit, or None. The tree is pykdtree's:
    it imports in milliseconds, where scipy.spatial's import costs more than a registration.
    """

    points: np.ndarray
    normals: np.ndarray | None
    tree: KDTree

    @classmethod
    def build(cls, points: np.ndarray, normals: np.ndarray | None = None) -> PointTarget:
        points = np.ascontiguousarray(points, dtype=np.float64)
        return cls(points=points, normals=normals, tree=KDTree(points))

    def nearest(
        self, query: np.ndarray, within_mm: float = np.inf
    ) -> tuple[np.ndarray, np.ndarray]:
        """Distances (n,) and indices (n,) of the nearest model point to each query (n, 3).

        With ``within_mm`` the search stops at that radius (much faster for far points): those
        get distance inf and index 0.
        """
        distances, indices = self.neighbours(query, 1, within_mm)
        return distances[:, 0], indices[:, 0]

    def neighbours(
        self, query: np.ndarray, k: int, within_mm: float = np.inf
    ) -> tuple[np.ndarray, np.ndarray]:
        """Distances (n, k) and indices (n, k) int64 of the k nearest model points to each
        query (n, 3), nearest first; past ``within_mm`` (or past the m points) distance inf
        and index 0."""
        n, found = len(query), min(k, len(self.points))
        distances = np.full((n, k), np.inf)
        indices = np.zeros((n, k), dtype=np.int64)
        d, i = self.tree.query(
            np.ascontiguousarray(query, dtype=np.float64),
            k=found,
            distance_upper_bound=within_mm if np.isfinite(within_mm) else None,
        )
        distances[:, :found] = np.asarray(d).reshape(n, found)
        indices[:, :found] = np.where(np.isfinite(distances[:, :found]), i.reshape(n, found), 0)
        return distances, indices


@dataclass(frozen=True)
class IcpResult:
    """T_model_curve : (4, 4); mean_mm / max_mm : nearest distances at the end."""

    T_model_curve: np.ndarray
    iterations: int
    mean_mm: float
    max_mm: float
    converged: bool


def kabsch(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Rigid T minimising sum w |T source - target|².

    source, target : (..., n, 3); weights : (..., n) or None (all 1). Returns (..., 4, 4):
    with leading dimensions, one transform per stack of pairs.
    """
    w = np.ones(source.shape[:-1]) if weights is None else weights
    w_sum = w.sum(axis=-1)[..., None]
    cs = (w[..., None] * source).sum(axis=-2) / w_sum
    ct = (w[..., None] * target).sum(axis=-2) / w_sum
    weighted = (source - cs[..., None, :]) * w[..., None]
    H = np.swapaxes(weighted, -1, -2) @ (target - ct[..., None, :])
    U, _, Vt = np.linalg.svd(H)
    V, Ut = np.swapaxes(Vt, -1, -2), np.swapaxes(U, -1, -2)
    # A reflection is turned into the nearest rotation (flip the least singular direction).
    V[..., :, 2] *= np.sign(np.linalg.det(V @ Ut))[..., None]
    R = V @ Ut
    T = np.zeros((*R.shape[:-2], 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = ct - (R @ cs[..., None])[..., 0]
    T[..., 3, 3] = 1.0
    return T


def icp_point_to_point(
    target: PointTarget,
    curve: np.ndarray,
    T_start: np.ndarray,
    iterations: int,
    convergence_mm: float,
    max_correspondence_mm: float | None = None,
) -> IcpResult:
    """The paper's ICP: nearest model point re-matched every iteration, closed-form update.

    curve : (n, 3) float64 in the curve frame. With ``max_correspondence_mm`` pairs farther
    than that are left out (None: every pair counts, as in the paper).
    """
    T = T_start.copy()
    moved = apply_T(T, curve)
    used = 0
    converged = False
    for used in range(1, iterations + 1):  # noqa: B007 - the count is reported
        distances, indices = target.nearest(moved)
        weights = None
        if max_correspondence_mm is not None:
            weights = (distances <= max_correspondence_mm).astype(np.float64)
            if weights.sum() < 3:
                break
        step = kabsch(moved, target.points[indices], weights)
        new_moved = apply_T(step, moved)
        T = step @ T
        shift = float(np.max(np.linalg.norm(new_moved - moved, axis=1)))
        moved = new_moved
        if shift < convergence_mm:
            converged = True
            break
    distances, _ = target.nearest(moved)
    return IcpResult(T, used, float(distances.mean()), float(distances.max()), converged)


def point_to_plane_step(
    moved: np.ndarray, closest: np.ndarray, normals: np.ndarray, weights: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """One Gauss-Newton step of weighted point-to-plane.

    moved, closest, normals : (..., n, 3); weights : (..., n). Returns the incremental T
    (..., 4, 4) and the 6x6 normal matrix (..., 6, 6) (rotation about the points' centroid,
    scaled to mm by their RMS radius, so its eigenvalues compare rotation with translation).
    With leading dimensions, one step per stack of points.
    """
    # Sums over the points as matmuls and the cross product by components: numpy's
    # reductions and np.cross over (n, 3) arrays cost several times more here.
    n = moved.shape[-2]
    centroid = (np.full((1, n), 1.0 / n) @ moved)[..., 0, :]
    p = moved - centroid[..., None, :]
    radius = np.sqrt((p * p).reshape(*p.shape[:-2], 3 * n).sum(axis=-1) / n)
    radius = np.where(radius > 0, radius, 1.0)[..., None]
    J = np.empty((*p.shape[:-1], 6))
    px, py, pz = p[..., 0], p[..., 1], p[..., 2]
    nx, ny, nz = normals[..., 0], normals[..., 1], normals[..., 2]
    J[..., 0] = (py * nz - pz * ny) * radius
    J[..., 1] = (pz * nx - px * nz) * radius
    J[..., 2] = (px * ny - py * nx) * radius
    J[..., 3:] = normals
    r = np.einsum("...j,...j->...", moved - closest, normals)
    JW = J * weights[..., None]
    JWt = np.swapaxes(JW, -1, -2)
    A = JWt @ J
    b = -(JWt @ r[..., None])[..., 0]
    damped = A + 1e-9 * np.trace(A, axis1=-2, axis2=-1)[..., None, None] * np.eye(6)
    x = np.zeros(b.shape)
    for at in np.ndindex(b.shape[:-1]):  # one system at a time: a singular one moves nothing
        with contextlib.suppress(np.linalg.LinAlgError):
            x[at] = np.linalg.solve(damped[at], b[at])
    R = rotvec_to_matrix(x[..., :3] * radius)
    # Rotate about the centroid, then translate.
    step = np.zeros((*R.shape[:-2], 4, 4))
    step[..., :3, :3] = R
    step[..., :3, 3] = centroid - (R @ centroid[..., None])[..., 0] + x[..., 3:]
    step[..., 3, 3] = 1.0
    return step, A


def huber_weights(residuals: np.ndarray, scale: float) -> np.ndarray:
    """Huber IRLS weights: 1 inside ``scale``, scale/|r| outside."""
    a = np.abs(residuals)
    return np.where(a <= scale, 1.0, scale / np.maximum(a, 1e-300))


def icp_trimmed(
    target: PointTarget,
    curve: np.ndarray,
    T_starts: np.ndarray,
    iterations: int,
    max_correspondence_mm: float,
    final_correspondence_mm: float,
    convergence_mm: float,
) -> list[IcpResult]:
    """Point-to-point ICP whose correspondence limit shrinks from a coarse start, run from
    every start at once.

    curve : (n, 3) float64 in the curve frame; T_starts : (k, 4, 4) start T_model_curve.
    The limit falls geometrically from ``max_correspondence_mm`` to
    ``final_correspondence_mm`` over the iterations, so a start a few mm off is pulled in
    while outliers and missing stretches do not drag the pose. Each start stops on its own
    (converged, or fewer than 6 pairs); the others go on. Returns one result per start, in
    order. The starts share each nearest-point query and Kabsch solve (one call for all of
    them rather than one per start: the per-call overhead was most of the work).
    """
    T, moved = _stacked(T_starts, curve)
    k, n = moved.shape[:2]
    limits = np.geomspace(max_correspondence_mm, final_correspondence_mm, max(iterations, 1))
    used = np.zeros(k, dtype=np.int64)
    converged = np.zeros(k, dtype=bool)
    last = np.full((k, n), np.inf)  # each start's distances at its last query
    running = np.arange(k)
    for limit in limits[:iterations]:
        if not len(running):
            break
        used[running] += 1
        distances, indices = target.nearest(moved[running].reshape(-1, 3), within_mm=limit)
        distances, indices = distances.reshape(-1, n), indices.reshape(-1, n)
        last[running] = distances
        weights = (distances <= limit).astype(np.float64)
        enough = weights.sum(axis=1) >= 6
        running, weights, indices = running[enough], weights[enough], indices[enough]
        step = kabsch(moved[running], target.points[indices], weights)
        shift = _advance(T, moved, running, step)
        done = (shift < convergence_mm) & (limit <= final_correspondence_mm * 1.001)
        converged[running[done]] = True
        running = running[~done]
    return _results(T, used, last, converged)


def icp_point_to_plane(
    target: PointTarget,
    curve: np.ndarray,
    T_starts: np.ndarray,
    iterations: int,
    max_correspondence_mm: float,
    huber_mm: float,
    convergence_mm: float,
) -> list[IcpResult]:
    """Huber-weighted point-to-plane ICP against the target's points and normals, run from
    every start at once.

    curve : (n, 3) float64 in the curve frame; T_starts : (k, 4, 4). Each start stops on its
    own (converged, or fewer than 6 pairs); returns one result per start, in order.
    """
    assert target.normals is not None
    T, moved = _stacked(T_starts, curve)
    k, n = moved.shape[:2]
    used = np.zeros(k, dtype=np.int64)
    converged = np.zeros(k, dtype=bool)
    last = np.full((k, n), np.inf)  # each start's distances at its last query
    running = np.arange(k)
    for _ in range(iterations):
        if not len(running):
            break
        used[running] += 1
        distances, indices = target.nearest(
            moved[running].reshape(-1, 3), within_mm=max_correspondence_mm
        )
        distances, indices = distances.reshape(-1, n), indices.reshape(-1, n)
        last[running] = distances
        keep = distances <= max_correspondence_mm
        enough = keep.sum(axis=1) >= 6
        running, keep, indices = running[enough], keep[enough], indices[enough]
        closest = target.points[indices]
        normals = target.normals[indices]
        residuals = ((moved[running] - closest) * normals).sum(axis=-1)
        weights = keep * huber_weights(residuals, huber_mm)
        step, _ = point_to_plane_step(moved[running], closest, normals, weights)
        shift = _advance(T, moved, running, step)
        done = shift < convergence_mm
        converged[running[done]] = True
        running = running[~done]
    return _results(T, used, last, converged)


def _stacked(T_starts: np.ndarray, curve: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The starts (k, 4, 4) as a float64 copy, and the curve (n, 3) moved by each (k, n, 3)."""
    T = np.array(T_starts, dtype=np.float64).reshape(-1, 4, 4)
    return T, apply_T(T, np.broadcast_to(curve, (len(T), len(curve), 3)))


def _advance(T: np.ndarray, moved: np.ndarray, running: np.ndarray, step: np.ndarray) -> np.ndarray:
    """Apply ``step`` (r, 4, 4) to the running starts' T and moved curve in place; returns
    each one's largest point shift (r,)."""
    new_moved = apply_T(step, moved[running])
    T[running] = step @ T[running]
    shift = np.linalg.norm(new_moved - moved[running], axis=2).max(axis=1)
    moved[running] = new_moved
    return np.asarray(shift)


def _results(
    T: np.ndarray, used: np.ndarray, last: np.ndarray, converged: np.ndarray
) -> list[IcpResult]:
    """One IcpResult per start, scored by the distances of its last correspondences (those
    found within the limit; the caller ranks results)."""
    results = []
    for s in range(len(T)):
        found = last[s][np.isfinite(last[s])] if used[s] else np.zeros(1)
        mean, worst = (float(found.mean()), float(found.max())) if len(found) else (np.inf, np.inf)
        results.append(IcpResult(T[s], int(used[s]), mean, worst, bool(converged[s])))
    return results


class SurfaceMatchLike(Protocol):
    """closest, normals : (n, 3); distances : (n,) (e.g. surface.SurfaceMatch)."""

    @property
    def closest(self) -> np.ndarray: ...
    @property
    def normals(self) -> np.ndarray: ...
    @property
    def distances(self) -> np.ndarray: ...


class MatchesSurface(Protocol):
    """Anything that finds the closest surface points of queries (n, 3), e.g. surface.Surface."""

    def match(self, query: np.ndarray) -> SurfaceMatchLike: ...


@dataclass(frozen=True)
class RefineResult:
    """T_model_curve : (4, 4); normal_matrix : (6, 6) of the last step (zeros if none)."""

    T_model_curve: np.ndarray
    iterations: int
    normal_matrix: np.ndarray


def refine_on_surface(
    surface: MatchesSurface,
    curve: np.ndarray,
    T_starts: np.ndarray,
    iterations: int,
    convergence_mm: float,
    huber_mm: float,
    reject_mm: float,
) -> list[RefineResult]:
    """Huber-weighted point-to-plane (point-to-triangle on a mesh) against the full surface,
    from every start at once.

    curve : (n, 3) float64 in the curve frame; T_starts : (k, 4, 4). Points farther than
    ``reject_mm`` from the surface get no weight (outliers). Each start stops on its own
    (converged, or fewer than 6 weighted points); returns one result per start, in order.
    """
    T, moved = _stacked(T_starts, curve)
    k, n = moved.shape[:2]
    A = np.zeros((k, 6, 6))
    used = np.zeros(k, dtype=np.int64)
    running = np.arange(k)
    for _ in range(iterations):
        if not len(running):
            break
        used[running] += 1
        match = surface.match(moved[running].reshape(-1, 3))
        closest = match.closest.reshape(-1, n, 3)
        normals = match.normals.reshape(-1, n, 3)
        residuals = np.einsum("...j,...j->...", moved[running] - closest, normals)
        weights = (match.distances.reshape(-1, n) <= reject_mm) * huber_weights(residuals, huber_mm)
        enough = np.count_nonzero(weights, axis=1) >= 6
        running, closest, normals = running[enough], closest[enough], normals[enough]
        step, A[running] = point_to_plane_step(moved[running], closest, normals, weights[enough])
        shift = _advance(T, moved, running, step)
        running = running[shift >= convergence_mm]
    return [RefineResult(T[s], int(used[s]), A[s]) for s in range(k)]
