"""Realistic registration cases with ground truth, built on the real labelled scans.

A case is a trim line drawn on a real scan (the gum/tooth boundary offset onto the gum, smoothed,
on the surface, closed), a dense upsampled surface sample of the scan (the paper's 150k-210k
points; the scans themselves have about 8k vertices), and the trim line moved into its own frame
by a random rigid transform, optionally damaged by noise, a missing stretch and outliers.
Everything is deterministic from ``CaseSpec.seed``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import dijkstra

from aligner_engine.errors import AlignerInputError
from aligner_engine.io import DentalLabels, Model, read_labels, read_model
from aligner_engine.se3 import apply_T, invert_T, make_T, random_rotation
from aligner_engine.surface import Surface


@dataclass(frozen=True)
class CaseSpec:
    """What to generate. ``None`` fields are drawn from the seed in the ranges given.

    n_curve_points : trim line points (None: 300..900).
    n_model_points : points of the dense upsampled model cloud (None: 150_000..210_000).
    gum_offset_mm : distance of the trim line from the teeth, over the gum (None: 0.5..2.0).
    noise_sigma_mm : isotropic Gaussian noise on every curve point (0.02-0.05 is realistic).
    missing_fraction : fraction of the loop removed as one contiguous stretch (up to 0.15).
    outlier_fraction : fraction of points made outliers: half moved 1-5 mm off the line, half
        placed at random inside the curve's bounding box grown by 5 mm; all at least 1 mm from
        the clean line.
    max_translation_mm : the random translation is uniform in a ball of this radius.
    scallop_depth_mm : V-shaped cusps of this depth towards the teeth between every two teeth
        (where the nearest tooth changes along the line), 2.4 mm wide, on the surface: the
        scalloped designs of aligner CAD (0: none; 1-2 mm is usual).
    uneven_fraction : share of the points dropped in runs of 1-8 (uneven export spacing; no
        step longer than 5.5 mm is made).
    border_gap_mm : a stretch of this length removed where the line is nearest the scan's
        border (the line open at the border, as a cut-off scan leaves it; 0: none).
    """

    seed: int = 0
    n_curve_points: int | None = None
    n_model_points: int | None = None
    gum_offset_mm: float | None = None
    noise_sigma_mm: float = 0.0
    missing_fraction: float = 0.0
    outlier_fraction: float = 0.0
    max_translation_mm: float = 100.0
    scallop_depth_mm: float = 0.0
    uneven_fraction: float = 0.0
    border_gap_mm: float = 0.0


@dataclass(frozen=True)
class TrimLineConfig:
    """How the trim line is traced on a labelled mesh.

    min_chain_length_mm : iso-line pieces shorter than this are islands (gum showing between
        teeth) and are dropped.
    smoothing_sigma_mm : Gaussian smoothing along the line, removing the 1 mm jaggedness of the
        downsampled labels while keeping the scallops between teeth.
    smoothing_rounds : smooth-then-project rounds (each projection puts the line back on the
        surface).
    pinch_radius_mm / max_pinch_cut_mm : where the line comes back within pinch_radius_mm of
        itself after less than max_pinch_cut_mm (a spur where a chain end overshoots a join, a
        narrow notch between teeth), that stretch is cut out, so the line never back-tracks.
    """

    min_chain_length_mm: float = 15.0
    pinch_radius_mm: float = 1.2
    max_pinch_cut_mm: float = 20.0
    smoothing_sigma_mm: float = 0.75
    smoothing_rounds: int = 3


@dataclass(frozen=True)
class DentalCase:
    """A generated case and its ground truth.

    mesh : the scan (machining frame) with outward vertex normals.
    model_cloud : dense upsampled surface sample, (n_model_points, 3) with normals.
    curve_on_model : (k, 3) float64 clean trim line in the model frame (before damage).
    curve : (n, 3) float64 damaged trim line in the CURVE frame (the registration input).
    T_model_curve_true : (4, 4) maps ``curve`` into the model frame.
    inlier_mask : (n,) bool, False for injected outliers.
    gum_offset_mm : the offset actually used.
    """

    name: str
    spec: CaseSpec
    mesh: Model
    model_cloud: Model
    curve_on_model: np.ndarray
    curve: np.ndarray
    T_model_curve_true: np.ndarray
    inlier_mask: np.ndarray
    gum_offset_mm: float = field(default=0.0)


# ---------------------------------------------------------------------------------------------
# mesh helpers


def _unique_edges(triangles: np.ndarray) -> np.ndarray:
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    e.sort(axis=1)
    return np.unique(e, axis=0)


def _border_vertices(triangles: np.ndarray, n_points: int) -> np.ndarray:
    """(n,) bool: vertices on an edge used by a single face (the open scan's border)."""
    e = np.sort(
        np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), 1
    )
    edges, counts = np.unique(e, axis=0, return_counts=True)
    border = np.zeros(n_points, bool)
    border[edges[counts == 1].ravel()] = True
    return border


