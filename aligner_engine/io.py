"""All file input and output of the engine.

Readers turn a model file (STL binary/ASCII, PLY mesh or cloud, OBJ, PCD, XYZ, 3MF) or a curve
file (CSV/TXT/XYZ, PTS, JSON, PLY, OBJ polyline; optionally a tool direction per point) into
arrays, and check them. Text with decimal commas (``38,22;16,19;2,46``) is read right or, when
it cannot be told from comma-separated values, refused saying so: every problem with an input raises
:class:`AlignerInputError` whose message is one line naming the file and the problem. Writers are
atomic (temporary file, then ``os.replace``) so a crash never leaves a half-written output.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import struct
import tempfile
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from aligner_engine.errors import AlignerInputError, InputTooLargeError

MODEL_EXTENSIONS = (".stl", ".ply", ".obj", ".pcd", ".xyz", ".3mf")
CURVE_EXTENSIONS = (".csv", ".txt", ".xyz", ".pts", ".json", ".ply", ".obj")


@dataclass(frozen=True)
class InputLimits:
    """What an input must satisfy to be used.

    max_file_bytes : files above this size are refused before reading (200 MB: a 210k-point
        ASCII cloud is about 10 MB, a 1M-triangle binary STL 50 MB).
    min_curve_points / min_model_points : fewest points accepted.
    max_curve_points / max_model_points : most points accepted (model: mesh vertices or cloud
        points). Trim lines are 300-900 points (the case generator) and a CAD export at 0.05
        mm spacing of a 120 mm arch about 5,000; full-resolution scans hold 100k-300k points
        (the dental data's sources), dense clouds 150k-210k. The work grows with the points
        (a million-point curve held a worker for minutes), so far larger inputs are refused.
    min_extent_mm / max_extent_mm : the largest bounding-box side must lie in this range; a dental
        arch is 50-90 mm, so values outside it mean the file is not in millimetres.
    min_axis_variance_ratio : a curve whose second principal variance is below this fraction
        of the first is collinear (a line has no in-plane orientation).
    max_axis_variance_ratio : two principal variances closer than this ratio cannot be told
        apart, so the PCA frame of the curve is undefined (generated trim lines on the 8 scans,
        clean and damaged, measure 0.32-0.81 for the two largest, under 0.05 for the smallest).
    """

    max_file_bytes: int = 200 * 1024 * 1024
    min_curve_points: int = 20
    min_model_points: int = 1000
    max_curve_points: int = 50_000
    max_model_points: int = 2_000_000
    min_extent_mm: float = 10.0
    max_extent_mm: float = 300.0
    min_axis_variance_ratio: float = 1e-4
    max_axis_variance_ratio: float = 0.98


@dataclass(frozen=True)
class NormalEstimation:
    """How normals are estimated for a point cloud that has none.

    knn : neighbours of the PCA normal at each point.
    orient_sample : points over which the consistent orientation is propagated (over all of a
        200k-point cloud it takes seconds; with 10k samples 99.9 % of the normals of a
        210k-point upsampled scan got the right side, 99.2 % with 5k).
    orient_knn : neighbours of the propagation graph.
    """

    knn: int = 20
    orient_sample: int = 10_000
    orient_knn: int = 10


@dataclass(frozen=True)
class Model:
    """A dental model in the machining frame, in millimetres.

    points : (n, 3) float64 mesh vertices or cloud points.
    normals : (n, 3) float64 unit outward normals, or None.
    triangles : (m, 3) int64 vertex indices, or None for a point cloud.
    name : file name (or case name), used in messages.
    """

    points: np.ndarray
    normals: np.ndarray | None
    triangles: np.ndarray | None
    name: str

    def __post_init__(self) -> None:
        # What the engine derives from a model is remembered by the object (aligner_engine.memo):
        # its arrays are read-only, so nothing can change under what was derived.
        for array in (self.points, self.normals, self.triangles):
            if isinstance(array, np.ndarray):
                array.flags.writeable = False

    @property
    def is_mesh(self) -> bool:
        return self.triangles is not None


@dataclass(frozen=True)
class DentalLabels:
    """The ``<scan>_labels.json`` sidecar of a real scan (see shared/data/dental/SOURCES.md).

    face_labels : (m,) int64, 0 = gum, k > 0 = tooth colour id, in the PLY face order.
    vertex_labels : (n,) int64, majority vote of the incident faces.
    gum_tooth_boundary_edges : (e, 2) int64 vertex-index pairs shared by a gum and a tooth face.
    label_colors : tooth id -> (r, g, b).
    source_file : where the scan came from.
    """

    face_labels: np.ndarray
    vertex_labels: np.ndarray
    gum_tooth_boundary_edges: np.ndarray
    label_colors: dict[int, tuple[int, int, int]]
    source_file: str


@dataclass(frozen=True)
class Curve:
    """A trim line as read: points (n, 3) float64 mm, in order; directions (n, 3) float64 unit
    tool direction per point as the design gives it (``x,y,z,nx,ny,nz``), or None."""

    points: np.ndarray
    directions: np.ndarray | None


# ---------------------------------------------------------------------------------------------
# checks shared by the readers


def _check_file(
    path: str | Path, limits: InputLimits, extensions: tuple[str, ...], kind: str
) -> Path:
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in extensions:
        raise AlignerInputError(
            p.name,
            f"unknown {kind} file extension '{p.suffix or '(none)'}'; "
            f"expected one of {', '.join(extensions)}",
        )
    try:
        st = p.stat()
    except FileNotFoundError:
        raise AlignerInputError(p.name, f"{kind} file not found: {p}") from None
    except OSError as exc:
        raise AlignerInputError(p.name, f"cannot read the {kind} file: {exc.strerror}") from None
    if not p.is_file():
        raise AlignerInputError(p.name, f"not a regular file: {p}")
    if st.st_size == 0:
        raise AlignerInputError(p.name, f"empty {kind} file (0 bytes)")
    if st.st_size > limits.max_file_bytes:
        raise AlignerInputError(
            p.name,
            f"file is {st.st_size / 1e6:.1f} MB, over the limit of "
            f"{limits.max_file_bytes / 1e6:.1f} MB",
        )
    return p


def _read_bytes(p: Path) -> bytes:
    try:
        return p.read_bytes()
    except OSError as exc:
        raise AlignerInputError(p.name, f"cannot read the file: {exc.strerror}") from None


def _check_points(
    points: np.ndarray, name: str, kind: str, min_points: int, limits: InputLimits
) -> None:
    """Count, finiteness, all-identical and units checks shared by models and curves."""
    n = len(points)
    if n == 0:
        raise AlignerInputError(name, f"the file holds no {kind} points")
    check_point_count(n, name, kind, limits)
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        first = int(np.flatnonzero(~finite)[0])
        raise AlignerInputError(
            name,
            f"{int((~finite).sum())} points have NaN or infinite coordinates "
            f"(first: point {first + 1})",
        )
    if n < min_points:
        raise AlignerInputError(name, f"only {n} points; a {kind} needs at least {min_points}")
    rows = np.ascontiguousarray(points.T)  # (3, n): axis-0 reductions of (n, 3) are slow
    extent = float((rows.max(axis=1) - rows.min(axis=1)).max())
    if extent == 0.0:
        raise AlignerInputError(name, f"all {n} points are identical")
    if extent < limits.min_extent_mm or extent > limits.max_extent_mm:
        raise AlignerInputError(
            name,
            f"units look wrong: extent {extent:.3g} mm; expected millimetres "
            f"(a dental {kind} spans {limits.min_extent_mm:g}-{limits.max_extent_mm:g} mm)",
        )


def check_point_count(count: int, name: str, kind: str, limits: InputLimits) -> None:
    """Raise InputTooLargeError when a ``kind`` ("model" or "curve") of ``count`` points is
    over its limit."""
    limit = limits.max_model_points if kind == "model" else limits.max_curve_points
    if count > limit:
        raise InputTooLargeError(name, kind, count, limit)


def _byte_table(chars: bytes) -> np.ndarray:
    table = np.zeros(256, bool)
    table[list(chars)] = True
    return table


# What a data line of a text table may start with (a number, or blanks before one).
_NUMBER_START = _byte_table(b"0123456789+-. \t")
_BLANK = _byte_table(b" \t")


class PointCounter:
    """Counts the points of a model or curve file as its bytes arrive (any pieces), without
    parsing a number, so an upload can be refused for its size before a worker reads it.

    Text tables (.csv .txt .xyz .pts) count the lines that start with a number, OBJ files
    their ``v`` lines, PLY and PCD files the count their header declares. ``count`` is None
    for formats whose points a stream does not show (JSON, STL, 3MF) and for a header that
    cannot be read: the readers check those (:func:`check_point_count`). Lines end at LF (CR
    LF too); a file of CR-only lines counts as one line and is left to the reader. A text
    table's count may exceed its points by a ``.pts`` count line.

    The work is numpy's over the bytes (about 2 ms per MB), so it runs as the body streams.
    """

    HEAD_BYTES = 64 * 1024

    def __init__(self, filename: str) -> None:
        self.name = filename
        self.suffix = Path(filename).suffix.lower()
        self._lines = 0
        # Bytes from the first newline whose line's start has not arrived yet (the file's
        # start is one: a newline before the first byte).
        self._carry = b"\n"
        self._head = bytearray()

    @property
    def _lines_counted(self) -> bool:
        return self.suffix in (".csv", ".txt", ".xyz", ".pts", ".obj")

    def feed(self, chunk: bytes | memoryview) -> None:
        if self.suffix in (".ply", ".pcd"):
            room = self.HEAD_BYTES - len(self._head)
            if room > 0:
                self._head += chunk[:room]
            return
        if not self._lines_counted:
            return
        data = np.frombuffer(self._carry + bytes(chunk), np.uint8)
        need = 2 if self.suffix == ".obj" else 1  # bytes of a line's start that decide
        newlines = np.flatnonzero(data == 10)
        known = newlines + need < len(data)
        starts = newlines[known] + 1
        if self.suffix == ".obj":  # "v x y z": a vertex (not vn, vt)
            hits = (data[starts] == ord("v")) & _BLANK[data[starts + 1]]
        else:
            hits = _NUMBER_START[data[starts]]
        self._lines += int(np.count_nonzero(hits))
        pending = newlines[~known]
        self._carry = data[pending[0] :].tobytes() if len(pending) else b""

    @property
    def count(self) -> int | None:
        if self._lines_counted:
            return self._lines
        head = bytes(self._head)
        if self.suffix == ".ply":
            try:
                _, elements, _ = _ply_header(head, self.name)
            except AlignerInputError:
                return None
            return next((e.count for e in elements if e.name == "vertex"), None)
        if self.suffix == ".pcd":
            for line in head.splitlines():
                fields = line.split()
                if len(fields) == 2 and fields[0].upper() == b"POINTS" and fields[1].isdigit():
                    return int(fields[1])
        return None


def _check_curve_shape(points: np.ndarray, name: str, limits: InputLimits) -> None:
    """Collinear curves and curves whose PCA axes cannot be told apart are refused."""
    centred = points - points.mean(axis=0)
    variances = np.linalg.svd(centred, compute_uv=False) ** 2 / len(points)
    v1, v2, v3 = variances
    if v2 < limits.min_axis_variance_ratio * v1:
        raise AlignerInputError(
            name,
            f"degenerate curve: the points are collinear (second principal variance is "
            f"{v2 / v1:.2g} of the first)",
        )
    if v2 / v1 > limits.max_axis_variance_ratio:
        raise AlignerInputError(
            name,
            f"degenerate curve: the two largest principal axes have nearly equal variance "
            f"(ratio {v2 / v1:.2f}), the in-plane orientation is undefined",
        )
    if v3 / v2 > limits.max_axis_variance_ratio:
        raise AlignerInputError(
            name,
            f"degenerate curve: the two smallest principal axes have nearly equal variance "
            f"(ratio {v3 / v2:.2f}), the occlusal direction is undefined",
        )


# ---------------------------------------------------------------------------------------------
# text and structured formats

_SPLIT = re.compile(r"[,;\s]+")


def _parse_text_table(text: str, name: str, columns: tuple[int, ...]) -> np.ndarray:
    """Rows of numbers separated by commas, semicolons, spaces or tabs; '#' comments and one
    header line (e.g. ``x,y,z``) are skipped. Returns (n, c) float64 with c in ``columns``.

    Regular files go through numpy's fast reader; anything it refuses is read line by line,
    which also finds the line to name in the error.
    """
    fast = _fast_text_table(text, columns)
    if fast is not None:
        return fast
    rows: list[list[float]] = []
    width = 0
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        fields = [f for f in _SPLIT.split(line) if f]
        try:
            values = [float(f) for f in fields]
        except ValueError:
            if (
                not rows
                and any(c.isalpha() for c in line)
                and not any(_is_number(f) for f in fields)
            ):
                continue  # the header line
            bad = next(f for f in fields if not _is_number(f))
            raise AlignerInputError(
                name, f"line {lineno}: cannot read '{bad}' as a number"
            ) from None
        if not width:
            width = len(values)
            if width not in columns:
                expected = " or ".join(str(c) for c in columns)
                raise AlignerInputError(
                    name, f"line {lineno}: {width} values per line; expected {expected} (x y z)"
                )
        elif len(values) != width:
            raise AlignerInputError(
                name, f"line {lineno}: {len(values)} values where the lines above have {width}"
            )
        rows.append(values)
    if not rows:
        return np.zeros((0, 3))
    return np.asarray(rows, dtype=np.float64)


def _fast_text_table(text: str, columns: tuple[int, ...]) -> np.ndarray | None:
    """np.loadtxt with one separator guessed from the first data line; None when unsure."""
    lines = text.splitlines()
    first = next((k for k, line in enumerate(lines) if line.split("#", 1)[0].strip()), None)
    if first is None:
        return None
    head = lines[first].split("#", 1)[0]
    skip = first + 1 if any(c.isalpha() for c in head) else first
    sample = next((ln for ln in lines[skip:] if ln.split("#", 1)[0].strip()), "")
    delimiter = "," if "," in sample else (";" if ";" in sample else None)
    if delimiter and any(len(f.split()) > 1 for f in sample.split(delimiter)):
        return None  # mixed separators
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": handled below
            table = np.loadtxt(
                io.StringIO(text), delimiter=delimiter, skiprows=skip, comments="#", ndmin=2
            )
    except ValueError:
        return None
    if table.size == 0 or table.shape[1] not in columns:
        return None
    return np.asarray(table, dtype=np.float64)


def _is_number(field: str) -> bool:
    try:
        float(field)
    except ValueError:
        return False
    return True


def _decode_text(data: bytes, name: str) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise AlignerInputError(name, "not a text file (not UTF-8)") from None


def _read_curve_json(data: bytes, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        obj = json.loads(_decode_text(data, name))
    except json.JSONDecodeError as exc:
        raise AlignerInputError(name, f"invalid JSON: {exc.msg} at line {exc.lineno}") from None
    if not isinstance(obj, dict) or "points" not in obj:
        raise AlignerInputError(name, 'expected a JSON object {"points": [[x, y, z], ...]}')
    try:
        pts = np.asarray(obj["points"], dtype=np.float64)
    except (TypeError, ValueError):
        raise AlignerInputError(name, '"points" must be a list of [x, y, z] numbers') from None
    if pts.size == 0:
        return np.zeros((0, 3)), None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise AlignerInputError(
            name, f'"points" must be a list of [x, y, z]; got shape {pts.shape}'
        )
    if "directions" not in obj:
        return pts, None
    try:
        dirs = np.asarray(obj["directions"], dtype=np.float64)
    except (TypeError, ValueError):
        raise AlignerInputError(name, '"directions" must be a list of [nx, ny, nz]') from None
    if dirs.shape != pts.shape:
        raise AlignerInputError(
            name, f'"directions" has shape {dirs.shape}, "points" {pts.shape}: one per point'
        )
    return pts, dirs


_DECIMAL_COMMA = re.compile(r"^[-+]?\d+,\d+(?:[eE][-+]?\d+)?$")
_DATA_LINE = re.compile(r"^\s*[-+]?(?:\d|\.\d)")


def _decimal_commas(text: str, name: str, columns: tuple[int, ...]) -> str:
    """The text with decimal commas turned into points, when that is what it holds.

    ``38,22;16,19;2,46`` and ``38,22 16,19 2,46`` (values separated by semicolons, spaces or
    tabs, each with one comma between digits) are decimal commas. A file where most lines are
    like that but some are not (decimal points, other separators) is refused. Lines of values
    separated by commas only, with no decimal point anywhere, holding twice an expected count
    of values (``38,22,16,19,2,46``), cannot be told from integer columns: refused too. Anything
    else is returned unchanged. The first 2,000 data lines decide.
    """
    lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    data = [(k, ln) for k, ln in enumerate(lines) if ln and _DATA_LINE.match(ln)]
    if not data or not any("," in ln for _, ln in data[:50]):
        return text
    sample = data[:2000]
    is_comma = [
        len(t) > 1 and all(_DECIMAL_COMMA.match(f) for f in t)
        for t in ([f for f in re.split(r"[;\s]+", ln) if f] for _, ln in sample)
    ]
    if all(is_comma):
        if any("." in ln for _, ln in data):
            k = next(k for k, ln in data if "." in ln)
            raise AlignerInputError(
                name,
                f"line {k + 1}: a decimal point in a file of decimal commas; cannot read the "
                "numbers safely",
            )
        return "\n".join(ln.replace(",", ".") for ln in lines)
    if sum(is_comma) > len(is_comma) / 2:
        k = sample[is_comma.index(False)][0]
        raise AlignerInputError(
            name,
            f"line {k + 1} does not use decimal commas like the lines around it; cannot read "
            "the numbers safely",
        )
    first = sample[0][1]
    if ";" in first or any(c.isspace() for c in first) or "." in text:
        return text  # commas between values, decimal points: an ordinary CSV
    widths = sorted({len(ln.split(",")) for _, ln in sample})
    if any(w == 2 * c for w in widths for c in columns):
        raise AlignerInputError(
            name,
            "values separated by commas and no decimal point: decimal commas "
            f"({widths[0] // 2} values) or {widths[0]} integer columns? Cannot tell; separate "
            "the values by ';' or spaces, or use decimal points",
        )
    return text


def _read_pts(text: str, name: str) -> np.ndarray:
    """A ``.pts`` curve: one point per line (x y z, or x y z nx ny nz), optionally after header
    lines (text, ``{``) and a count line (one integer), which must match the points read."""
    lines = text.splitlines()
    declared = None
    body_start = 0
    for k, raw in enumerate(lines):
        line = raw.split("#", 1)[0].strip()
        if not line or line in ("{", "}") or not _DATA_LINE.match(line):
            if line and not _DATA_LINE.match(line) and any(ch.isdigit() for ch in line):
                found = re.findall(r"\d+", line)
                if "point" in line.lower() and len(found) == 1:
                    declared = int(found[0])  # e.g. "n_points: 826"
            body_start = k + 1
            continue
        fields = [f for f in _SPLIT.split(line) if f]
        if len(fields) == 1 and fields[0].isdigit():
            declared = int(fields[0])
            body_start = k + 1
        break
    body = "\n".join(ln for ln in lines[body_start:] if ln.strip() not in ("{", "}"))
    table = _parse_text_table(_decimal_commas(body, name, (3, 6)), name, (3, 6))
    if declared is not None and declared != len(table):
        raise AlignerInputError(
            name, f"the count line declares {declared} points, the file holds {len(table)}"
        )
    return table


def _read_obj_polyline(text: str, name: str) -> np.ndarray:
    """An OBJ polyline: ``v x y z`` vertices and ``l i j ...`` line records (1-based, negative
    = relative), chained into one polyline in record order; the points (n, 3) in that order.
    Without ``l`` records the vertices are taken in file order."""
    verts: list[list[float]] = []
    chain: list[int] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        parts = raw.split("#", 1)[0].split()
        if not parts:
            continue
        if parts[0] == "v":
            try:
                verts.append([float(v) for v in parts[1:4]])
            except ValueError:
                raise AlignerInputError(
                    name, f"line {lineno}: bad vertex '{raw.strip()}'"
                ) from None
            if len(verts[-1]) != 3:
                raise AlignerInputError(name, f"line {lineno}: a vertex needs x y z")
        elif parts[0] == "l":
            try:
                ids = [int(v.split("/")[0]) for v in parts[1:]]
            except ValueError:
                raise AlignerInputError(
                    name, f"line {lineno}: bad line record '{raw.strip()}'"
                ) from None
            ids = [i - 1 if i > 0 else len(verts) + i for i in ids]
            if any(not 0 <= i < len(verts) for i in ids):
                raise AlignerInputError(
                    name, f"line {lineno}: refers to a vertex that does not exist"
                )
            if chain and ids and ids[0] != chain[-1]:
                raise AlignerInputError(
                    name,
                    f"line {lineno}: the line records are not one polyline (this one starts at "
                    f"vertex {ids[0] + 1}, the previous one ended at {chain[-1] + 1})",
                )
            chain += ids[1:] if chain else ids
        elif parts[0] == "f":
            raise AlignerInputError(name, "has faces: a mesh, not a trim line (OBJ 'l' records)")
    if not verts:
        return np.zeros((0, 3))
    pts = np.asarray(verts, dtype=np.float64)
    return pts[chain] if chain else pts


def _read_3mf(data: bytes, name: str) -> tuple[np.ndarray, None, np.ndarray]:
    """A 3MF model (zip + XML): trimesh's reader, every object merged into one mesh in the
    build's placement."""
    import trimesh

    loaded = _parse_with(
        name, "3MF file", lambda: trimesh.load(io.BytesIO(data), file_type="3mf", process=False)
    )
    if isinstance(loaded, trimesh.Scene):
        if not loaded.geometry:
            raise AlignerInputError(name, "the 3MF file holds no mesh")
        loaded = _parse_with(name, "3MF file", loaded.to_geometry)
    faces = getattr(loaded, "faces", None)
    if faces is None or len(faces) == 0:
        raise AlignerInputError(name, "the 3MF file holds no triangles")
    vertices = getattr(loaded, "vertices", np.zeros((0, 3)))
    return np.asarray(vertices, np.float64), None, np.asarray(faces, np.int64)


# ---------------------------------------------------------------------------------------------
# mesh and cloud formats

T = TypeVar("T")


def _parse_error(name: str, what: str, exc: Exception) -> AlignerInputError:
    detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return AlignerInputError(name, f"cannot parse the {what}: {detail}")


def _parse_with(name: str, what: str, parse: Callable[[], T]) -> T:
    """Run a third-party parser; any failure becomes a one-line AlignerInputError."""
    try:
        return parse()
    except AlignerInputError:
        raise
    except Exception as exc:  # parsers raise anything from ValueError to IndexError
        raise _parse_error(name, what, exc) from None


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


@dataclass(frozen=True)
class _PlyElement:
    name: str
    count: int
    # (property name, numpy type) for scalars; (name, count type, item type) for lists
    properties: tuple[tuple[str, ...], ...]


def _ply_header(data: bytes, name: str) -> tuple[str, list[_PlyElement], int]:
    """Format, elements (in file order) and the byte offset of the body of a PLY file."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise AlignerInputError(name, "not a PLY file (no 'ply' magic or no end_header)")
    body = data.find(b"\n", end) + 1 or len(data)
    fmt = ""
    elements: list[_PlyElement] = []
    for line in data[:end].decode("ascii", errors="replace").splitlines():
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "format":
                fmt = parts[1]
            elif parts[0] == "element":
                elements.append(_PlyElement(parts[1], int(parts[2]), ()))
            elif parts[0] == "property" and elements:
                prop = (
                    (parts[4], parts[2], parts[3]) if parts[1] == "list" else (parts[2], parts[1])
                )
                last = elements[-1]
                elements[-1] = _PlyElement(last.name, last.count, (*last.properties, prop))
        except (IndexError, ValueError):
            raise AlignerInputError(name, f"bad PLY header line '{line.strip()}'") from None
    return fmt, elements, body


def _read_binary_ply(
    data: bytes, name: str, fmt: str, elements: list[_PlyElement], offset: int
) -> dict[str, np.ndarray]:
    """Elements of a binary PLY as numpy structured arrays over the file's bytes (no copy).

    A list property is read as its count then 3 items: a face with another number of corners
    is refused (the first such face is read at its true offset, so the check is exact).
    """
    order = "<" if fmt == "binary_little_endian" else ">"
    out: dict[str, np.ndarray] = {}
    for element in elements:
        fields: list[tuple[str, str] | tuple[str, str, tuple[int]]] = []
        for prop in element.properties:
            try:
                if len(prop) == 2:
                    fields.append((prop[0], order + _PLY_TYPES[prop[1]]))
                else:
                    fields.append(("_n_" + prop[0], order + _PLY_TYPES[prop[1]]))
                    fields.append((prop[0], order + _PLY_TYPES[prop[2]], (3,)))
            except KeyError as exc:
                raise AlignerInputError(
                    name, f"unknown PLY property type {exc} in element '{element.name}'"
                ) from None
        dtype = np.dtype(fields)
        size = dtype.itemsize * element.count
        if offset + size > len(data):  # (faces with more corners would need even more)
            raise AlignerInputError(
                name,
                f"truncated or corrupt binary PLY: the header declares {element.count} "
                f"{element.name} elements ({size} bytes) but only {max(len(data) - offset, 0)} "
                "bytes follow",
            )
        table = np.frombuffer(data, dtype=dtype, count=element.count, offset=offset)
        for prop in element.properties:
            if len(prop) == 3 and not (table["_n_" + prop[0]] == 3).all():
                raise _not_triangles(name, element, table["_n_" + prop[0]])
        out[element.name] = table
        offset += size
    return out


def _not_triangles(name: str, element: _PlyElement, counts: np.ndarray) -> AlignerInputError:
    first = int(np.flatnonzero(counts != 3)[0])
    return AlignerInputError(
        name,
        f"cannot use the PLY faces: only triangles are supported ({element.name} {first + 1} "
        f"has {int(counts[first])} corners)",
    )


_LOADTXT_ROW = re.compile(r"\brow (\d+)")


def _read_ascii_ply(
    data: bytes, name: str, elements: list[_PlyElement], offset: int
) -> dict[str, np.ndarray]:
    """Elements of an ASCII PLY, each row block parsed by numpy's C reader (every row must
    have the same number of values: a list property must hold 3 items, i.e. triangles)."""
    header_lines = data[:offset].count(b"\n")
    text = data[offset:].decode("ascii", errors="replace")
    lines = [line for line in text.splitlines() if line.strip()]
    out: dict[str, np.ndarray] = {}
    pos = 0
    for element in elements:
        rows = lines[pos : pos + element.count]
        if len(rows) < element.count:
            raise AlignerInputError(
                name,
                f"truncated or corrupt ASCII PLY: the header declares {element.count} "
                f"{element.name} elements, {len(rows)} lines follow",
            )
        table = _ascii_rows(name, element, rows, header_lines + pos + 1)
        out[element.name] = _columns_to_table(name, element, table)
        pos += element.count
    return out


def _ascii_rows(name: str, element: _PlyElement, rows: list[str], first_line: int) -> np.ndarray:
    """(count, width) float64 values of an element's rows; the file's line number in errors."""
    width = sum(1 if len(p) == 2 else 4 for p in element.properties)
    if not rows:
        return np.zeros((0, width))
    try:
        table = np.loadtxt(rows, dtype=np.float64, ndmin=2, comments=None)
    except ValueError as exc:
        problem = str(exc).strip().splitlines()[0] if str(exc).strip() else "bad row"
        row = _LOADTXT_ROW.search(problem)
        at: int | None = first_line + int(row.group(1)) if row else None  # rows from 0
    else:
        if table.shape[1] == width:
            return table
        problem, at = f"{table.shape[1]} values per line, expected {width}", first_line
    lists = [k for k, p in enumerate(element.properties) if len(p) == 3]
    if lists and lists[0] == 0:  # e.g. "4 a b c d": polygons
        counts = np.array([_leading_int(r) for r in rows])
        if (counts != 3).any():
            raise _not_triangles(name, element, counts)
    where = f" at line {at}" if at else ""
    raise AlignerInputError(
        name, f"cannot parse the ASCII PLY {element.name} elements{where}: {problem}"
    )


def _leading_int(row: str) -> int:
    try:
        return int(float(row.split()[0]))
    except (ValueError, IndexError):
        return -1


def _columns_to_table(name: str, element: _PlyElement, table: np.ndarray) -> np.ndarray:
    """(count, width) float64 columns -> a structured array named like the binary reader's."""
    fields: list[tuple[str, str] | tuple[str, str, tuple[int]]] = []
    for prop in element.properties:
        if len(prop) == 2:
            fields.append((prop[0], "f8"))
        else:
            fields += [("_n_" + prop[0], "i8"), (prop[0], "i8", (3,))]
    out = np.empty(len(table), dtype=fields)
    column = 0
    for prop in element.properties:
        if len(prop) == 2:
            out[prop[0]] = table[:, column]
            column += 1
        else:
            counts = table[:, column].astype(np.int64)
            if (counts != 3).any():
                raise _not_triangles(name, element, counts)
            out["_n_" + prop[0]] = counts
            out[prop[0]] = table[:, column + 1 : column + 4].astype(np.int64)
            column += 4
    return out


def _read_ply(data: bytes, name: str) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """PLY mesh or point cloud -> (points, normals or None, triangles or None)."""
    fmt, elements, body = _ply_header(data, name)
    counts = {e.name: e.count for e in elements}
    n_faces = counts.get("face", 0)
    if fmt in ("binary_little_endian", "binary_big_endian"):
        tables = _read_binary_ply(data, name, fmt, elements, body)
    elif fmt == "ascii":
        tables = _read_ascii_ply(data, name, elements, body)
    else:
        raise AlignerInputError(name, f"unknown PLY format '{fmt or '(none)'}'")
    vertex = tables.get("vertex")
    if vertex is None or not {"x", "y", "z"} <= set(vertex.dtype.names or ()):
        raise AlignerInputError(name, "the PLY file has no vertex x, y, z")
    names = set(vertex.dtype.names or ())
    points = np.column_stack([vertex[k] for k in ("x", "y", "z")]).astype(np.float64)
    normals = None
    if {"nx", "ny", "nz"} <= names:
        normals = np.column_stack([vertex[k] for k in ("nx", "ny", "nz")]).astype(np.float64)
    triangles = None
    if n_faces > 0:
        face = tables["face"]
        key = next((k for k in ("vertex_indices", "vertex_index")
                    if k in (face.dtype.names or ())), None)  # fmt: skip
        if key is None:
            raise AlignerInputError(name, "the PLY faces have no vertex_indices list")
        triangles = np.asarray(face[key], dtype=np.int64).reshape(-1, 3)
    return points, normals, triangles


def _read_stl(data: bytes, name: str) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    binary_size = 84 + 50 * struct.unpack("<I", data[80:84])[0] if len(data) >= 84 else -1
    is_ascii = data[:5].lower() == b"solid" and b"facet" in data[:1000] and len(data) != binary_size
    if not is_ascii and len(data) != binary_size:
        if len(data) < 84:
            raise AlignerInputError(
                name, f"truncated binary STL: {len(data)} bytes, shorter than its header"
            )
        n = (binary_size - 84) // 50
        raise AlignerInputError(
            name,
            f"truncated or corrupt binary STL: the header declares {n} triangles "
            f"({binary_size} bytes) but the file has {len(data)} bytes",
        )
    if is_ascii and b"endsolid" not in data[-4096:]:
        raise AlignerInputError(name, "truncated ASCII STL: no 'endsolid' line at the end")
    if is_ascii:
        corners = _ascii_stl_corners(data, name)
    else:  # binary: read with numpy (trimesh's import alone is about 0.6 s of start-up)
        record = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])
        n = (binary_size - 84) // 50
        corners = np.frombuffer(data, dtype=record, count=n, offset=84)["corners"]
        if n == 0:
            raise AlignerInputError(name, "the binary STL holds no triangles")
    # STL stores each triangle's corners separately: merge equal corners into shared vertices,
    # and drop the triangles that collapse to a line or a point
    flat = np.asarray(corners, np.float64).reshape(-1, 3)
    order = np.lexsort(flat.T[::-1])  # np.unique(axis=0) is 5x slower on 256k triangles
    ordered = flat[order]
    first = np.r_[True, (np.diff(ordered, axis=0) != 0).any(axis=1)]
    vertices = ordered[first]
    inverse = np.empty(len(flat), np.int64)
    inverse[order] = np.cumsum(first) - 1
    triangles = inverse.reshape(-1, 3)
    keep = (
        (triangles[:, 0] != triangles[:, 1])
        & (triangles[:, 1] != triangles[:, 2])
        & (triangles[:, 0] != triangles[:, 2])
    )
    return vertices, None, triangles[keep]


