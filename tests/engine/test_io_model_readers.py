"""The numpy readers of PLY and STL models: every encoding to the same mesh, and the bad files
(truncated, counts that do not match the data, polygons, bad numbers) to one clear line."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from aligner_engine.errors import AlignerInputError
from aligner_engine.io import read_model
from tests.engine.test_io import one_line_error, sphere

MESH = sphere()
VERTS = np.asarray(MESH.vertices, dtype=np.float64)
FACES = np.asarray(MESH.faces, dtype=np.int64)


def ply_header(fmt: str, n_vertices: int, n_faces: int, vertex_props: str, face_props: str) -> str:
    return (
        f"ply\nformat {fmt} 1.0\ncomment made by the test\nelement vertex {n_vertices}\n"
        f"{vertex_props}element face {n_faces}\n{face_props}end_header\n"
    )


def binary_ply(
    order: str, coord: str = "f4", index: str = "i4", extra_face_byte: bool = True
) -> bytes:
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    ply_type = {"f4": "float", "f8": "double", "i4": "int", "u4": "uint"}
    props = "".join(f"property {ply_type[coord]} {a}\n" for a in "xyz")
    face_props = f"property list uchar {ply_type[index]} vertex_indices\n"
    face_fields: list[tuple[str, str] | tuple[str, str, tuple[int]]] = [
        ("n", "u1"),
        ("v", order + index, (3,)),
    ]
    if extra_face_byte:
        face_props += "property uchar label\n"
        face_fields.append(("label", "u1"))
    face = np.zeros(len(FACES), dtype=face_fields)
    face["n"], face["v"] = 3, FACES
    header = ply_header(fmt, len(VERTS), len(FACES), props, face_props)
    return header.encode() + VERTS.astype(order + coord).tobytes() + face.tobytes()


def ascii_ply(with_normals: bool = False) -> str:
    props = "".join(f"property float {a}\n" for a in "xyz")
    rows = VERTS
    if with_normals:
        props += "".join(f"property float n{a}\n" for a in "xyz")
        rows = np.c_[VERTS, VERTS / np.linalg.norm(VERTS, axis=1, keepdims=True)]
    face_props = "property list uchar int vertex_indices\nproperty uchar red\n"
    header = ply_header("ascii", len(VERTS), len(FACES), props, face_props)
    vertex_lines = "".join(" ".join(f"{v:.7g}" for v in row) + "\n" for row in rows)
    face_lines = "".join(f"3 {a} {b} {c} 200\n" for a, b, c in FACES)
    return header + vertex_lines + face_lines


def ascii_stl() -> str:
    lines = ["solid test"]
    for tri in VERTS[FACES]:
        lines += ["  facet normal 0 0 0", "    outer loop"]
        lines += [f"      vertex {x:.7g} {y:.7g} {z:.7g}" for x, y, z in tri]
        lines += ["    endloop", "  endfacet"]
    return "\n".join([*lines, "endsolid test"]) + "\n"


def binary_stl() -> bytes:
    record = np.zeros(len(FACES), dtype=[("n", "<f4", (3,)), ("c", "<f4", (3, 3)), ("a", "<u2")])
    record["c"] = VERTS[FACES]
    return b"\0" * 80 + struct.pack("<I", len(FACES)) + record.tobytes()


def same_triangles(points: np.ndarray, triangles: np.ndarray) -> bool:
    """The triangles are the mesh's (whatever the vertex numbering): every vertex within
    float32 resolution of one of the mesh's, the same index triples after mapping."""
    distance, mapped = cKDTree(VERTS).query(points)
    if distance.max() > 1e-4:
        return False
    ours = {tuple(sorted(t)) for t in mapped[triangles].tolist()}
    return ours == {tuple(sorted(t)) for t in FACES.tolist()}


@pytest.mark.parametrize(
    ("name", "make"),
    [
        ("le_float.ply", lambda: binary_ply("<")),
        ("le_double_uint.ply", lambda: binary_ply("<", "f8", "u4", extra_face_byte=False)),
        ("be_float.ply", lambda: binary_ply(">")),
        ("be_double.ply", lambda: binary_ply(">", "f8")),
        ("ascii.ply", lambda: ascii_ply().encode()),
        ("ascii.stl", lambda: ascii_stl().encode()),
        ("binary.stl", binary_stl),
    ],
)
def test_every_encoding_reads_to_the_same_mesh(tmp_path: Path, name: str, make) -> None:  # type: ignore[no-untyped-def]
    (tmp_path / name).write_bytes(make())
    model = read_model(tmp_path / name)
    assert model.triangles is not None and len(model.triangles) == len(FACES)
    assert len(model.points) == len(VERTS)
    assert same_triangles(model.points, model.triangles)
    if name.endswith(".ply"):  # PLY keeps the vertex order
        np.testing.assert_allclose(model.points, VERTS, atol=1e-5)
    assert model.normals is not None  # outward: the sphere's centre is the origin
    assert (np.einsum("ij,ij->i", model.normals, model.points) > 0).all()


def test_ascii_ply_cloud_keeps_its_normals(tmp_path: Path) -> None:
    unit = VERTS / np.linalg.norm(VERTS, axis=1, keepdims=True)
    props = "".join(f"property double {a}\n" for a in ("x", "y", "z", "nx", "ny", "nz"))
    header = f"ply\nformat ascii 1.0\nelement vertex {len(VERTS)}\n{props}end_header\n"
    rows = "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in np.c_[VERTS, unit])
    (tmp_path / "cloud.ply").write_text(header + rows)
    model = read_model(tmp_path / "cloud.ply")
    assert model.triangles is None
    np.testing.assert_allclose(model.points, VERTS, atol=1e-6)
    np.testing.assert_allclose(model.normals, unit, atol=1e-6)  # type: ignore[arg-type]


