"""The 3D view's scene: a real scan decimated server-side, the registered trim line and the
tool axes from the planner's path.json, cached; clear errors for a model it cannot read."""

from __future__ import annotations

import base64
import json
import time
from pathlib import Path

import numpy as np

from aligner_engine import io
from services.api.dashboard.scene import SceneConfig, _decimate, path_axes
from tests.services.api.dashboard import seed
from tests.services.api.dashboard.conftest import Dash


def floats(b64: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(b64), dtype="<f4").reshape(-1, 3)


def path_json(positions: np.ndarray, axes: np.ndarray) -> bytes:
    """The layout aligner_engine.pipeline writes (targets with position_mm and axis)."""
    targets = [
        {"index": i, "kind": "cut", "position_mm": p.tolist(), "axis": a.tolist(),
         "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}
        for i, (p, a) in enumerate(zip(positions, axes, strict=True))
    ]  # fmt: skip
    return json.dumps({"module": "T1", "summary": {}, "targets": targets}).encode()


def test_scene_of_a_real_scan(dash: Dash, dental_dir: Path) -> None:
    dash.login()
    scan = dental_dir / "iosseg_001_upper.ply"
    model = io.read_model(scan)
    assert model.triangles is not None
    curve = model.points[:: max(1, len(model.points) // 300)][:300]
    job_id = seed.submit(dash.sessions, dash.store, order_id="S-1", model=seed.read_scan(scan))
    seed.register(dash.sessions, dash.store, job_id, seed.outcome(curve=curve.tolist()))
    axes = np.tile([0.0, 0.0, 2.0], (500, 1))  # not unit: the scene normalises
    seed.plan(dash.sessions, dash.store, job_id, path_json=path_json(model.points[:500], axes))

    started = time.perf_counter()
    response = dash.client.get(f"/dashboard/jobs/{job_id}/scene.json")
    first_s = time.perf_counter() - started
    assert response.status_code == 200, response.text
    scene = response.json()
    assert scene["model"]["kind"] == "mesh"
    assert scene["model"]["n_triangles"] == len(model.triangles)  # under the cap: kept whole
    vertices = floats(scene["model"]["positions"])
    assert len(vertices) == scene["model"]["n_vertices"]
    assert np.allclose(scene["bounds"]["min"], model.points.min(axis=0), atol=1e-3)
    np.testing.assert_allclose(floats(scene["curve"]["positions"]), curve, atol=1e-3)
    segments = floats(scene["tool_axes"]["positions"]).reshape(-1, 2, 3)
    assert len(segments) == scene["tool_axes"]["n"] <= SceneConfig().max_axes
    lengths = np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1)
    np.testing.assert_allclose(lengths, SceneConfig().axis_length_mm, rtol=1e-5)
    # Built once, then served from memory.
    started = time.perf_counter()
    again = dash.client.get(f"/dashboard/jobs/{job_id}/scene.json")
    assert again.content == response.content
    assert time.perf_counter() - started < first_s


def test_decimation_bounds_triangles_and_points(dental_dir: Path) -> None:
    model = io.read_model(dental_dir / "iosseg_003_upper.ply")
    assert model.triangles is not None
    mesh = _decimate(model.points, model.triangles, SceneConfig(max_triangles=3000))
    assert 2000 < mesh["n_triangles"] <= 3000 and mesh["source_triangles"] == len(model.triangles)
    indices = np.frombuffer(base64.b64decode(mesh["indices"]), dtype="<u4")
    assert indices.max() < mesh["n_vertices"]  # no index points past the decimated vertices
    cloud = _decimate(model.points, None, SceneConfig(max_points=2000))
    assert cloud["kind"] == "points" and 0 < cloud["n_vertices"] <= 2000


def test_path_axes_layouts() -> None:
    pos = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
    # A TCP frame rotated 180 degrees about x: its z points down, so the axis (-z) points up.
    flipped = [0.0, 1.0, 0.0, 0.0]
    for data in (
        {"targets": [{"position_mm": p, "quaternion_wxyz": flipped} for p in pos]},
        {"poses": [{"position": p, "axis": [0, 0, 3]} for p in pos]},
        {"positions": pos, "quaternions": [flipped, flipped]},
    ):
        parsed = path_axes(data)
        assert parsed is not None
        np.testing.assert_allclose(parsed[0], pos)
        np.testing.assert_allclose(parsed[1], [[0, 0, 1], [0, 0, 1]], atol=1e-12)
    assert path_axes({"summary": {}}) is None
    assert path_axes({"positions": pos}) is None


def test_unreadable_model_gives_a_clear_404(dash: Dash) -> None:
    dash.login()
    job_id = seed.submit(dash.sessions, dash.store, order_id="S-2", model=("model.ply", b"ply\n"))
    response = dash.client.get(f"/dashboard/jobs/{job_id}/scene.json")
    assert response.status_code == 404
    assert response.json()["detail"].startswith("the model cannot be read: ")


def test_design_overlay_from_a_real_plan(dental_dir: Path) -> None:
    # A planned path with outliers and a missing stretch: the line is drawn as coloured
    # segments that never join an outlier nor cross the gap; outliers are dots, the bridge
    # its own segments.
    from aligner_engine.cell import CellProfile
    from aligner_engine.pipeline import ProgramInfo, plan_and_post
    from services.api.dashboard.scene import design_overlay, deviation_colours
    from tests.factory_lines import FactoryLineSpec, factory_line

    scan = dental_dir / "iosseg_010_lower.ply"
    fl = factory_line(scan, FactoryLineSpec(outlier_fraction=0.02, missing_fraction=0.08, seed=3))
    info = ProgramInfo("J1", "O1", "2026-01-01T00:00:00Z")
    result = plan_and_post(io.read_model(scan), fl.curve_on_model, CellProfile(), info)
    data = json.loads(next(a.data for a in result.artifacts if a.name == "path.json"))
    overlay = design_overlay(data, fl.curve_on_model)
    assert overlay is not None
    segments = floats(overlay["curve"]["segments"]).reshape(-1, 2, 3)
    outliers = floats(overlay["outliers"]["positions"])
    assert overlay["outliers"]["n"] == len(outliers) == int(result.toolpath.fit.outliers.sum()) > 0
    ends = segments.reshape(-1, 3)
    # no segment touches an outlier, none is longer than a sent step (no chord across the gap)
    assert np.min(np.linalg.norm(ends[:, None] - outliers[None], axis=2)) > 0.5
    assert np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1).max() <= 6.0
    assert overlay["bridges"]["n"] > 10
    assert "bridged_gap" in result.reasons
    colours = floats(overlay["curve"]["colors"])
    assert len(colours) == len(ends) and (colours >= 0).all() and (colours <= 1).all()
    # green within the tolerance, red beyond twice it
    assert np.allclose(deviation_colours(np.array([0.0, 0.7]), 0.3), [[0, 0.8, 0], [1, 0, 0]])