def _edge_graph(points: np.ndarray, edges: np.ndarray) -> csr_matrix:
    w = np.linalg.norm(points[edges[:, 0]] - points[edges[:, 1]], axis=1)
    n = len(points)
    rows = np.r_[edges[:, 0], edges[:, 1]]
    cols = np.r_[edges[:, 1], edges[:, 0]]
    return coo_matrix((np.r_[w, w], (rows, cols)), shape=(n, n)).tocsr()


def _mesh_surface(mesh: Model) -> Surface:
    """The exact (point-to-triangle) surface of a mesh."""
    assert mesh.triangles is not None
    return Surface(mesh.points, None, mesh.triangles)


def _closed_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(np.vstack([points, points[:1]]), axis=0), axis=1).sum())


def _resample_closed(points: np.ndarray, n: int) -> np.ndarray:
    """n points evenly spaced by arc length along the closed polyline points : (k, 3)."""
    loop = np.vstack([points, points[:1]])
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(loop, axis=0), axis=1))]
    targets = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.column_stack([np.interp(targets, s, loop[:, k]) for k in range(3)])


# ---------------------------------------------------------------------------------------------
# the trim line


def _iso_chains(
    points: np.ndarray, triangles: np.ndarray, values: np.ndarray
) -> list[tuple[np.ndarray, bool]]:
    """Zero iso-line of a per-vertex field, as ordered chains of points.

    Returns [(points (k, 3), closed)]; open chains end on the mesh border.
    """
    n = len(points)
    s = values > 0
    fe = np.stack([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]], axis=1)
    fe = np.sort(fe, axis=2)  # (m, 3, 2) edges of each face
    crossing = s[fe[..., 0]] != s[fe[..., 1]]  # (m, 3)
    faces = np.flatnonzero(crossing.sum(axis=1) == 2)
    keys = fe[..., 0] * n + fe[..., 1]
    pairs = keys[faces][crossing[faces]].reshape(-1, 2)
    nodes, inv = np.unique(pairs, return_inverse=True)
    inv = inv.reshape(-1, 2)
    # crossing point on each edge node, by linear interpolation of the field
    a, b = nodes // n, nodes % n
    t = values[a] / (values[a] - values[b])
    node_xyz = points[a] + t[:, None] * (points[b] - points[a])
    adj: list[list[int]] = [[] for _ in range(len(nodes))]
    for u, v in inv:
        adj[u].append(v)
        adj[v].append(u)
    seen = np.zeros(len(nodes), bool)
    chains: list[tuple[np.ndarray, bool]] = []
    # open chains first (start at degree-1 nodes), then the loops
    starts = [i for i in range(len(nodes)) if len(adj[i]) == 1]
    starts += [i for i in range(len(nodes)) if len(adj[i]) != 1]
    for start in starts:
        if seen[start]:
            continue
        order = [start]
        seen[start] = True
        prev, cur = -1, start
        closed = False
        while True:
            nxt = [v for v in adj[cur] if v != prev]
            if not nxt:
                break
            if nxt[0] == start and len(order) > 2:
                closed = True
                break
            if seen[nxt[0]]:
                break
            prev, cur = cur, nxt[0]
            seen[cur] = True
            order.append(cur)
        chains.append((node_xyz[order], closed))
    return chains


def _chain_length(pts: np.ndarray, closed: bool) -> float:
    return (
        _closed_length(pts) if closed else float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    )