_STL_VERTEX = re.compile(rb"vertex\s+(\S+)\s+(\S+)\s+(\S+)")


def _ascii_stl_corners(data: bytes, name: str) -> np.ndarray:
    """(n, 3, 3) float64 triangle corners of an ASCII STL (every ``vertex x y z`` in order;
    each ``facet`` must have 3)."""
    facets = len(re.findall(rb"\bendfacet\b", data))
    values = _STL_VERTEX.findall(data)
    if facets == 0 or len(values) == 0:
        raise AlignerInputError(name, "cannot parse the STL file: no triangles read")
    if len(values) != 3 * facets:
        raise AlignerInputError(
            name,
            f"cannot parse the ASCII STL: {len(values)} vertex lines for {facets} facets "
            "(3 each expected)",
        )
    try:
        corners = np.array(values, dtype=np.float64)
    except ValueError:
        bad = next(v for row in values for v in row if not _is_number(v.decode("ascii", "replace")))
        text = bad.decode("ascii", "replace")
        raise AlignerInputError(
            name, f"cannot parse the ASCII STL: '{text}' is not a number"
        ) from None
    return corners.reshape(-1, 3, 3)


def _read_obj(data: bytes, name: str) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    import trimesh

    loaded = _parse_with(
        name, "OBJ file", lambda: trimesh.load(io.BytesIO(data), file_type="obj", process=False)
    )
    if isinstance(loaded, trimesh.Scene):  # several objects: one mesh
        loaded = _parse_with(name, "OBJ file", loaded.to_geometry)
    points = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), np.float64)
    faces = getattr(loaded, "faces", None)
    if faces is None or len(faces) == 0:
        # an OBJ with vertices only is a point cloud
        return points, None, None
    normals = None
    cached = getattr(loaded, "_cache", None)
    if cached is not None and "vertex_normals" in cached:
        normals = np.asarray(loaded.vertex_normals, np.float64)  # type: ignore[attr-defined]
    return points, normals, np.asarray(faces, np.int64)


