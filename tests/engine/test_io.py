"""Reading models and curves in every supported format, and refusing every kind of bad input
with one line naming the file and the problem."""

from __future__ import annotations

import hashlib
import json
import struct
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh

from aligner_engine.errors import AlignerInputError, InputTooLargeError
from aligner_engine.io import (
    InputLimits,
    Model,
    PointCounter,
    read_curve,
    read_labels,
    read_model,
    sha256_file,
    write_bytes,
    write_curve_csv,
    write_curve_json,
    write_json,
    write_mesh_ply,
    write_point_cloud_ply,
)
from tests.conftest import scan_paths

# ---------------------------------------------------------------------------------------------
# small generated inputs


def sphere(radius: float = 20.0) -> trimesh.Trimesh:
    """A closed mesh with 2562 vertices, outward winding."""
    return trimesh.creation.icosphere(subdivisions=4, radius=radius)


def arch_curve(n: int = 200, scale: float = 1.0) -> np.ndarray:
    """A closed, planar-ish loop 60 x 40 mm with some height: a well-posed curve."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return scale * np.c_[30 * np.cos(t), 20 * np.sin(t), 2 * np.sin(3 * t)]


def write_text(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def csv_text(points: np.ndarray, sep: str = ",", header: str | None = "x,y,z") -> str:
    lines = [header] if header else []
    lines += [sep.join(f"{v:.6f}" for v in p) for p in points]
    return "\n".join(lines) + "\n"


def one_line_error(excinfo: pytest.ExceptionInfo[AlignerInputError], name: str) -> str:
    message = str(excinfo.value)
    assert "\n" not in message
    assert excinfo.value.source == name
    assert message.startswith(f"{name}: ")
    return message


# ---------------------------------------------------------------------------------------------
# models: every format


def test_real_scan_reads_with_outward_normals() -> None:
    paths = scan_paths()
    if not paths:
        pytest.skip("no scans in ../shared")
    model = read_model(paths[0])
    assert model.is_mesh and model.name == paths[0].name
    assert model.points.shape == (8186, 3) and model.points.dtype == np.float64
    assert model.triangles is not None and model.triangles.shape == (16000, 3)
    assert model.normals is not None
    assert np.allclose(np.linalg.norm(model.normals, axis=1), 1.0, atol=1e-6)
    # the scan's teeth point towards +y (SOURCES.md): outward normals point up on average
    assert model.normals[:, 1].mean() > 0.3
    # and the winding agrees with the normals
    tri = model.points[model.triangles]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    mean_vertex_n = model.normals[model.triangles].mean(axis=1)
    assert np.mean(np.sum(face_n * mean_vertex_n, axis=1) > 0) > 0.99


@pytest.mark.parametrize("file_type", ["stl", "stl_ascii", "ply", "ply_ascii", "obj"])
def test_mesh_formats_read_to_the_same_mesh(tmp_path: Path, file_type: str) -> None:
    mesh = sphere()
    ext = file_type.split("_")[0]
    path = tmp_path / f"model.{ext}"
    if file_type == "stl_ascii":
        path.write_text(trimesh.exchange.stl.export_stl_ascii(mesh))
    elif file_type == "ply_ascii":
        path.write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="ascii"))
    else:
        data = mesh.export(file_type=ext)
        path.write_bytes(data.encode() if isinstance(data, str) else data)
    model = read_model(path)
    assert model.is_mesh and model.triangles is not None
    assert len(model.points) == len(mesh.vertices)  # STL corners merged back into vertices
    assert len(model.triangles) == len(mesh.faces)
    assert np.allclose(np.sort(model.points, axis=0), np.sort(mesh.vertices, axis=0), atol=1e-5)
    assert model.normals is not None
    # a sphere centred on the origin: outward normals point away from it
    radial = model.points / np.linalg.norm(model.points, axis=1, keepdims=True)
    assert np.sum(model.normals * radial, axis=1).min() > 0.95


def test_closed_mesh_with_inverted_winding_is_turned_outward(tmp_path: Path) -> None:
    mesh = sphere()
    path = tmp_path / "inside_out.stl"
    path.write_bytes(trimesh.Trimesh(mesh.vertices, mesh.faces[:, ::-1]).export(file_type="stl"))
    model = read_model(path)
    assert model.normals is not None
    radial = model.points / np.linalg.norm(model.points, axis=1, keepdims=True)
    assert np.sum(model.normals * radial, axis=1).min() > 0.95


def test_file_normals_decide_the_winding(tmp_path: Path) -> None:
    """An open scan whose faces are wound against its (scanner) normals: the winding is
    flipped to agree, the normals are kept."""
    mesh = sphere()
    keep = mesh.vertices[mesh.faces].mean(axis=1)[:, 2] > 0  # open: the upper half
    faces = mesh.faces[keep]
    used = np.unique(faces)
    remap = np.full(len(mesh.vertices), -1)
    remap[used] = np.arange(len(used))
    pts = mesh.vertices[used]
    normals = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    path = tmp_path / "open.ply"
    write_mesh_ply(path, pts, remap[faces][:, ::-1], vertex_normals=normals)
    model = read_model(path)
    assert model.triangles is not None and model.normals is not None
    assert np.allclose(model.normals, normals)
    tri = model.points[model.triangles]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(np.sum(face_n * tri.mean(axis=1), axis=1) > 0)


def test_big_endian_ply_and_degenerate_stl_triangles(tmp_path: Path) -> None:
    mesh = sphere()
    header = (
        "ply\nformat binary_big_endian 1.0\n"
        f"element vertex {len(mesh.vertices)}\nproperty float x\nproperty float y\n"
        "property float z\n"
        f"element face {len(mesh.faces)}\nproperty list uchar uint vertex_indices\n"
        "property uchar label\nend_header\n"
    )
    face = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("v", ">u4", (3,)), ("label", "u1")])
    face["n"], face["v"], face["label"] = 3, mesh.faces, 7
    body = mesh.vertices.astype(">f4").tobytes() + face.tobytes()
    (tmp_path / "be.ply").write_bytes(header.encode() + body)
    model = read_model(tmp_path / "be.ply")
    assert np.allclose(model.points, mesh.vertices, atol=1e-5)
    assert np.array_equal(model.triangles, mesh.faces)  # type: ignore[arg-type]
    # an STL with a triangle collapsed to a line: dropped, the rest kept
    faces = np.vstack([mesh.faces, [[0, 0, 1]]])
    data = trimesh.Trimesh(mesh.vertices, faces, process=False).export(file_type="stl")
    (tmp_path / "degenerate.stl").write_bytes(data)
    assert len(read_model(tmp_path / "degenerate.stl").triangles) == len(mesh.faces)  # type: ignore[arg-type]


def test_polygon_ply_is_refused(tmp_path: Path) -> None:
    box = trimesh.creation.box(extents=(30.0, 30.0, 30.0)).subdivide().subdivide().subdivide()
    verts = box.vertices
    quads = "".join(f"4 {a} {b} {c} {c}\n" for a, b, c in box.faces)  # 4 corners per face
    text = (
        f"ply\nformat ascii 1.0\nelement vertex {len(verts)}\nproperty float x\n"
        "property float y\nproperty float z\n"
        f"element face {len(box.faces)}\nproperty list uchar int vertex_indices\nend_header\n"
        + "".join(f"{x} {y} {z}\n" for x, y, z in verts)
        + quads
    )
    write_text(tmp_path / "quads.ply", text)
    with pytest.raises(AlignerInputError) as e:
        read_model(tmp_path / "quads.ply")
    assert "only triangles are supported" in one_line_error(e, "quads.ply")


def test_unreferenced_vertices_are_dropped(tmp_path: Path) -> None:
    mesh = sphere()
    extra = np.array([[100.0, 0, 0], [0, 100.0, 0]])
    path = tmp_path / "extra.ply"
    write_mesh_ply(path, np.vstack([extra, mesh.vertices]), mesh.faces + 2)
    model = read_model(path)
    assert len(model.points) == len(mesh.vertices)
    assert np.allclose(model.points, mesh.vertices)
    assert np.array_equal(model.triangles, mesh.faces)  # type: ignore[arg-type]


@pytest.mark.parametrize("fmt", ["ply", "pcd", "xyz3", "xyz6", "obj"])
def test_point_cloud_formats(tmp_path: Path, fmt: str) -> None:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(3000, 3))
    pts = 20.0 * pts / np.linalg.norm(pts, axis=1, keepdims=True)
    normals = pts / 20.0
    if fmt == "ply":
        path = tmp_path / "cloud.ply"
        write_point_cloud_ply(path, pts, normals)
    elif fmt == "pcd":
        path = tmp_path / "cloud.pcd"
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        cloud.normals = o3d.utility.Vector3dVector(normals)
        o3d.io.write_point_cloud(str(path), cloud, write_ascii=True)
    elif fmt == "xyz3":
        path = write_text(tmp_path / "cloud.xyz", csv_text(pts, sep=" ", header=None))
    elif fmt == "xyz6":
        path = write_text(
            tmp_path / "cloud.xyz", csv_text(np.c_[pts, normals], sep="\t", header=None)
        )
    else:
        path = write_text(tmp_path / "cloud.obj", "".join(f"v {x} {y} {z}\n" for x, y, z in pts))
    model = read_model(path)
    assert not model.is_mesh and model.triangles is None
    assert np.allclose(model.points, pts, atol=1e-5)
    assert model.normals is not None
    assert np.allclose(np.linalg.norm(model.normals, axis=1), 1.0)
    # given normals are kept; estimated ones (xyz3, obj) are oriented outward on this sphere
    assert np.sum(model.normals * normals, axis=1).min() > 0.9


# ---------------------------------------------------------------------------------------------
# curves: every format


@pytest.mark.parametrize(
    ("name", "make"),
    [
        ("curve.csv", lambda p: csv_text(p)),
        ("curve.csv", lambda p: csv_text(p, header=None)),
        ("curve.csv", lambda p: csv_text(p, sep=", ")),
        ("curve.csv", lambda p: csv_text(p, sep=";")),
        ("curve.txt", lambda p: csv_text(p, sep=" ", header="X Y Z")),
        ("curve.txt", lambda p: csv_text(p, sep="\t", header=None)),
        ("curve.xyz", lambda p: "# exported\n" + csv_text(p, sep="  ", header=None)),
        ("curve.json", lambda p: json.dumps({"points": p.tolist()})),
        ("curve.csv", lambda p: "\ufeff" + csv_text(p).replace("\n", "\r\n")),
    ],
    ids=[
        "csv-header",
        "csv",
        "csv-comma-space",
        "csv-semicolon",
        "txt-space-header",
        "txt-tab",
        "xyz-comment",
        "json",
        "csv-bom-crlf",
    ],
)
def test_curve_text_formats(tmp_path: Path, name: str, make) -> None:  # type: ignore[no-untyped-def]
    pts = arch_curve()
    path = write_text(tmp_path / name, make(pts))
    curve = read_curve(path)
    assert curve.shape == (200, 3) and curve.dtype == np.float64
    assert np.allclose(curve, pts, atol=1e-6)


def test_curve_ply_and_repeated_closing_point(tmp_path: Path) -> None:
    pts = arch_curve()
    write_point_cloud_ply(tmp_path / "curve.ply", pts)
    assert np.allclose(read_curve(tmp_path / "curve.ply"), pts)
    # an explicitly closed polyline (last point = first) loses the duplicate
    closed = np.vstack([pts, pts[:1]])
    write_curve_csv(tmp_path / "closed.csv", closed)
    assert len(read_curve(tmp_path / "closed.csv")) == 200


# ---------------------------------------------------------------------------------------------
# bad input: each case for models and for curves


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(AlignerInputError) as e:
        read_model(tmp_path / "nope.stl")
    assert "not found" in one_line_error(e, "nope.stl")
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "nope.csv")
    assert "not found" in one_line_error(e, "nope.csv")


def test_unreadable_paths(tmp_path: Path) -> None:
    (tmp_path / "dir.ply").mkdir()
    with pytest.raises(AlignerInputError) as e:
        read_model(tmp_path / "dir.ply")
    assert "not a regular file" in one_line_error(e, "dir.ply")
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe\x00garbage\x81")
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "bin.csv")
    assert "not a text file" in one_line_error(e, "bin.csv")
    (tmp_path / "junk.ply").write_bytes(b"\x00" * 2000)
    with pytest.raises(AlignerInputError) as e:
        read_model(tmp_path / "junk.ply")
    assert "not a PLY file" in one_line_error(e, "junk.ply")


def test_unknown_extension(tmp_path: Path) -> None:
    write_text(tmp_path / "model.step", "solid")
    with pytest.raises(AlignerInputError) as e:
        read_model(tmp_path / "model.step")
    assert "unknown model file extension '.step'" in one_line_error(e, "model.step")
    write_text(tmp_path / "curve.stl", "x")
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "curve.stl")
    assert "unknown curve file extension '.stl'" in one_line_error(e, "curve.stl")


@pytest.mark.parametrize("name", ["model.stl", "model.ply", "model.xyz", "model.pcd", "model.obj"])
def test_empty_model_file(tmp_path: Path, name: str) -> None:
    write_text(tmp_path / name, "")
    with pytest.raises(AlignerInputError) as e:
        read_model(tmp_path / name)
    assert "empty model file" in one_line_error(e, name)


@pytest.mark.parametrize("name", ["curve.csv", "curve.json", "curve.ply"])
def test_empty_curve_file(tmp_path: Path, name: str) -> None:
    write_text(tmp_path / name, "")
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / name)
    assert "empty curve file" in one_line_error(e, name)
    # a header and no points is empty too
    write_text(tmp_path / "header.csv", "x,y,z\n")
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "header.csv")
    assert "no curve points" in one_line_error(e, "header.csv")


def test_truncated_binary_stl(tmp_path: Path) -> None:
    data = sphere().export(file_type="stl")
    for cut, what in [(len(data) - 7, "truncated or corrupt binary STL"), (60, "truncated")]:
        (tmp_path / "cut.stl").write_bytes(data[:cut])
        with pytest.raises(AlignerInputError) as e:
            read_model(tmp_path / "cut.stl")
        assert what in one_line_error(e, "cut.stl")


def test_truncated_ascii_stl_and_ply(tmp_path: Path) -> None:
    mesh = sphere()
    text = trimesh.exchange.stl.export_stl_ascii(mesh)
    write_text(tmp_path / "cut.stl", text[: len(text) // 2])
    with pytest.raises(AlignerInputError) as e:
        read_model(tmp_path / "cut.stl")
    assert "truncated ASCII STL" in one_line_error(e, "cut.stl")
    data = trimesh.exchange.ply.export_ply(mesh, encoding="ascii")
    for cut in (3 * len(data) // 4, len(data) // 4):
        (tmp_path / "cut.ply").write_bytes(data[:cut])
        with pytest.raises(AlignerInputError) as e:
            read_model(tmp_path / "cut.ply")
        assert "truncated or corrupt" in one_line_error(e, "cut.ply")


def test_truncated_binary_ply_model_and_curve(tmp_path: Path) -> None:
    mesh = sphere()
    write_mesh_ply(tmp_path / "full.ply", mesh.vertices, mesh.faces)
    data = (tmp_path / "full.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[: len(data) - 100])
    with pytest.raises(AlignerInputError) as e:
        read_model(tmp_path / "cut.ply")
    assert "truncated or corrupt binary PLY" in one_line_error(e, "cut.ply")
    write_point_cloud_ply(tmp_path / "curve.ply", arch_curve())
    data = (tmp_path / "curve.ply").read_bytes()
    (tmp_path / "cutcurve.ply").write_bytes(data[: len(data) - 30])
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "cutcurve.ply")
    assert "truncated or corrupt binary PLY" in one_line_error(e, "cutcurve.ply")


def test_truncated_pcd(tmp_path: Path) -> None:
    pts = np.random.default_rng(1).uniform(-20, 20, (2000, 3))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o3d.io.write_point_cloud(str(tmp_path / "full.pcd"), cloud, write_ascii=True)
    lines = (tmp_path / "full.pcd").read_text().splitlines()
    write_text(tmp_path / "cut.pcd", "\n".join(lines[:-500]) + "\n")
    with pytest.raises(AlignerInputError) as e:
        read_model(tmp_path / "cut.pcd")
    assert "declares 2000 points" in one_line_error(e, "cut.pcd")


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_nan_or_inf(tmp_path: Path, bad: str) -> None:
    pts = arch_curve()
    text = csv_text(pts).splitlines()
    text[5] = f"1.0,{bad},2.0"
    write_text(tmp_path / "curve.csv", "\n".join(text))
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "curve.csv")
    assert "NaN or infinite coordinates (first: point 5)" in one_line_error(e, "curve.csv")
    cloud = np.random.default_rng(0).uniform(-20, 20, (1500, 3))
    cloud[7, 2] = float(bad)
    write_point_cloud_ply(tmp_path / "model.ply", cloud)
    with pytest.raises(AlignerInputError) as e:
        read_model(tmp_path / "model.ply")
    assert "NaN or infinite" in one_line_error(e, "model.ply")


def test_too_few_points(tmp_path: Path) -> None:
    write_text(tmp_path / "curve.csv", csv_text(arch_curve(19)))
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "curve.csv")
    assert "only 19 points; a curve needs at least 20" in one_line_error(e, "curve.csv")
    assert len(read_curve(write_text(tmp_path / "ok.csv", csv_text(arch_curve(20))))) == 20
    cloud = np.random.default_rng(0).uniform(-20, 20, (999, 3))
    write_point_cloud_ply(tmp_path / "model.ply", cloud)
    with pytest.raises(AlignerInputError) as e:
        read_model(tmp_path / "model.ply")
    assert "only 999 points; a model needs at least 1000" in one_line_error(e, "model.ply")


def test_all_points_identical(tmp_path: Path) -> None:
    write_text(tmp_path / "curve.csv", csv_text(np.tile([1.0, 2.0, 3.0], (50, 1))))
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "curve.csv")
    assert "all 50 points are identical" in one_line_error(e, "curve.csv")
    write_text(tmp_path / "model.xyz", csv_text(np.tile([1.0, 2.0, 3.0], (1200, 1)), " ", None))
    with pytest.raises(AlignerInputError) as e:
        read_model(tmp_path / "model.xyz")
    assert "all 1200 points are identical" in one_line_error(e, "model.xyz")


def test_degenerate_curves_say_which_way(tmp_path: Path) -> None:
    t = np.linspace(0, 1, 100)
    line = np.c_[60 * t, 30 * t, 5 * t]
    write_text(tmp_path / "line.csv", csv_text(line))
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "line.csv")
    assert "degenerate curve: the points are collinear" in one_line_error(e, "line.csv")

    a = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    circle = np.c_[30 * np.cos(a), 30 * np.sin(a), 0.5 * np.sin(2 * a)]
    write_text(tmp_path / "circle.csv", csv_text(circle))
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "circle.csv")
    assert (
        "the two largest principal axes have nearly equal variance (ratio 1.00), "
        "the in-plane orientation is undefined"
    ) in one_line_error(e, "circle.csv")

    # a long thin coil: the two smallest axes are equal, the occlusal direction is undefined
    coil = np.c_[np.linspace(0, 80, 300), 3 * np.cos(20 * a), 3 * np.sin(20 * a)]
    write_text(tmp_path / "coil.csv", csv_text(coil))
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "coil.csv")
    assert "the two smallest principal axes have nearly equal variance" in one_line_error(
        e, "coil.csv"
    )


def test_units_that_look_wrong(tmp_path: Path) -> None:
    write_text(tmp_path / "metres.csv", csv_text(arch_curve(scale=0.001), header=None))
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "metres.csv")
    assert "units look wrong: extent 0.06 mm; expected millimetres" in one_line_error(
        e, "metres.csv"
    )
    write_text(tmp_path / "microns.csv", csv_text(arch_curve(scale=1000.0)))
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "microns.csv")
    assert "units look wrong: extent 6e+04 mm" in one_line_error(e, "microns.csv")
    big = sphere(radius=200.0)
    (tmp_path / "big.stl").write_bytes(big.export(file_type="stl"))
    with pytest.raises(AlignerInputError) as e:
        read_model(tmp_path / "big.stl")
    assert "units look wrong: extent 400 mm" in one_line_error(e, "big.stl")
    small = sphere(radius=0.02)
    (tmp_path / "small.stl").write_bytes(small.export(file_type="stl"))
    with pytest.raises(AlignerInputError) as e:
        read_model(tmp_path / "small.stl")
    assert "units look wrong: extent 0.04 mm" in one_line_error(e, "small.stl")


def test_size_limit_is_checked_before_reading(tmp_path: Path) -> None:
    limits = InputLimits(max_file_bytes=10_000)
    # garbage that would fail to parse: the size error must come first
    (tmp_path / "huge.stl").write_bytes(b"\x01" * 20_000)
    with pytest.raises(AlignerInputError) as e:
        read_model(tmp_path / "huge.stl", limits)
    assert "over the limit of 0.0 MB" in one_line_error(e, "huge.stl")
    write_text(tmp_path / "curve.csv", csv_text(arch_curve(900)))
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "curve.csv", limits)
    assert "over the limit" in one_line_error(e, "curve.csv")
    assert len(read_curve(tmp_path / "curve.csv")) == 900


def test_point_limits_name_the_count_and_the_limit(tmp_path: Path) -> None:
    path = write_text(tmp_path / "curve.csv", csv_text(arch_curve(900)))
    with pytest.raises(InputTooLargeError) as e:
        read_curve(path, InputLimits(max_curve_points=899))
    assert (e.value.kind, e.value.count, e.value.limit) == ("curve", 900, 899)
    assert "900 curve points, over the limit of 899" in one_line_error(e, "curve.csv")
    assert len(read_curve(path, InputLimits(max_curve_points=900))) == 900
    scan = scan_paths()[0]
    n = len(read_model(scan).points)
    with pytest.raises(InputTooLargeError) as e:
        read_model(scan, InputLimits(max_model_points=n - 1))
    assert f"{n} model points, over the limit of {n - 1}" in one_line_error(e, scan.name)


def test_the_default_limits_are_far_above_real_inputs() -> None:
    limits = InputLimits()
    largest_scan = max(len(read_model(p).points) for p in scan_paths())
    assert limits.max_model_points >= 5 * 300_000 > 5 * largest_scan  # full-resolution scans
    assert limits.max_curve_points >= 50 * 900  # the case generator's longest trim line


def _pieces(data: bytes, size: int) -> list[bytes]:
    return [data[i : i + size] for i in range(0, len(data), size)]


@pytest.mark.parametrize("piece", [1, 7, 4096, 1 << 30])
def test_the_streamed_count_is_the_readers_count(tmp_path: Path, piece: int) -> None:
    """Real scans' points in each counted format, fed in pieces of any size: the counter finds
    what the reader reads (the .pts count line counts once more)."""
    scan = scan_paths()[1]
    points = read_model(scan).points[:3000]
    rows = [f"{x:.4f} {y:.4f} {z:.4f}" for x, y, z in points]
    files = {
        "scan.ply": (scan.read_bytes(), len(read_model(scan).points)),
        "c.csv": (("x,y,z\r\n" + "\r\n".join(r.replace(" ", ",") for r in rows)).encode(), 3000),
        "c.xyz": (("# exported\n" + "\n".join(rows) + "\n").encode(), 3000),
        "c.pts": (("3000\n" + "\n".join(rows)).encode(), 3001),
        "c.obj": (("# polyline\n" + "".join(f"v {r}\nvn 0 0 1\n" for r in rows)).encode(), 3000),
        "c.pcd": (b"VERSION .7\nFIELDS x y z\nPOINTS 3000\nDATA ascii\n" + b"0 0 0\n", 3000),
    }
    for name, (data, expected) in files.items():
        counter = PointCounter(name)
        for chunk in _pieces(data, piece):
            counter.feed(memoryview(chunk))
        assert counter.count == expected, name
    for name in ("c.json", "m.stl", "m.3mf", "broken.ply"):
        counter = PointCounter(name)
        counter.feed(b"not a header")
        assert counter.count is None, name


def test_thresholds_are_limits_fields(tmp_path: Path) -> None:
    path = write_text(tmp_path / "curve.csv", csv_text(arch_curve(30)))
    with pytest.raises(AlignerInputError, match="needs at least 50"):
        read_curve(path, InputLimits(min_curve_points=50))
    with pytest.raises(AlignerInputError, match="units look wrong"):
        read_curve(path, InputLimits(max_extent_mm=50.0))
    with pytest.raises(AlignerInputError, match="nearly equal variance"):
        read_curve(path, InputLimits(max_axis_variance_ratio=0.3))


def test_malformed_text_and_json(tmp_path: Path) -> None:
    rows = csv_text(arch_curve()).splitlines()
    rows[10] = "1.0,abc,2.0"
    write_text(tmp_path / "word.csv", "\n".join(rows))
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "word.csv")
    assert "line 11: cannot read 'abc' as a number" in one_line_error(e, "word.csv")
    rows = csv_text(arch_curve()).splitlines()
    rows[10] = "1.0,2.0"
    write_text(tmp_path / "short.csv", "\n".join(rows))
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "short.csv")
    assert "line 11: 2 values where the lines above have 3" in one_line_error(e, "short.csv")
    write_text(tmp_path / "four.csv", csv_text(np.c_[arch_curve(), np.ones(200)]))
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "four.csv")
    assert "4 values per line; expected 3" in one_line_error(e, "four.csv")
    write_text(tmp_path / "bad.json", '{"points": [[1, 2, 3],')
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "bad.json")
    assert "invalid JSON" in one_line_error(e, "bad.json")
    write_text(tmp_path / "other.json", '{"pts": []}')
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "other.json")
    assert 'expected a JSON object {"points"' in one_line_error(e, "other.json")
    write_text(tmp_path / "pairs.json", json.dumps({"points": [[1, 2]] * 30}))
    with pytest.raises(AlignerInputError) as e:
        read_curve(tmp_path / "pairs.json")
    assert "list of [x, y, z]" in one_line_error(e, "pairs.json")


def test_mesh_with_bad_face_index(tmp_path: Path) -> None:
    mesh = sphere()
    faces = mesh.faces.copy()
    faces[3, 1] = len(mesh.vertices) + 5
    path = tmp_path / "badface.obj"
    write_text(
        path,
        "".join(f"v {x} {y} {z}\n" for x, y, z in mesh.vertices)
        + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces),
    )
    with pytest.raises(AlignerInputError) as e:
        read_model(path)
    one_line_error(e, "badface.obj")


def test_labels_file(tmp_path: Path) -> None:
    paths = scan_paths()
    if paths:
        labels = read_labels(paths[0].with_name(paths[0].stem + "_labels.json"))
        assert labels.face_labels.shape == (16000,) and labels.face_labels.dtype == np.int64
        assert labels.gum_tooth_boundary_edges.shape[1] == 2
        assert 0 in labels.label_colors
    write_text(tmp_path / "x_labels.json", '{"face_labels": []}')
    with pytest.raises(AlignerInputError) as e:
        read_labels(tmp_path / "x_labels.json")
    assert "not a labels file" in one_line_error(e, "x_labels.json")


# ---------------------------------------------------------------------------------------------
# writers


def test_curve_writers_round_trip(tmp_path: Path) -> None:
    pts = arch_curve() + 1e-7  # below the 6 decimals
    write_curve_csv(tmp_path / "c.csv", pts)
    text = (tmp_path / "c.csv").read_text()
    assert text.startswith("x,y,z\n30.000000,0.000000,0.000000\n")
    assert np.allclose(read_curve(tmp_path / "c.csv"), pts, atol=1e-6)
    write_curve_json(tmp_path / "c.json", pts)
    assert np.array_equal(read_curve(tmp_path / "c.json"), pts)


def test_write_json_is_sorted_indented_with_newline(tmp_path: Path) -> None:
    write_json(tmp_path / "r.json", {"b": 1, "a": [1, 2]})
    assert (tmp_path / "r.json").read_text() == '{\n  "a": [\n    1,\n    2\n  ],\n  "b": 1\n}\n'


def test_write_bytes_is_atomic(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "out.bin"
    write_bytes(target, b"first")
    assert target.read_bytes() == b"first"

    class Boom(bytes):
        pass

    with pytest.raises(TypeError):
        write_bytes(target, "not bytes")  # type: ignore[arg-type]
    assert target.read_bytes() == b"first"  # the old content survives a failed write
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.bin"]  # no temp file left


def test_ply_writers_round_trip(tmp_path: Path) -> None:
    mesh = sphere()
    normals = mesh.vertex_normals
    write_mesh_ply(tmp_path / "m.ply", mesh.vertices, mesh.faces, normals)
    model = read_model(tmp_path / "m.ply")
    assert np.array_equal(model.points, mesh.vertices)
    assert np.array_equal(model.triangles, mesh.faces)  # type: ignore[arg-type]
    assert np.allclose(model.normals, normals)  # type: ignore[arg-type]
    pts = np.random.default_rng(2).uniform(-30, 30, (1500, 3))
    write_point_cloud_ply(tmp_path / "p.ply", pts, pts / np.linalg.norm(pts, axis=1)[:, None])
    cloud = read_model(tmp_path / "p.ply")
    assert not cloud.is_mesh and np.array_equal(cloud.points, pts)


def test_sha256_file(tmp_path: Path) -> None:
    data = bytes(range(256)) * 5000
    (tmp_path / "d").write_bytes(data)
    assert sha256_file(tmp_path / "d") == hashlib.sha256(data).hexdigest()


def test_stl_header_count_is_checked_for_ascii_looking_binary(tmp_path: Path) -> None:
    """A binary STL whose 80-byte header starts with 'solid' is still read as binary."""
    mesh = sphere()
    data = bytearray(mesh.export(file_type="stl"))
    data[:80] = b"solid binary header".ljust(80, b" ")
    (tmp_path / "tricky.stl").write_bytes(bytes(data))
    model = read_model(tmp_path / "tricky.stl")
    assert len(model.points) == len(mesh.vertices)
    assert struct.unpack("<I", bytes(data[80:84]))[0] == len(mesh.faces)


def test_a_models_arrays_are_read_only_so_what_was_derived_from_it_stays_true() -> None:
    """The engine remembers what it derives from a Model by the object (aligner_engine.memo)."""
    model = Model(np.zeros((3, 3)), np.ones((3, 3)), np.array([[0, 1, 2]]), "m")
    for array in (model.points, model.normals, model.triangles):
        assert array is not None
        with pytest.raises(ValueError, match="read-only"):
            array[0, 0] = 1