def _join_path(
    graph: csr_matrix, allowed: np.ndarray, points: np.ndarray, a: np.ndarray, b: np.ndarray
) -> np.ndarray:
    """Shortest path over allowed vertices between the vertices nearest to a and b : (3,).

    It hugs the offset region, so a join behind the last molar wraps round the tooth.
    """
    idx = np.flatnonzero(allowed)
    ia = idx[np.argmin(np.linalg.norm(points[idx] - a, axis=1))]
    ib = idx[np.argmin(np.linalg.norm(points[idx] - b, axis=1))]
    sub = graph[idx][:, idx]
    local = {v: k for k, v in enumerate(idx)}
    _, pred = dijkstra(sub, indices=local[ia], return_predecessors=True)
    path = [local[ib]]
    while path[-1] != local[ia]:
        p = pred[path[-1]]
        if p < 0:  # not connected over the allowed region: a straight join
            return np.empty((0, 3))
        path.append(p)
    return points[idx[np.array(path[::-1])]]


def trim_line_on_mesh(
    mesh: Model,
    labels: DentalLabels,
    offset_mm: float,
    spacing_mm: float,
    config: TrimLineConfig = TrimLineConfig(),
) -> np.ndarray:
    """A closed, ordered trim line on the mesh: the boundary of the teeth grown by offset_mm
    over the gum (geodesic distance on the mesh edge graph), joined round the last molars when
    the scan border cuts it, smoothed and projected back onto the surface.

    Returns (k, 3) float64, points spaced about spacing_mm apart, first point not repeated.
    """
    if mesh.triangles is None:
        raise AlignerInputError(mesh.name, "a trim line needs a mesh, not a point cloud")
    points, triangles = mesh.points, mesh.triangles
    if len(labels.face_labels) != len(triangles):
        raise AlignerInputError(
            mesh.name,
            f"labels have {len(labels.face_labels)} faces, the mesh has {len(triangles)}",
        )
    tooth_faces = labels.face_labels > 0
    if not tooth_faces.any():
        raise AlignerInputError(mesh.name, "the labels mark no tooth faces")
    # Distance of every vertex to the teeth surface (exact point-to-triangle): the iso-line at
    # offset_mm is the teeth boundary grown by offset_mm over the gum.
    teeth = Model(points, None, triangles[tooth_faces], mesh.name)
    dist = _mesh_surface(teeth).match(points).distances
    graph = _edge_graph(points, _unique_edges(triangles))
    field_values = dist - offset_mm
    field_values[field_values == 0] = 1e-9  # keep the iso-line off the vertices
    chains = [
        (pts, closed)
        for pts, closed in _iso_chains(points, triangles, field_values)
        if _chain_length(pts, closed) >= config.min_chain_length_mm
    ]
    if not chains:
        raise AlignerInputError(mesh.name, "no gum/tooth boundary found for a trim line")
    chains.sort(key=lambda c: -_chain_length(*c))
    longest, closed = chains[0]
    total_open = sum(_chain_length(p, c) for p, c in chains if not c)
    if closed and _chain_length(longest, True) >= total_open:
        loop = longest
    else:
        # joins may run over the offset region and along the scan border (where the scan
        # ends right behind a last molar)
        allowed = (field_values >= 0) | _border_vertices(triangles, len(points))
        loop = _join_open_chains([p for p, c in chains if not c], graph, allowed, points)
    loop = _cut_pinches(loop, config.pinch_radius_mm, config.max_pinch_cut_mm)
    surface = _mesh_surface(mesh)
    n = max(round(_closed_length(loop) / spacing_mm), 3)
    for _ in range(config.smoothing_rounds):
        dense = _resample_closed(loop, max(4 * n, 2000))
        step = _closed_length(dense) / len(dense)
        dense = gaussian_filter1d(dense, config.smoothing_sigma_mm / step, axis=0, mode="wrap")
        loop = surface.match(dense).closest
    n = max(round(_closed_length(loop) / spacing_mm), 3)
    return surface.match(_resample_closed(loop, n)).closest


def _cut_pinches(loop: np.ndarray, radius_mm: float, max_cut_mm: float) -> np.ndarray:
    """Remove the short stretches between two points of the closed loop : (k, 3) that are
    within radius_mm of each other but more than 2.5 radius_mm apart along the loop."""
    from scipy.spatial import cKDTree

    step = radius_mm / 4.0
    pts = _resample_closed(loop, max(int(np.ceil(_closed_length(loop) / step)), 8))
    n = len(pts)
    pairs = cKDTree(pts).query_pairs(radius_mm, output_type="ndarray")
    if len(pairs) == 0:
        return pts
    i, j = pairs[:, 0], pairs[:, 1]
    forward = j - i
    keep = np.ones(n, bool)
    for a, b, f in zip(i, j, forward, strict=True):
        cut = min(f, n - f) * step
        if not 2.5 * radius_mm < cut < max_cut_mm:
            continue
        if f <= n - f:
            keep[a + 1 : b] = False
        else:
            keep[b + 1 :] = False
            keep[:a] = False
    return pts[keep]