def _pcd_declared_points(data: bytes, name: str) -> int:
    """Points the PCD header declares, after checking the data holds that many (open3d pads a
    truncated file with zeros instead of failing)."""
    header: dict[str, list[str]] = {}
    offset = 0
    for raw in data.splitlines(keepends=True):
        offset += len(raw)
        line = raw.decode("ascii", errors="replace").strip()
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
    if "DATA" not in header or "POINTS" not in header:
        raise AlignerInputError(name, "not a PCD file (no POINTS or DATA header line)")
    try:
        n = int(header["POINTS"][0])
        sizes = [int(v) for v in header.get("SIZE", [])]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(sizes))]
    except (ValueError, IndexError):
        raise AlignerInputError(name, "bad PCD header (POINTS, SIZE or COUNT)") from None
    kind = header["DATA"][0].lower() if header["DATA"] else ""
    body = data[offset:]
    if kind == "ascii":
        found = sum(1 for line in body.splitlines() if line.strip())
    elif kind == "binary":
        found = len(body) // max(sum(s * c for s, c in zip(sizes, counts, strict=False)), 1)
    else:  # binary_compressed: open3d checks the compressed sizes itself
        return n
    if found < n:
        raise AlignerInputError(
            name,
            f"truncated or corrupt PCD: the header declares {n} points, the data holds {found}",
        )
    return n


