"""Trim lines as dental CAD exports them, made independently of ``aligner_engine.cases``.

The engine's case generator traces the gum/tooth boundary geodesically, joins it round the
molars, smooths it strongly and resamples it evenly. Factories send something else, so the
path stage is also tested on lines made here by a different route:

- the Euclidean distance of every scan vertex to a dense sample of the tooth faces (not the
  exact point-to-triangle distance, not geodesic); scan-border vertices are forced outside so
  the contour closes inside the scan where a last molar touches the border;
- the iso-distance contour at ``offset_mm`` by marching over the triangles: one point per
  crossed edge, so the spacing is the mesh's (0.1-1 mm, uneven) and the line is scalloped
  between the teeth (turns of 100-170° between consecutive segments where the papillae are);
- a light smoothing on the surface (a few Laplacian steps, each put back on the mesh with
  Open3D's ray-casting closest point), then optional export jitter, uneven spacing (runs of
  points dropped), outliers and a removed stretch;
- moved into another frame by a random rigid transform.

Everything is deterministic from the seed. Used by ``bench/toolpath_robustness.py`` (all 8
scans, every kind) and by a short suite version.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from aligner_engine.io import read_labels, read_model


@dataclass(frozen=True)
class FactoryLineSpec:
    """offset_mm : distance of the line from the teeth. smoothing_steps : Laplacian steps on
    the surface (light: 1). jitter_mm : σ of isotropic export noise. uneven : fraction of points
    dropped in runs (longest gaps 3-5.5 mm). outlier_fraction : points moved 1-4 mm off the
    line (half off the surface along the normal, half sideways within it). missing_fraction :
    one contiguous stretch removed (its points are kept as ground truth for bridging)."""

    offset_mm: float = 1.0
    smoothing_steps: int = 1
    jitter_mm: float = 0.0
    uneven: float = 0.0
    outlier_fraction: float = 0.0
    missing_fraction: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class FactoryLine:
    """line_on_model : (n, 3) the designed line on the scan (before damage), model frame.
    curve : (k, 3) what the factory sends, in its own frame. T_model_curve : (4, 4) truth.
    curve_on_model : (k, 3) the sent points in the model frame. inlier : (k,) False for
    outliers. removed : (r, 3) the stretch taken out (model frame; empty if none)."""

    line_on_model: np.ndarray
    curve: np.ndarray
    T_model_curve: np.ndarray
    curve_on_model: np.ndarray
    inlier: np.ndarray
    removed: np.ndarray


class _Projector:
    def __init__(self, points: np.ndarray, triangles: np.ndarray) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(points.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32))
        )

    def __call__(self, q: np.ndarray) -> np.ndarray:
        ans = self.scene.compute_closest_points(self._o3d.core.Tensor(q.astype(np.float32)))
        return np.asarray(ans["points"].numpy(), dtype=np.float64)


def _tooth_distance(points: np.ndarray, triangles: np.ndarray, tooth: np.ndarray) -> np.ndarray:
    tri = points[triangles[tooth]]
    rng = np.random.default_rng(12345)
    u = rng.random((len(tri), 12, 2))
    flip = u.sum(axis=2) > 1
    u[flip] = 1 - u[flip]
    samples = tri[:, None, 0] + u[..., :1] * (tri[:, None, 1] - tri[:, None, 0])
    samples = samples + u[..., 1:] * (tri[:, None, 2] - tri[:, None, 0])
    cloud = np.vstack([samples.reshape(-1, 3), tri.reshape(-1, 3)])
    return np.asarray(cKDTree(cloud).query(points)[0])


def _border(triangles: np.ndarray, n: int) -> np.ndarray:
    e = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]))
    edges, counts = np.unique(e, axis=0, return_counts=True)
    out = np.zeros(n, bool)
    out[edges[counts == 1].ravel()] = True
    return out


def _contours(points: np.ndarray, triangles: np.ndarray, f: np.ndarray) -> list[np.ndarray]:
    """Closed zero contours of the vertex field f (never exactly 0), longest first."""
    inside = f < 0
    n = len(points)
    loops: list[np.ndarray] = []
    # each crossing face links its two crossed edges
    edge_keys = []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        i, j = triangles[:, a], triangles[:, b]
        edge_keys.append(np.minimum(i, j) * n + np.maximum(i, j))
    keys = np.stack(edge_keys, axis=1)
    crossed = np.stack(
        [inside[triangles[:, a]] != inside[triangles[:, b]] for a, b in ((0, 1), (1, 2), (2, 0))],
        axis=1,
    )
    links: dict[int, list[int]] = {}
    for face in np.flatnonzero(crossed.sum(axis=1) == 2):
        k1, k2 = keys[face][crossed[face]]
        links.setdefault(int(k1), []).append(int(k2))
        links.setdefault(int(k2), []).append(int(k1))
    seen: set[int] = set()
    for start in links:
        if start in seen or len(links[start]) != 2:
            continue
        order, prev, cur = [start], -1, start
        seen.add(start)
        closed = False
        while True:
            nxt = [k for k in links[cur] if k != prev]
            if not nxt or len(links[cur]) != 2:
                break
            if nxt[0] == start:
                closed = True
                break
            if nxt[0] in seen:
                break
            prev, cur = cur, nxt[0]
            seen.add(cur)
            order.append(cur)
        if closed and len(order) > 20:
            e = np.asarray(order)
            a, b = e // n, e % n
            t = f[a] / (f[a] - f[b])
            loops.append(points[a] + t[:, None] * (points[b] - points[a]))
    loops.sort(key=lambda p: -np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    return loops


def design_line(scan: Path, offset_mm: float = 1.0, smoothing_steps: int = 1) -> np.ndarray:
    """The designed trim line on one scan: (n, 3) model frame, dense, scalloped, uneven."""
    mesh = read_model(scan)
    labels = read_labels(scan.with_name(scan.stem + "_labels.json"))
    assert mesh.triangles is not None
    pts, tris = mesh.points, mesh.triangles
    f = _tooth_distance(pts, tris, labels.face_labels > 0) - offset_mm
    f[_border(tris, len(pts))] = np.maximum(f[_border(tris, len(pts))], 0.05)
    f[np.abs(f) < 1e-6] = 1e-6
    line = _contours(pts, tris, f)[0]
    project = _Projector(pts, tris)
    for _ in range(smoothing_steps):
        line = project(0.5 * line + 0.25 * (np.roll(line, 1, 0) + np.roll(line, -1, 0)))
    keep = np.r_[True, np.linalg.norm(np.diff(line, axis=0), axis=1) > 0.02]
    return np.asarray(line[keep])


def factory_line(scan: Path, spec: FactoryLineSpec = FactoryLineSpec()) -> FactoryLine:
    """The designed line of ``scan``, damaged as ``spec`` says and moved to its own frame."""
    rng = np.random.default_rng(spec.seed)
    line = design_line(scan, spec.offset_mm, spec.smoothing_steps)
    n = len(line)
    sent = line.copy()
    removed = np.zeros((0, 3))
    if spec.missing_fraction > 0:
        k = round(spec.missing_fraction * n)
        start = int(rng.integers(n))
        rolled = np.roll(sent, -start, axis=0)
        removed, sent = rolled[:k], rolled[k:]
    if spec.uneven > 0:
        keep = np.ones(len(sent), bool)
        target = round(spec.uneven * len(sent))
        while (~keep).sum() < target:
            i = int(rng.integers(1, len(sent) - 12))
            keep[i : i + int(rng.integers(1, 9))] = False
        # never a run longer than 5.5 mm between kept points
        while True:
            kept = np.flatnonzero(keep)
            gap = np.linalg.norm(sent[kept[1:]] - sent[kept[:-1]], axis=1)
            if gap.max() <= 5.5:
                break
            for g in np.flatnonzero(gap > 5.5):
                keep[(kept[g] + kept[g + 1]) // 2] = True
        sent = sent[keep]
    if spec.jitter_mm > 0:
        sent = sent + rng.normal(0.0, spec.jitter_mm, sent.shape)
    inlier = np.ones(len(sent), bool)
    n_out = round(spec.outlier_fraction * len(sent))
    if n_out:
        idx = rng.choice(np.arange(2, len(sent) - 2), n_out, replace=False)
        inlier[idx] = False
        mesh = read_model(scan)
        assert mesh.normals is not None
        normals = mesh.normals[cKDTree(mesh.points).query(sent[idx])[1]]
        tangent = np.roll(sent, -1, 0)[idx] - np.roll(sent, 1, 0)[idx]
        side = np.cross(normals, tangent)
        side /= np.linalg.norm(side, axis=1, keepdims=True)
        size = rng.uniform(1.0, 4.0, (n_out, 1))
        half = np.arange(n_out) % 2 == 0
        sent[idx] += np.where(half[:, None], normals, side) * size
    R = Rotation.random(random_state=spec.seed).as_matrix()
    t = rng.uniform(-80, 80, 3)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    curve = (sent - t) @ R  # R^T (x - t): the model-to-curve inverse
    return FactoryLine(line, curve, T, sent, inlier, removed)