def _join_open_chains(
    chains: list[np.ndarray], graph: csr_matrix, allowed: np.ndarray, points: np.ndarray
) -> np.ndarray:
    """Chain the open pieces end to start (nearest next end first) into one closed loop."""
    remaining = list(chains[1:])
    loop = [chains[0]]
    while remaining:
        end = loop[-1][-1]
        best = min(
            ((k, flip) for k in range(len(remaining)) for flip in (False, True)),
            key=lambda kf: float(
                np.linalg.norm((remaining[kf[0]][-1] if kf[1] else remaining[kf[0]][0]) - end)
            ),
        )
        nxt = remaining.pop(best[0])
        nxt = nxt[::-1] if best[1] else nxt
        loop.append(_join_path(graph, allowed, points, end, nxt[0]))
        loop.append(nxt)
    loop.append(_join_path(graph, allowed, points, loop[-1][-1], loop[0][0]))
    pts = np.vstack([p for p in loop if len(p)])
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9]
    return pts[keep]


# ---------------------------------------------------------------------------------------------
# the case


def _dense_cloud(mesh: Model, count: int, rng: np.random.Generator, name: str) -> Model:
    """Area-weighted surface sample of the mesh with barycentric-interpolated normals."""
    import trimesh

    assert mesh.triangles is not None and mesh.normals is not None
    tm = trimesh.Trimesh(mesh.points, mesh.triangles, process=False, validate=False)
    pts, face_idx, bary = trimesh.sample.sample_surface(
        tm, count, return_barycentric=True, seed=rng
    )
    normals = np.einsum("ij,ijk->ik", bary, mesh.normals[mesh.triangles[face_idx]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return Model(points=np.asarray(pts, np.float64), normals=normals, triangles=None, name=name)


def _outliers(curve: np.ndarray, start: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Outliers for the clean closed curve (k, 3): the first half (rounded up) of start (m, 3)
    moved 1-5 mm in a random direction, the rest uniform in the curve's bounding box grown by
    5 mm; every one at least 1 mm from the curve (so none is accidentally an inlier)."""
    from scipy.spatial import cKDTree

    length = _closed_length(curve)
    tree = cKDTree(_resample_closed(curve, max(int(length / 0.05), len(curve))))  # the polyline
    lo, hi = curve.min(axis=0) - 5.0, curve.max(axis=0) + 5.0
    n_near = (len(start) + 1) // 2
    out = np.empty_like(start)
    todo = np.arange(len(start))
    while len(todo):
        near = todo[todo < n_near]
        dirs = rng.normal(size=(len(near), 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        out[near] = start[near] + dirs * rng.uniform(1.0, 5.0, (len(near), 1))
        far = todo[todo >= n_near]
        out[far] = rng.uniform(lo, hi, (len(far), 3))
        todo = todo[tree.query(out[todo])[0] < 1.0]
    return out


def trim_line_points(
    mesh: Model, labels: DentalLabels, offset_mm: float, n_points: int
) -> np.ndarray:
    """The trim line of a labelled scan as ``n_points`` (n, 3) float64 points on the mesh: the
    clean line of a case (``DentalCase.curve_on_model``)."""
    line = trim_line_on_mesh(mesh, labels, offset_mm, spacing_mm=1.0)
    return np.asarray(_mesh_surface(mesh).match(_resample_closed(line, n_points)).closest)


def _scallops(
    line: np.ndarray, mesh: Model, labels: DentalLabels, depth_mm: float, half_width_mm: float
) -> np.ndarray:
    """The closed line (k, 3) with a V cusp towards the teeth wherever the nearest tooth
    changes along it, put back on the mesh."""
    from scipy.spatial import cKDTree

    tooth_v = np.flatnonzero(labels.vertex_labels > 0)
    tree = cKDTree(mesh.points[tooth_v])
    near = tree.query(line)[1]
    tooth = labels.vertex_labels[tooth_v[near]]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))]
    total = _closed_length(line)
    towards = mesh.points[tooth_v[near]] - line
    towards /= np.maximum(np.linalg.norm(towards, axis=1, keepdims=True), 1e-9)
    out = line.copy()
    for i in np.flatnonzero(tooth != np.roll(tooth, 1)):
        d = np.abs(s - s[i])
        d = np.minimum(d, total - d)
        w = np.clip(1.0 - d / half_width_mm, 0.0, None)
        out += (depth_mm * w)[:, None] * towards[i]
    return _mesh_surface(mesh).match(out).closest


def _uneven(points: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """(n,) bool points kept after dropping runs of 1-8 points, no step over 5.5 mm."""
    keep = np.ones(len(points), bool)
    while (~keep).sum() < round(fraction * len(points)):
        i = int(rng.integers(1, len(points) - 9))
        keep[i : i + int(rng.integers(1, 9))] = False
    while True:
        kept = np.flatnonzero(keep)
        step = np.linalg.norm(points[kept[1:]] - points[kept[:-1]], axis=1)
        if len(step) == 0 or step.max() <= 5.5:
            return keep
        for g in np.flatnonzero(step > 5.5):
            keep[(kept[g] + kept[g + 1]) // 2] = True


def make_case(mesh: Model, labels: DentalLabels, spec: CaseSpec, name: str = "") -> DentalCase:
    """Build a case from a labelled scan. Independent random streams per aspect, so a noisy
    case and a clean case with the same seed share the trim line and the pose."""
    if not 0.0 <= spec.missing_fraction <= 0.5:
        raise AlignerInputError("CaseSpec.missing_fraction", "must be within 0..0.5")
    if not 0.0 <= spec.outlier_fraction <= 0.5:
        raise AlignerInputError("CaseSpec.outlier_fraction", "must be within 0..0.5")
    if spec.noise_sigma_mm < 0:
        raise AlignerInputError("CaseSpec.noise_sigma_mm", "must not be negative")
    if not 0.0 <= spec.scallop_depth_mm <= 3.0:
        raise AlignerInputError("CaseSpec.scallop_depth_mm", "must be within 0..3 mm")
    if not 0.0 <= spec.uneven_fraction <= 0.6:
        raise AlignerInputError("CaseSpec.uneven_fraction", "must be within 0..0.6")
    if spec.border_gap_mm < 0:
        raise AlignerInputError("CaseSpec.border_gap_mm", "must not be negative")
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(spec.seed).spawn(6)]
    r_sizes, r_pose, r_noise, r_missing, r_outliers, r_cloud = streams
    n_curve = spec.n_curve_points or int(r_sizes.integers(300, 901))
    n_model = spec.n_model_points or int(r_sizes.integers(150_000, 210_001))
    offset = (
        spec.gum_offset_mm if spec.gum_offset_mm is not None else float(r_sizes.uniform(0.5, 2.0))
    )

    if spec.scallop_depth_mm > 0:
        line = trim_line_on_mesh(mesh, labels, offset, spacing_mm=1.0)
        line = _scallops(
            _resample_closed(line, 4 * n_curve), mesh, labels, spec.scallop_depth_mm, 1.2
        )
        curve_on_model = _mesh_surface(mesh).match(_resample_closed(line, n_curve)).closest
    else:
        curve_on_model = trim_line_points(mesh, labels, offset, n_curve)

    damaged = curve_on_model.copy()
    n_missing = round(spec.missing_fraction * n_curve)
    if n_missing:  # one contiguous stretch removed; the rest stays in order
        start = int(r_missing.integers(n_curve))
        damaged = np.roll(damaged, -(start + n_missing), axis=0)[: n_curve - n_missing]
    if spec.border_gap_mm > 0:  # open where the line comes nearest the scan border
        assert mesh.triangles is not None
        border = mesh.points[_border_vertices(mesh.triangles, len(mesh.points))]
        from scipy.spatial import cKDTree

        centre = int(np.argmin(cKDTree(border).query(damaged)[0]))
        s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(damaged, axis=0), axis=1))]
        d = np.abs(s - s[centre])
        d = np.minimum(d, s[-1] - d)
        cut = d <= spec.border_gap_mm / 2
        if cut.all():
            raise AlignerInputError("CaseSpec.border_gap_mm", "removes the whole line")
        start = int(np.flatnonzero(~cut & np.roll(cut, 1))[0])  # first point after the gap
        damaged = np.roll(damaged, -start, axis=0)[~np.roll(cut, -start)]
    if spec.uneven_fraction > 0:
        damaged = damaged[_uneven(damaged, spec.uneven_fraction, r_missing)]
    if spec.noise_sigma_mm > 0:
        damaged = damaged + r_noise.normal(0.0, spec.noise_sigma_mm, damaged.shape)
    inlier = np.ones(len(damaged), bool)
    n_out = round(spec.outlier_fraction * len(damaged))
    if n_out:
        idx = r_outliers.choice(len(damaged), n_out, replace=False)
        inlier[idx] = False
        damaged[idx] = _outliers(curve_on_model, damaged[idx], r_outliers)

    direction = r_pose.normal(size=3)
    direction /= np.linalg.norm(direction)
    radius = spec.max_translation_mm * float(r_pose.uniform()) ** (1.0 / 3.0)  # uniform in ball
    T_model_curve = make_T(random_rotation(r_pose), direction * radius)
    curve = apply_T(invert_T(T_model_curve), damaged)

    case_name = name or f"{mesh.name}-seed{spec.seed}"
    cloud = _dense_cloud(mesh, n_model, r_cloud, f"{case_name} (upsampled {n_model} points)")
    return DentalCase(
        name=case_name,
        spec=spec,
        mesh=mesh,
        model_cloud=cloud,
        curve_on_model=curve_on_model,
        curve=curve,
        T_model_curve_true=T_model_curve,
        inlier_mask=inlier,
        gum_offset_mm=offset,
    )


def load_scan(path: str | Path) -> tuple[Model, DentalLabels]:
    """Read ``<scan>.ply`` and its ``<scan>_labels.json`` sidecar."""
    p = Path(path)
    mesh = read_model(p)
    if mesh.triangles is None:
        raise AlignerInputError(p.name, "a labelled scan must be a mesh")
    labels = read_labels(p.with_name(p.stem + "_labels.json"))
    if len(labels.face_labels) != len(mesh.triangles):
        raise AlignerInputError(
            p.name,
            f"the labels file has {len(labels.face_labels)} face labels, "
            f"the mesh {len(mesh.triangles)} faces",
        )
    return mesh, labels


def render_trim_lines(scans: list[tuple[str, Model, DentalLabels, np.ndarray]]) -> bytes:
    """A PNG (bytes) of trim lines on their scans, for looking at: per scan an occlusal and a
    front view (the line's principal axes), teeth blue, gum pink, line points whose nearest
    face is a tooth in red.

    scans : (title, mesh, labels, line (k, 3)) per scan.
    """
    import io as _bytes_io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = max(len(scans), 1)
    fig, axes = plt.subplots(rows, 2, figsize=(12, 4.2 * rows), squeeze=False)
    for (title, mesh, labels, line), (top, front) in zip(scans, axes, strict=True):
        centre = line.mean(axis=0)
        frame = np.linalg.svd(line - centre, full_matrices=False)[2]  # rows: principal axes
        if mesh.normals is not None and float(mesh.normals.mean(axis=0) @ frame[2]) < 0:
            frame[2] = -frame[2]  # the outward normals point occlusal on average: teeth up
        frame[1] = np.cross(frame[2], frame[0])
        pts = (mesh.points - centre) @ frame.T
        loop = (np.vstack([line, line[:1]]) - centre) @ frame.T
        faces = _mesh_surface(mesh).match(line).face_ids
        assert faces is not None
        off_gum = np.r_[labels.face_labels[faces] != 0, False]
        tooth = np.zeros(len(mesh.points), bool)
        if mesh.triangles is not None:
            tooth[mesh.triangles[labels.face_labels > 0].ravel()] = True
        for ax, (a, b), view in ((top, (0, 1), "occlusal"), (front, (0, 2), "front")):
            ax.scatter(pts[~tooth, a], pts[~tooth, b], s=0.2, c="pink")
            ax.scatter(pts[tooth, a], pts[tooth, b], s=0.2, c="lightblue")
            ax.plot(loop[:, a], loop[:, b], "k-", lw=0.8)
            ax.plot(loop[off_gum, a], loop[off_gum, b], "r.", ms=2)
            ax.set_aspect("equal")
            ax.set_title(f"{title}: {view}", fontsize=9)
    fig.tight_layout()
    buf = _bytes_io.BytesIO()
    fig.savefig(buf, format="png", dpi=70)
    plt.close(fig)
    return buf.getvalue()
