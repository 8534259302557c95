"""The case generator on the 8 real scans: a realistic trim line, the dense model, the damage."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

from aligner_engine.cases import (
    CaseSpec,
    DentalCase,
    load_scan,
    make_case,
    trim_line_on_mesh,
)
from aligner_engine.errors import AlignerInputError
from aligner_engine.io import DentalLabels, Model, write_bytes
from aligner_engine.se3 import apply_T, invert_T
from tests.engine.conftest import SCAN_NAMES

MakeCase = Callable[..., DentalCase]


def _scene(points: np.ndarray, triangles: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor.from_numpy(points.astype(np.float32)),
        o3d.core.Tensor.from_numpy(triangles.astype(np.uint32)),
    )
    return scene


def _closest(scene: o3d.t.geometry.RaycastingScene, q: np.ndarray) -> dict[str, np.ndarray]:
    ans = scene.compute_closest_points(o3d.core.Tensor.from_numpy(q.astype(np.float32)))
    return {k: v.numpy() for k, v in ans.items()}


def _segments_cross(p: np.ndarray) -> int:
    """Number of crossings between non-adjacent segments of the closed 2D polyline p : (n, 2)."""
    a, b = p, np.roll(p, -1, axis=0)
    n = len(p)

    def orient(p1: np.ndarray, p2: np.ndarray, p3: np.ndarray) -> np.ndarray:
        return np.sign(
            (p2[..., 0] - p1[..., 0]) * (p3[..., 1] - p1[..., 1])
            - (p2[..., 1] - p1[..., 1]) * (p3[..., 0] - p1[..., 0])
        )

    A, B = a[:, None], b[:, None]
    C, D = a[None, :], b[None, :]
    crosses = (orient(A, B, C) != orient(A, B, D)) & (orient(C, D, A) != orient(C, D, B))
    i, j = np.triu_indices(n, k=2)
    adjacent = j - i == n - 1  # first and last segment share a point
    return int(crosses[i, j][~adjacent].sum())


def _turn_angles_deg(loop: np.ndarray) -> np.ndarray:
    seg = np.diff(np.vstack([loop, loop[:1]]), axis=0)
    u = seg / np.linalg.norm(seg, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(u * np.roll(u, -1, axis=0), axis=1), -1.0, 1.0)))


def _border_vertices(triangles: np.ndarray, n: int) -> np.ndarray:
    e = np.sort(
        np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), 1
    )
    edges, counts = np.unique(e, axis=0, return_counts=True)
    border = np.zeros(n, bool)
    border[edges[counts == 1].ravel()] = True
    return border


@pytest.mark.parametrize("index", range(8), ids=SCAN_NAMES or [str(i) for i in range(8)])
def test_trim_line_is_a_realistic_closed_line_on_the_gum(
    index: int, dental_cases: list[DentalCase], dental_scans: dict[str, tuple[Model, DentalLabels]]
) -> None:
    case = dental_cases[index]
    mesh, labels = dental_scans[SCAN_NAMES[index]]
    assert mesh.triangles is not None
    line = case.curve_on_model
    assert 300 <= len(line) <= 900
    seg = np.linalg.norm(np.diff(np.vstack([line, line[:1]]), axis=0), axis=1)
    length = float(seg.sum())
    # closed: the closing segment is as long as the others (evenly resampled loop)
    assert seg[-1] < 1.5 * np.median(seg)
    assert seg.max() < 2.0 * np.median(seg)
    assert 250.0 < length < 500.0

    scene = _scene(mesh.points, mesh.triangles)
    near = _closest(scene, line)
    on_surface = np.linalg.norm(near["points"] - line, axis=1)
    assert on_surface.max() < 0.01

    # on the gum; the few tooth points are where the scan border cuts a last molar and the line
    # has to follow the border round it
    on_gum = labels.face_labels[near["primitive_ids"].astype(np.int64)] == 0
    assert on_gum.mean() > 0.88
    border_tree = cKDTree(mesh.points[_border_vertices(mesh.triangles, len(mesh.points))])
    off_gum_far_from_border = border_tree.query(line[~on_gum])[0] > 1.0
    assert off_gum_far_from_border.sum() <= 0.01 * len(line)

    # offset onto the gum: the distance to the teeth is near the requested offset
    teeth = _scene(mesh.points, mesh.triangles[labels.face_labels > 0])
    to_teeth = teeth.compute_distance(o3d.core.Tensor.from_numpy(line.astype(np.float32))).numpy()
    assert abs(np.median(to_teeth) - case.gum_offset_mm) < 0.25 + 0.15 * case.gum_offset_mm

    # seen along the occlusal (least-variance) axis it does not cross itself; it never turns back
    centred = line - line.mean(axis=0)
    axes = np.linalg.svd(centred, full_matrices=False)[2]
    assert _segments_cross(centred @ axes[:2].T) == 0
    assert _turn_angles_deg(line).max() < 100.0


@pytest.mark.parametrize("offset_mm", [0.5, 2.0])
def test_trim_line_offset_range_on_every_scan(
    offset_mm: float, dental_scans: dict[str, tuple[Model, DentalLabels]]
) -> None:
    """The two ends of the offset range both give a closed line on the gum on all 8 scans."""
    for name, (mesh, labels) in dental_scans.items():
        assert mesh.triangles is not None
        line = trim_line_on_mesh(mesh, labels, offset_mm, spacing_mm=0.7)
        near = _closest(_scene(mesh.points, mesh.triangles), line)
        on_gum = labels.face_labels[near["primitive_ids"].astype(np.int64)] == 0
        assert on_gum.mean() > 0.88, name
        length = np.linalg.norm(np.diff(np.vstack([line, line[:1]]), axis=0), axis=1).sum()
        assert 250.0 < length < 500.0, name
        assert _turn_angles_deg(line).max() < 120.0, name


def test_clean_case_truth_maps_curve_onto_the_trim_line(dental_cases: list[DentalCase]) -> None:
    for case in dental_cases:
        back = apply_T(case.T_model_curve_true, case.curve)
        assert np.abs(back - case.curve_on_model).max() < 1e-9
        assert case.inlier_mask.all()
        assert np.linalg.norm(case.T_model_curve_true[:3, 3]) <= case.spec.max_translation_mm
        R = case.T_model_curve_true[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0
    # the pose really moves the curve: it is not already on the model
    far = [np.linalg.norm(c.curve - c.curve_on_model, axis=1).mean() for c in dental_cases]
    assert min(far) > 1.0


def test_dense_model_is_an_upsampled_surface_sample(
    dental_cases: list[DentalCase], dental_scans: dict[str, tuple[Model, DentalLabels]]
) -> None:
    case = dental_cases[0]
    mesh = dental_scans[SCAN_NAMES[0]][0]
    assert mesh.triangles is not None and mesh.normals is not None
    cloud = case.model_cloud
    assert not cloud.is_mesh and "upsampled" in cloud.name
    assert 150_000 <= len(cloud.points) <= 210_000
    assert cloud.normals is not None
    assert np.allclose(np.linalg.norm(cloud.normals, axis=1), 1.0)
    near = _closest(_scene(mesh.points, mesh.triangles), cloud.points)
    assert np.linalg.norm(near["points"] - cloud.points, axis=1).max() < 1e-3
    # interpolated normals agree with the face they lie on
    face_n = near["primitive_normals"]
    assert np.mean(np.sum(face_n * cloud.normals, axis=1) > 0.5) > 0.98
    # area-weighted: the share of points per face tracks the face area
    faces = near["primitive_ids"].astype(np.int64)
    tri = mesh.points[mesh.triangles]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    counts = np.bincount(faces, minlength=len(area))
    big = area > np.percentile(area, 90)
    small = area < np.percentile(area, 10)
    expected_ratio = area[big].sum() / area[small].sum()
    assert 0.8 < counts[big].sum() / counts[small].sum() / expected_ratio < 1.25


def test_noise_is_gaussian_with_the_given_sigma(make_dental_case: MakeCase) -> None:
    clean = make_dental_case(SCAN_NAMES[1], seed=5)
    noisy = make_dental_case(SCAN_NAMES[1], seed=5, noise_sigma_mm=0.04)
    # same seed: same line and pose, only the noise differs
    assert np.array_equal(clean.curve_on_model, noisy.curve_on_model)
    assert np.array_equal(clean.T_model_curve_true, noisy.T_model_curve_true)
    residual = apply_T(noisy.T_model_curve_true, noisy.curve) - noisy.curve_on_model
    assert residual.std() == pytest.approx(0.04, rel=0.1)
    assert abs(residual.mean()) < 0.01


def test_missing_stretch_is_one_contiguous_ordered_piece(make_dental_case: MakeCase) -> None:
    case = make_dental_case(SCAN_NAMES[2], seed=3, missing_fraction=0.15)
    n = len(case.curve_on_model)
    back = apply_T(case.T_model_curve_true, case.curve)
    assert len(back) == n - round(0.15 * n)
    start = int(np.argmin(np.linalg.norm(case.curve_on_model - back[0], axis=1)))
    expected = case.curve_on_model[(start + np.arange(len(back))) % n]
    assert np.abs(back - expected).max() < 1e-9


def _dense(loop: np.ndarray, per_segment: int = 50) -> np.ndarray:
    """Points along the closed polyline (segments under 1 mm: every 0.02 mm or closer), so
    distances to them are distances to the segments."""
    t = np.linspace(0.0, 1.0, per_segment, endpoint=False)[None, :, None]
    a, b = loop[:, None, :], np.roll(loop, -1, axis=0)[:, None, :]
    return (a + (b - a) * t).reshape(-1, 3)


def test_outliers_are_marked_and_off_the_line(make_dental_case: MakeCase) -> None:
    case = make_dental_case(SCAN_NAMES[3], seed=4, outlier_fraction=0.02, noise_sigma_mm=0.03)
    back = apply_T(case.T_model_curve_true, case.curve)
    outliers = ~case.inlier_mask
    assert outliers.sum() == round(0.02 * len(case.curve))
    tree = cKDTree(case.curve_on_model)
    assert tree.query(back[case.inlier_mask])[0].max() < 0.3  # noise only


@pytest.mark.parametrize("index", range(8), ids=SCAN_NAMES or [str(i) for i in range(8)])
def test_outliers_are_at_least_1mm_off_the_line_and_near_the_arch(
    index: int, dental_scans: dict[str, tuple[Model, DentalLabels]]
) -> None:
    mesh, labels = dental_scans[SCAN_NAMES[index]]
    spec = CaseSpec(seed=100 + index, outlier_fraction=0.1, n_model_points=1000)
    case = make_case(mesh, labels, spec)
    back = apply_T(case.T_model_curve_true, case.curve)[~case.inlier_mask]
    off_line = cKDTree(_dense(case.curve_on_model)).query(back)[0]
    assert off_line.min() >= 1.0 - 0.02
    # half were moved 1-5 mm off a line point, the rest anywhere near the arch
    assert (off_line <= 5.0).sum() >= (len(back) + 1) // 2
    lo = case.curve_on_model.min(axis=0) - 5.0
    hi = case.curve_on_model.max(axis=0) + 5.0
    assert ((back >= lo - 5.0) & (back <= hi + 5.0)).all()


def test_all_damage_together(make_dental_case: MakeCase) -> None:
    case = make_dental_case(
        SCAN_NAMES[4], seed=9, noise_sigma_mm=0.05, missing_fraction=0.1, outlier_fraction=0.02
    )
    n = len(case.curve_on_model)
    assert len(case.curve) == len(case.inlier_mask) == n - round(0.1 * n)
    assert (~case.inlier_mask).sum() == round(0.02 * len(case.curve))


def test_make_case_is_deterministic_from_the_seed(
    dental_scans: dict[str, tuple[Model, DentalLabels]],
) -> None:
    mesh, labels = dental_scans[SCAN_NAMES[5]]
    spec = CaseSpec(seed=11, noise_sigma_mm=0.02, outlier_fraction=0.02, n_model_points=150_000)
    a, b = make_case(mesh, labels, spec), make_case(mesh, labels, spec)
    for field in ("curve", "curve_on_model", "T_model_curve_true", "inlier_mask"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert np.array_equal(a.model_cloud.points, b.model_cloud.points)
    other = make_case(mesh, labels, CaseSpec(seed=12, n_model_points=150_000))
    assert not np.allclose(other.T_model_curve_true, a.T_model_curve_true)


def test_spec_sizes_are_honoured_and_drawn_in_range(
    dental_scans: dict[str, tuple[Model, DentalLabels]],
) -> None:
    mesh, labels = dental_scans[SCAN_NAMES[6]]
    case = make_case(mesh, labels, CaseSpec(seed=2, n_curve_points=307, n_model_points=152_888))
    assert len(case.curve) == 307 and len(case.model_cloud.points) == 152_888
    drawn = make_case(mesh, labels, CaseSpec(seed=2))
    assert 300 <= len(drawn.curve) <= 900
    assert 150_000 <= len(drawn.model_cloud.points) <= 210_000
    assert 0.5 <= drawn.gum_offset_mm <= 2.0


@pytest.mark.parametrize(
    ("field", "value"),
    [("missing_fraction", 0.9), ("outlier_fraction", -0.1), ("noise_sigma_mm", -1.0)],
)
def test_bad_spec_is_refused(
    field: str, value: float, dental_scans: dict[str, tuple[Model, DentalLabels]]
) -> None:
    mesh, labels = dental_scans[SCAN_NAMES[0]]
    with pytest.raises(AlignerInputError, match=f"CaseSpec.{field}"):
        make_case(mesh, labels, CaseSpec(**{field: value}))


def test_load_scan_refuses_labels_that_do_not_match(tmp_path: Path, dental_dir: Path) -> None:
    src = dental_dir / f"{SCAN_NAMES[0]}.ply"
    labels = json.loads((dental_dir / f"{SCAN_NAMES[0]}_labels.json").read_text())
    write_bytes(tmp_path / "scan.ply", src.read_bytes())
    labels["face_labels"] = labels["face_labels"][:-1]
    (tmp_path / "scan_labels.json").write_text(json.dumps(labels))
    with pytest.raises(AlignerInputError, match="15999 face labels"):
        load_scan(tmp_path / "scan.ply")
    (tmp_path / "scan_labels.json").unlink()
    with pytest.raises(AlignerInputError, match="labels file not found"):
        load_scan(tmp_path / "scan.ply")


def test_the_curve_frame_is_the_inverse_pose(dental_cases: list[DentalCase]) -> None:
    case = dental_cases[7]
    T_curve_model = invert_T(case.T_model_curve_true)
    assert np.allclose(apply_T(T_curve_model, case.curve_on_model), case.curve)


def test_realism_knobs_scallops_uneven_spacing_and_a_border_gap(make_dental_case: MakeCase) -> None:
    from aligner_engine.cell import CellProfile
    from aligner_engine.pipeline import design_verdict
    from aligner_engine.toolpath import plan_toolpath

    plain = make_dental_case(SCAN_NAMES[2], seed=8, n_model_points=1000, n_curve_points=800)
    scalloped = make_dental_case(
        SCAN_NAMES[2], seed=8, n_model_points=1000, n_curve_points=800, scallop_depth_mm=1.5
    )

    def turns(line: np.ndarray) -> np.ndarray:
        a, b = line - np.roll(line, 2, axis=0), np.roll(line, -2, axis=0) - line
        cos = np.einsum("ij,ij->i", a, b) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
        return np.degrees(np.arccos(np.clip(cos, -1, 1)))

    # cusps between the teeth: many sharp turns the plain line does not have, 1.5 mm deep
    assert (
        (turns(scalloped.curve_on_model) > 60).sum() >= 8 > (turns(plain.curve_on_model) > 60).sum()
    )
    depth = cKDTree(plain.curve_on_model).query(scalloped.curve_on_model)[0]
    assert 1.0 < depth.max() < 1.8
    # the path keeps them: within the tolerance of the scalloped design, corners pinned
    path = plan_toolpath(scalloped.mesh, scalloped.curve_on_model, CellProfile())
    assert path.summary["n_corners_kept"] >= 8
    assert path.summary["n_stray_dropped"] == 0

    uneven = make_dental_case(SCAN_NAMES[2], seed=8, n_model_points=1000, uneven_fraction=0.3)
    on_model = apply_T(uneven.T_model_curve_true, uneven.curve)
    step = np.linalg.norm(np.diff(on_model, axis=0), axis=1)
    assert 2.0 < step.max() <= 5.5 and len(on_model) < 0.75 * len(uneven.curve_on_model)

    gap = make_dental_case(SCAN_NAMES[2], seed=8, n_model_points=1000, border_gap_mm=15.0)
    on_model = apply_T(gap.T_model_curve_true, gap.curve)
    path = plan_toolpath(gap.mesh, on_model, CellProfile())
    assert design_verdict(path.summary)[1] == ("bridged_gap",)
    with pytest.raises(AlignerInputError, match=r"CaseSpec\.scallop_depth_mm"):
        make_dental_case(SCAN_NAMES[2], seed=8, scallop_depth_mm=5.0)