def _read_pcd(data: bytes, name: str, path: Path) -> tuple[np.ndarray, np.ndarray | None, None]:
    import open3d as o3d

    declared = _pcd_declared_points(data, name)
    cloud = _parse_with(name, "PCD file", lambda: o3d.io.read_point_cloud(path, format="pcd"))
    points = np.asarray(cloud.points, np.float64)
    if len(points) != declared:
        raise AlignerInputError(
            name, f"cannot parse the PCD file: {len(points)} of {declared} declared points read"
        )
    normals = np.asarray(cloud.normals, np.float64) if cloud.has_normals() else None
    return points, normals, None


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)


def _winding_vertex_normals(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals from the face winding (counter-clockwise = front)."""
    a, b, c = (points[triangles[:, k]] for k in range(3))
    face_n = np.cross(b - a, c - a)  # length = 2 * area: area weighting for free
    vn = np.zeros_like(points)
    for k in range(3):
        np.add.at(vn, triangles[:, k], face_n)
    return _unit(vn)


def _is_closed(triangles: np.ndarray) -> bool:
    """Every edge is used by exactly two faces, once in each direction (a consistently wound
    closed surface)."""
    n = int(triangles.max()) + 1
    a = np.concatenate([triangles[:, 0], triangles[:, 1], triangles[:, 2]])
    b = np.concatenate([triangles[:, 1], triangles[:, 2], triangles[:, 0]])
    # edges as integer keys: 1-D unique is an order of magnitude faster than unique(axis=0)
    _, counts = np.unique(np.minimum(a, b) * n + np.maximum(a, b), return_counts=True)
    if not (counts == 2).all():
        return False
    return len(np.unique(a * n + b)) == len(a)


def _signed_volume(points: np.ndarray, triangles: np.ndarray) -> float:
    """Enclosed volume of a closed mesh, positive when the winding faces outward."""
    a, b, c = (points[triangles[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _orient_mesh(
    points: np.ndarray, normals: np.ndarray | None, triangles: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Consistent outward normals and winding.

    File normals are the scanner's (outward) ones; when most of them disagree with the winding,
    the winding is flipped. Without file normals the winding decides, and a closed mesh with a
    negative volume is turned inside out.
    """
    wn = _winding_vertex_normals(points, triangles)
    if normals is not None:
        normals = _unit(normals)
        agree = np.einsum("ij,ij->i", normals, wn)
        if np.mean(agree < 0) > 0.5:
            triangles = triangles[:, ::-1].copy()
            wn = -wn
        # vertices whose file normal is missing (zero) take the winding normal
        bad = np.linalg.norm(normals, axis=1) < 0.5
        normals = np.where(bad[:, None], wn, normals)
        return normals, triangles
    if _is_closed(triangles) and _signed_volume(points, triangles) < 0:
        triangles = triangles[:, ::-1].copy()
        wn = -wn
    return wn, triangles


def _estimate_normals(points: np.ndarray, config: NormalEstimation) -> np.ndarray:
    """Normals for a cloud without them: the PCA normal of each point's ``knn`` nearest points,
    oriented to one consistent side by propagation along a minimum spanning tree (Hoppe et
    al. 1992, like Open3D's orient_normals_consistent_tangent_plane, with a tangent-plane
    penalty on the edge cost) over an evenly strided sample (see :class:`NormalEstimation`);
    each point takes the side of its nearest sample point, and the side facing away from the
    centroid is outward."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import (
        breadth_first_order,
        connected_components,
        minimum_spanning_tree,
    )
    from scipy.spatial import cKDTree

    tree = cKDTree(points, balanced_tree=False, compact_nodes=False)
    k = min(config.knn, len(points))
    _, idx = tree.query(points, k=k, workers=-1)
    normals = np.empty_like(points)
    pairs = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
    chunk = 16384  # bounds the (3, chunk, k) temporaries
    for lo in range(0, len(points), chunk):
        # neighbours relative to the point, one contiguous plane per coordinate
        rel = points.T[:, idx[lo : lo + chunk]] - points.T[:, lo : lo + chunk, None]
        mean = rel.mean(axis=2)
        cov = np.empty((rel.shape[1], 3, 3))
        for a, b in pairs:  # six products: several times faster than an einsum here
            cov[:, a, b] = cov[:, b, a] = (rel[a] * rel[b]).mean(axis=1) - mean[a] * mean[b]
        normals[lo : lo + chunk] = np.linalg.eigh(cov)[1][:, :, 0]
    step = max(len(points) // config.orient_sample, 1)
    sample = np.arange(0, len(points), step)
    sample_points, sample_normals = points[sample], normals[sample].copy()
    sample_tree = cKDTree(sample_points)
    k = min(config.orient_knn + 1, len(sample))
    _, nb = sample_tree.query(sample_points, k=k)
    rows = np.repeat(np.arange(len(sample)), k - 1)
    cols = nb[:, 1:].ravel()
    ni, nj = sample_normals[rows], sample_normals[cols]
    edge = sample_points[cols] - sample_points[rows]
    edge /= np.maximum(np.linalg.norm(edge, axis=1, keepdims=True), 1e-12)
    # Hoppe's cost 1 - |ni . nj|, plus how far the edge leaves both tangent planes: an edge
    # across a thin wall (a tooth's two sides) joins opposite normals at no Hoppe cost and
    # would flip one side; with the penalty 100 % of the samples of the scans agree.
    cost = 1.0 - np.abs(np.einsum("ij,ij->i", ni, nj))
    cost += np.abs(np.einsum("ij,ij->i", edge, ni)) + np.abs(np.einsum("ij,ij->i", edge, nj))
    graph = coo_matrix((cost + 1e-6, (rows, cols)), shape=(len(sample), len(sample))).tocsr()
    tree_edges = minimum_spanning_tree(graph.maximum(graph.T))
    undirected = tree_edges.maximum(tree_edges.T)
    _, component = connected_components(undirected, directed=False)
    _, seeds, sizes = np.unique(component, return_index=True, return_counts=True)
    for seed in seeds[sizes > 1]:
        order, parent = breadth_first_order(undirected, int(seed), directed=False)
        for node in order[1:]:  # parents come before their children
            if sample_normals[node] @ sample_normals[parent[node]] < 0:
                sample_normals[node] = -sample_normals[node]
    nearest = sample_tree.query(points)[1]
    normals[np.einsum("ij,ij->i", normals, sample_normals[nearest]) < 0] *= -1.0
    if np.einsum("ij,ij->", normals, points - points.mean(axis=0)) < 0:
        normals = -normals
    return _unit(normals)


def read_model(
    path: str | Path,
    limits: InputLimits = InputLimits(),
    normal_estimation: NormalEstimation = NormalEstimation(),
) -> Model:
    """Read and check a dental model (mesh or point cloud, millimetres).

    Unreferenced mesh vertices are dropped; STL corners are merged into shared vertices. Normals
    come from the file when it has them (oriented consistently with the winding), otherwise
    from the winding (meshes) or from open3d (clouds).
    """
    p = _check_file(path, limits, MODEL_EXTENSIONS, "model")
    name = p.name
    data = _read_bytes(p)
    ext = p.suffix.lower()
    normals: np.ndarray | None
    triangles: np.ndarray | None
    if ext == ".stl":
        points, normals, triangles = _read_stl(data, name)
    elif ext == ".ply":
        points, normals, triangles = _read_ply(data, name)
    elif ext == ".obj":
        points, normals, triangles = _read_obj(data, name)
    elif ext == ".pcd":
        points, normals, triangles = _read_pcd(data, name, p)
    elif ext == ".3mf":
        points, normals, triangles = _read_3mf(data, name)
    else:
        text = _decimal_commas(_decode_text(data, name), name, (3, 6))
        table = _parse_text_table(text, name, (3, 6))
        points, normals, triangles = (
            table[:, :3],
            (table[:, 3:6] if table.shape[1] == 6 else None),
            None,
        )
    if triangles is not None:
        if len(triangles) and (triangles.min() < 0 or triangles.max() >= len(points)):
            raise AlignerInputError(name, "a face refers to a vertex index that does not exist")
        used = np.zeros(len(points), bool)
        used[triangles.ravel()] = True
        if not used.all():  # drop unreferenced vertices, renumber the faces
            remap = np.cumsum(used) - 1
            points = points[used]
            normals = normals[used] if normals is not None else None
            triangles = remap[triangles]
    _check_points(points, name, "model", limits.min_model_points, limits)
    if normals is not None and not np.isfinite(normals).all():
        raise AlignerInputError(name, "some normals are NaN or infinite")
    if triangles is not None:
        normals, triangles = _orient_mesh(points, normals, triangles)
    elif normals is None or (np.linalg.norm(normals, axis=1) < 0.5).any():
        normals = _estimate_normals(points, normal_estimation)  # none, or some are zero
    else:
        normals = _unit(normals)
    return Model(points=points, normals=normals, triangles=triangles, name=name)


def read_curve(path: str | Path, limits: InputLimits = InputLimits()) -> np.ndarray:
    """Read and check a trim line: an ordered closed polyline, (n, 3) float64 in millimetres
    (any tool directions in the file are checked and left out; see read_curve_directions)."""
    return read_curve_directions(path, limits).points


def read_curve_directions(path: str | Path, limits: InputLimits = InputLimits()) -> Curve:
    """Read and check a trim line with its tool direction per point when the file has one
    (text ``x,y,z,nx,ny,nz``; JSON ``"directions"``; PLY ``nx ny nz``).

    A repeated first point at the end (explicitly closed polyline) is dropped. A direction row
    of zeros means none for that point; non-finite directions are refused.
    """
    p = _check_file(path, limits, CURVE_EXTENSIONS, "curve")
    name = p.name
    data = _read_bytes(p)
    ext = p.suffix.lower()
    directions: np.ndarray | None = None
    if ext == ".json":
        points, directions = _read_curve_json(data, name)
    elif ext == ".ply":
        points, directions, _ = _read_ply(data, name)
    elif ext == ".obj":
        points = _read_obj_polyline(_decode_text(data, name), name)
    else:
        text = _decode_text(data, name)
        if ext == ".pts":
            table = _read_pts(text, name)
        else:
            table = _parse_text_table(_decimal_commas(text, name, (3, 6)), name, (3, 6))
        points = table[:, :3]
        directions = table[:, 3:6] if table.shape[1] == 6 else None
    if len(points) > 2 and np.array_equal(points[0], points[-1]) and np.ptp(points, axis=0).any():
        points = points[:-1]
        directions = directions[:-1] if directions is not None else None
    _check_points(points, name, "curve", limits.min_curve_points, limits)
    _check_curve_shape(points, name, limits)
    if directions is not None:
        directions = _check_directions(directions, name)
    return Curve(np.ascontiguousarray(points, dtype=np.float64), directions)


def _check_directions(directions: np.ndarray, name: str) -> np.ndarray:
    d = np.asarray(directions, dtype=np.float64)
    if not np.isfinite(d).all():
        first = int(np.flatnonzero(~np.isfinite(d).all(axis=1))[0])
        raise AlignerInputError(name, f"tool direction of point {first + 1} is NaN or infinite")
    norm = np.linalg.norm(d, axis=1)
    if (norm == 0).all():
        raise AlignerInputError(name, "every tool direction is zero")
    return np.asarray(d / np.where(norm > 0, norm, 1.0)[:, None])


def read_text(
    path: str | Path,
    kind: str,
    extensions: tuple[str, ...],
    limits: InputLimits = InputLimits(),
) -> str:
    """Read a small UTF-8 text input (a config or cell profile file) with the usual file checks.

    kind names the file in messages ("cell profile"); extensions are the accepted suffixes.
    """
    p = _check_file(path, limits, extensions, kind)
    return _decode_text(_read_bytes(p), p.name)


def read_labels(path: str | Path) -> DentalLabels:
    """Read a ``<scan>_labels.json`` sidecar."""
    p = Path(path)
    try:
        obj = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise AlignerInputError(p.name, f"labels file not found: {p}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise AlignerInputError(p.name, f"cannot read the labels file: {exc}") from None
    except json.JSONDecodeError as exc:
        raise AlignerInputError(p.name, f"invalid JSON: {exc.msg} at line {exc.lineno}") from None
    try:
        edges = np.asarray(obj["gum_tooth_boundary_edges"], dtype=np.int64).reshape(-1, 2)
        return DentalLabels(
            face_labels=np.asarray(obj["face_labels"], dtype=np.int64),
            vertex_labels=np.asarray(obj["vertex_labels"], dtype=np.int64),
            gum_tooth_boundary_edges=edges,
            label_colors={
                int(k): (int(v[0]), int(v[1]), int(v[2])) for k, v in obj["label_colors"].items()
            },
            source_file=str(obj.get("source_file", "")),
        )
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        raise AlignerInputError(p.name, f"not a labels file: missing or bad key {exc}") from None


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


# ---------------------------------------------------------------------------------------------
# writers (all atomic)


def write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` atomically: a temporary file in the same folder, then ``os.replace``."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: str | Path, obj: Any) -> None:
    """JSON with sorted keys, indent 2 and a trailing newline."""
    write_bytes(path, (json.dumps(obj, sort_keys=True, indent=2) + "\n").encode("utf-8"))


def write_curve_csv(path: str | Path, points: np.ndarray) -> None:
    """points : (n, 3) float64 -> CSV with header ``x,y,z`` and 6 decimals."""
    buf = io.StringIO()
    buf.write("x,y,z\n")
    np.savetxt(buf, np.asarray(points, np.float64).reshape(-1, 3), fmt="%.6f", delimiter=",")
    write_bytes(path, buf.getvalue().encode("ascii"))


def write_curve_json(path: str | Path, points: np.ndarray) -> None:
    """points : (n, 3) float64 -> ``{"points": [[x, y, z], ...]}``."""
    write_json(path, {"points": np.asarray(points, np.float64).reshape(-1, 3).tolist()})


def _ply_bytes(
    vertices: np.ndarray, normals: np.ndarray | None, triangles: np.ndarray | None
) -> bytes:
    """Binary little-endian PLY: double x y z (and nx ny nz), int vertex_indices."""
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if normals is not None:
        fields += [("nx", "<f8"), ("ny", "<f8"), ("nz", "<f8")]
    vert = np.empty(len(vertices), dtype=fields)
    for k, axis in enumerate("xyz"):
        vert[axis] = vertices[:, k]
        if normals is not None:
            vert["n" + axis] = normals[:, k]
    header = ["ply", "format binary_little_endian 1.0", "comment written by aligner_engine"]
    header.append(f"element vertex {len(vertices)}")
    header += [f"property double {f}" for f, _ in fields]
    body = vert.tobytes()
    if triangles is not None:
        header += [f"element face {len(triangles)}", "property list uchar int vertex_indices"]
        face = np.empty(len(triangles), dtype=[("n", "u1"), ("v", "<i4", (3,))])
        face["n"] = 3
        face["v"] = triangles
        body += face.tobytes()
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii") + body


def write_point_cloud_ply(
    path: str | Path, points: np.ndarray, normals: np.ndarray | None = None
) -> None:
    """points : (n, 3) float64, normals : (n, 3) float64 or None -> binary PLY point cloud."""
    write_bytes(path, _ply_bytes(np.asarray(points, np.float64), normals, None))


def write_mesh_ply(
    path: str | Path,
    vertices: np.ndarray,
    triangles: np.ndarray,
    vertex_normals: np.ndarray | None = None,
) -> None:
    """vertices : (n, 3) float64, triangles : (m, 3) int -> binary PLY mesh."""
    write_bytes(
        path, _ply_bytes(np.asarray(vertices, np.float64), vertex_normals, np.asarray(triangles))
    )