def read_error(path: Path) -> str:
    with pytest.raises(AlignerInputError) as e:
        read_model(path)
    return one_line_error(e, path.name)


def test_truncated_files_say_so(tmp_path: Path) -> None:
    text = ascii_ply()
    header_end = text.index("end_header\n") + len("end_header\n")
    vertex_part = text[: header_end + len(text[header_end:]) // 4]  # inside the vertices
    (tmp_path / "v.ply").write_text(vertex_part)
    assert f"header declares {len(VERTS)} vertex elements" in read_error(tmp_path / "v.ply")
    face_part = text[: len(text) - 2000]  # inside the faces
    (tmp_path / "f.ply").write_text(face_part)
    assert f"header declares {len(FACES)} face elements" in read_error(tmp_path / "f.ply")
    for order in "<>":
        data = binary_ply(order)
        (tmp_path / "b.ply").write_bytes(data[:-7])
        assert "truncated or corrupt binary PLY" in read_error(tmp_path / "b.ply")
    (tmp_path / "b.stl").write_bytes(binary_stl()[:-20])
    assert "truncated or corrupt binary STL" in read_error(tmp_path / "b.stl")
    stl = ascii_stl()
    (tmp_path / "a.stl").write_text(stl[: len(stl) // 2])
    assert "truncated ASCII STL" in read_error(tmp_path / "a.stl")


def test_counts_that_do_not_match_the_data(tmp_path: Path) -> None:
    text = ascii_ply()
    # the header promises fewer vertices than there are: vertex rows are read as faces
    fewer = text.replace(f"element vertex {len(VERTS)}", f"element vertex {len(VERTS) - 5}")
    (tmp_path / "fewer.ply").write_text(fewer)
    assert "only triangles are supported (face 1 has" in read_error(tmp_path / "fewer.ply")
    # more faces promised than given
    more = text.replace(f"element face {len(FACES)}", f"element face {len(FACES) + 3}")
    (tmp_path / "more.ply").write_text(more)
    assert "truncated or corrupt ASCII PLY" in read_error(tmp_path / "more.ply")
    # a binary file with more bytes than its header declares faces for: extra bytes are a
    # different file than promised, but the declared elements are all there and valid
    data = binary_ply("<")
    (tmp_path / "tail.ply").write_bytes(data + b"\0" * 13)
    assert len(read_model(tmp_path / "tail.ply").triangles) == len(FACES)  # type: ignore[arg-type]
    # a binary header declaring fewer vertices: the face bytes start too early
    short = data.replace(f"element vertex {len(VERTS)}".encode(), b"element vertex 2000")
    (tmp_path / "short.ply").write_bytes(short)
    read_error(tmp_path / "short.ply")
    # an STL whose facet has four vertices
    stl = ascii_stl().replace("    endloop", "      vertex 1 2 3\n    endloop", 1)
    (tmp_path / "four.stl").write_text(stl)
    assert "vertex lines for" in read_error(tmp_path / "four.stl")
    # an STL header count that does not match the records
    bad = bytearray(binary_stl())
    bad[80:84] = struct.pack("<I", len(FACES) + 1)
    (tmp_path / "count.stl").write_bytes(bytes(bad))
    assert f"declares {len(FACES) + 1} triangles" in read_error(tmp_path / "count.stl")


def test_polygons_are_refused_naming_the_face(tmp_path: Path) -> None:
    data = bytearray(binary_ply("<", extra_face_byte=False))
    face_start = len(data) - len(FACES) * 13
    data[face_start + 13 * 7] = 4  # face 8 claims 4 corners
    (tmp_path / "quad.ply").write_bytes(bytes(data))
    assert "only triangles are supported (face 8 has 4 corners)" in read_error(
        tmp_path / "quad.ply"
    )
    text = ascii_ply().replace("\n3 ", "\n4 9 ", 1)  # the first face row: 4 corners
    (tmp_path / "quad_ascii.ply").write_text(text)
    assert "only triangles are supported (face 1 has 4 corners)" in read_error(
        tmp_path / "quad_ascii.ply"
    )


def test_bad_numbers_and_headers(tmp_path: Path) -> None:
    text = ascii_ply()
    lines = text.splitlines()
    first_vertex = lines.index("end_header") + 1
    lines[first_vertex + 2] = "1.0 oops 2.0"
    (tmp_path / "nan.ply").write_text("\n".join(lines) + "\n")
    message = read_error(tmp_path / "nan.ply")
    assert f"at line {first_vertex + 3}" in message and "oops" in message
    (tmp_path / "fmt.ply").write_text(text.replace("format ascii 1.0", "format utf16 1.0"))
    assert "unknown PLY format 'utf16'" in read_error(tmp_path / "fmt.ply")
    (tmp_path / "type.ply").write_bytes(
        binary_ply("<").replace(b"property float x", b"property float128 x")
    )
    assert "unknown PLY property type" in read_error(tmp_path / "type.ply")
    stl = ascii_stl().replace("vertex", "vertex 1e", 1)
    (tmp_path / "num.stl").write_text(stl)
    read_error(tmp_path / "num.stl")
