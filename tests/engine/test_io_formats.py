"""Curve and model formats as factories send them: decimal commas (read right or refused
saying so, never misread), .pts, OBJ polylines, tool directions per point, 3MF models."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from aligner_engine.errors import AlignerInputError
from aligner_engine.io import read_curve, read_curve_directions, read_model


def arch(n: int = 200) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.c_[30 * np.cos(t), 20 * np.sin(t), 2 * np.sin(3 * t)]


def comma(v: float) -> str:
    return f"{v:.4f}".replace(".", ",")


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.mark.parametrize("sep", [";", " ", "\t", "; "])
def test_curve_with_decimal_commas_is_read_right(tmp_path: Path, sep: str) -> None:
    pts = arch()
    text = "x;y;z\n" + "\n".join(sep.join(comma(v) for v in p) for p in pts) + "\n"
    got = read_curve(write(tmp_path / "c.csv", text))
    assert got.shape == (200, 3)
    assert np.abs(got - pts).max() < 1e-4


def test_model_with_decimal_commas_is_not_read_as_six_columns(tmp_path: Path) -> None:
    pts = trimesh.creation.icosphere(subdivisions=4, radius=20).vertices
    text = "\n".join(";".join(comma(v) for v in p) for p in pts) + "\n"
    model = read_model(write(tmp_path / "m.xyz", text))
    assert model.points.shape == (len(pts), 3)
    assert np.abs(model.points - pts).max() < 1e-4
    # and the same as a space-separated export
    text = "\n".join(" ".join(comma(v) for v in p) for p in pts) + "\n"
    assert np.abs(read_model(write(tmp_path / "m2.xyz", text)).points - pts).max() < 1e-4


def test_ambiguous_commas_are_refused_naming_decimal_commas(tmp_path: Path) -> None:
    pts = np.round(arch() * 10)
    # 38,22,16,19,2,46: three decimal-comma values or six integers? Never guessed.
    text = "\n".join(",".join(f"{int(a)},{int(abs(a)) % 10}" for a in p) for p in pts) + "\n"
    with pytest.raises(AlignerInputError, match=r"^c\.csv: .*decimal comma") as info:
        read_curve(write(tmp_path / "c.csv", text))
    assert "\n" not in str(info.value)
    with pytest.raises(AlignerInputError, match=r"^m\.xyz: .*decimal comma"):
        read_model(write(tmp_path / "m.xyz", text * 6))


def test_mixed_decimal_marks_are_refused(tmp_path: Path) -> None:
    lines = [";".join(comma(v) for v in p) for p in arch()]
    lines[50] = "1.5;2,5;3,5"
    with pytest.raises(AlignerInputError, match=r"^c\.txt: .*decimal comma"):
        read_curve(write(tmp_path / "c.txt", "\n".join(lines) + "\n"))


def test_ordinary_comma_separated_files_are_unchanged(tmp_path: Path) -> None:
    pts = arch()
    text = "x,y,z\n" + "\n".join(",".join(f"{v:.5f}" for v in p) for p in pts) + "\n"
    assert np.abs(read_curve(write(tmp_path / "c.csv", text)) - pts).max() < 1e-5


@pytest.mark.parametrize(
    "head", ["", "200\n", "version: 1\nn_points: 200\n{\n", "# trim line export\n200\n"]
)
def test_pts_curves(tmp_path: Path, head: str) -> None:
    pts = arch()
    body = "\n".join(" ".join(f"{v:.5f}" for v in p) for p in pts) + "\n"
    tail = "}\n" if "{" in head else ""
    got = read_curve(write(tmp_path / "line.pts", head + body + tail))
    assert np.abs(got - pts).max() < 1e-5


def test_pts_count_that_does_not_match_is_refused(tmp_path: Path) -> None:
    body = "\n".join(" ".join(f"{v:.5f}" for v in p) for p in arch())
    with pytest.raises(AlignerInputError, match=r"^line\.pts: the count line declares 210 points"):
        read_curve(write(tmp_path / "line.pts", "210\n" + body + "\n"))


def test_obj_polyline_in_record_order(tmp_path: Path) -> None:
    pts = arch()
    order = np.random.default_rng(1).permutation(200)  # vertices stored out of order
    verts = "\n".join(f"v {p[0]:.5f} {p[1]:.5f} {p[2]:.5f}" for p in pts[order])
    pos = np.argsort(order) + 1  # 1-based index of each curve point in the file
    lines = "\n".join(f"l {pos[k]} {pos[(k + 1) % 200]}" for k in range(200))
    got = read_curve(write(tmp_path / "line.obj", verts + "\n" + lines + "\n"))
    assert got.shape == (200, 3)  # the closing record back to the start is dropped
    assert np.abs(got - pts).max() < 1e-5
    one = "l " + " ".join(str(pos[k]) for k in range(200)) + "\n"
    assert np.abs(read_curve(write(tmp_path / "one.obj", verts + "\n" + one)) - pts).max() < 1e-5


def test_obj_with_faces_or_broken_chains_is_refused(tmp_path: Path) -> None:
    verts = "\n".join(f"v {p[0]} {p[1]} {p[2]}" for p in arch())
    with pytest.raises(AlignerInputError, match=r"^a\.obj: has faces: a mesh, not a trim line"):
        read_curve(write(tmp_path / "a.obj", verts + "\nf 1 2 3\n"))
    with pytest.raises(AlignerInputError, match=r"^b\.obj: line 202: the line records are not"):
        read_curve(write(tmp_path / "b.obj", verts + "\nl 1 2 3\nl 7 8\n"))
    with pytest.raises(AlignerInputError, match=r"^c\.obj: line 201: refers to a vertex"):
        read_curve(write(tmp_path / "c.obj", verts + "\nl 1 999\n"))


def test_curve_with_a_tool_direction_per_point(tmp_path: Path) -> None:
    pts = arch()
    dirs = np.tile([0.0, 0.0, 2.0], (200, 1))
    rows = [",".join(f"{v:.5f}" for v in (*p, *d)) for p, d in zip(pts, dirs, strict=True)]
    curve = read_curve_directions(write(tmp_path / "c.csv", "\n".join(rows) + "\n"))
    assert curve.directions is not None
    assert np.allclose(curve.directions, [0, 0, 1])  # unit
    assert read_curve(tmp_path / "c.csv").shape == (200, 3)
    rows[10] = ",".join(f"{v:.5f}" for v in pts[10]) + ",nan,0,1"
    with pytest.raises(AlignerInputError, match=r"^d\.csv: tool direction of point 11 is NaN"):
        read_curve_directions(write(tmp_path / "d.csv", "\n".join(rows) + "\n"))


def test_json_curve_with_directions(tmp_path: Path) -> None:
    import json

    pts = arch()
    obj = {"points": pts.tolist(), "directions": [[0, 1, 0]] * 200}
    curve = read_curve_directions(write(tmp_path / "c.json", json.dumps(obj)))
    assert curve.directions is not None and np.allclose(curve.directions, [0, 1, 0])
    obj["directions"] = [[0, 1, 0]] * 10
    with pytest.raises(AlignerInputError, match=r'^d\.json: "directions" has shape \(10, 3\)'):
        read_curve_directions(write(tmp_path / "d.json", json.dumps(obj)))


def test_3mf_model(tmp_path: Path) -> None:
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=20)
    (tmp_path / "m.3mf").write_bytes(mesh.export(file_type="3mf"))
    model = read_model(tmp_path / "m.3mf")
    assert model.triangles is not None and len(model.triangles) == len(mesh.faces)
    assert np.allclose(np.linalg.norm(model.points, axis=1), 20.0, atol=1e-3)
    # outward normals from the closed winding
    assert (np.einsum("ij,ij->i", model.normals, model.points) > 0).all()


def test_broken_3mf_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "bad.3mf").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(AlignerInputError, match=r"^bad\.3mf: cannot parse the 3MF file") as info:
        read_model(tmp_path / "bad.3mf")
    assert "\n" not in str(info.value)
