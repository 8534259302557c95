"""The 3D view's data: the decimated model, the registered trim line and the tool axes.

With the planner's fit to the design (``path.json`` ``design``), the trim line is drawn as
segments between consecutive kept points coloured by their deviation from the cut (green
within the tolerance, yellow at it, red at twice it), never across a dropped outlier or a
missing stretch; the outliers come as separate dots and the bridged loop stretches as their
own segments.

Built from the job's artifacts on first request (the model file read with the engine's reader,
decimated with Open3D), then kept in memory keyed by the hashes it came from. Arrays travel as
base64 little-endian float32 / uint32, about a fifth of the size of JSON numbers.
"""

from __future__ import annotations

import base64
import json
import tempfile
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.common.models import Artifact, Job
from services.common.storage import ArtifactStore


@dataclass(frozen=True)
class SceneConfig:
    """max_triangles : a mesh is decimated (quadric) to at most this many triangles.
    max_points : a point cloud is voxel-downsampled until it has at most this many points.
    max_axes : at most this many tool axes are drawn along the path.
    axis_length_mm : drawn length of a tool axis.
    cache_entries : scenes kept in memory."""

    max_triangles: int = 40_000
    max_points: int = 60_000
    max_axes: int = 240
    axis_length_mm: float = 4.0
    cache_entries: int = 32


def _b64(array: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype=dtype).tobytes()).decode()


def _decimate(points: np.ndarray, triangles: np.ndarray | None, cfg: SceneConfig) -> dict[str, Any]:
    import open3d as o3d

    # Open3D's vectors take writeable arrays only; a model's are read-only (they copy anyway)
    points = np.array(points, dtype=np.float64)
    triangles = None if triangles is None else np.array(triangles)

    if triangles is not None and len(triangles):
        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(points), o3d.utility.Vector3iVector(triangles)
        )
        if len(triangles) > cfg.max_triangles:
            mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=cfg.max_triangles)
            mesh.remove_unreferenced_vertices()
        v = np.asarray(mesh.vertices)
        t = np.asarray(mesh.triangles)
        return {
            "kind": "mesh",
            "positions": _b64(v, "<f4"),
            "indices": _b64(t.reshape(-1), "<u4"),
            "n_vertices": len(v),
            "n_triangles": len(t),
            "source_triangles": len(triangles),
        }
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    extent = float(np.max(np.ptp(points, axis=0))) if len(points) else 1.0
    voxel = extent / 400.0
    while len(cloud.points) > cfg.max_points:
        cloud = cloud.voxel_down_sample(voxel)
        voxel *= 1.5
    v = np.asarray(cloud.points)
    return {"kind": "points", "positions": _b64(v, "<f4"), "n_vertices": len(v)}


def _quat_axes(quats: np.ndarray) -> np.ndarray:
    """Tool axis e1 = -z of the TCP frame, from scalar-first unit quaternions (k, 4)."""
    w, x, y, z = quats.T
    z_axis = np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)
    return -z_axis


def _first(entry: dict[str, Any], *names: str) -> Any:
    for name in names:
        if name in entry:
            return entry[name]
    raise KeyError(names[0])


def path_axes(data: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """(positions (k, 3), unit axes (k, 3)) from the planner's ``path.json``, or None.

    The pipeline writes ``{"targets": [{"position_mm": [...], "axis": [...],
    "quaternion_wxyz": [...], ...}]}``; ``position``/``quaternion`` keys, a ``poses`` list or
    parallel ``positions``/``axes`` arrays are read too. Without an axis, it is -z of the TCP
    frame given by the scalar-first quaternion."""
    if isinstance(data, dict) and "positions" in data:
        pos = np.asarray(data["positions"], dtype=np.float64)
        if "axes" in data:
            axes = np.asarray(data["axes"], dtype=np.float64)
        elif "quaternions" in data:
            axes = _quat_axes(np.asarray(data["quaternions"], dtype=np.float64).reshape(-1, 4))
        else:
            return None
    else:
        poses = (data.get("targets") or data.get("poses")) if isinstance(data, dict) else data
        if not isinstance(poses, list) or not poses or not isinstance(poses[0], dict):
            return None
        pos = np.asarray([_first(p, "position_mm", "position") for p in poses], dtype=np.float64)
        if "axis" in poses[0]:
            axes = np.asarray([p["axis"] for p in poses], dtype=np.float64)
        else:
            quats = [_first(p, "quaternion_wxyz", "quaternion") for p in poses]
            axes = _quat_axes(np.asarray(quats, dtype=np.float64).reshape(-1, 4))
    pos = pos.reshape(-1, 3)
    axes = axes.reshape(-1, 3)
    if len(pos) != len(axes) or not len(pos):
        return None
    norms = np.linalg.norm(axes, axis=1, keepdims=True)
    return pos, axes / np.where(norms > 0, norms, 1.0)


def _axis_segments(pos: np.ndarray, axes: np.ndarray, cfg: SceneConfig) -> np.ndarray:
    step = max(1, int(np.ceil(len(pos) / cfg.max_axes)))
    p = pos[::step]
    return np.stack([p, p + axes[::step] * cfg.axis_length_mm], axis=1).reshape(-1, 3)


_GAP_MM = 6.0  # consecutive kept points farther apart: a missing stretch, not a segment


def deviation_colours(deviation: np.ndarray, tolerance_mm: float) -> np.ndarray:
    """RGB (n, 3) in 0..1: green at 0, yellow at the tolerance, red at twice it and beyond;
    grey where there is no deviation (NaN)."""
    t = np.clip(np.nan_to_num(deviation, nan=0.0) / max(tolerance_mm, 1e-9), 0.0, 2.0)
    rgb = np.where(
        (t <= 1.0)[:, None],
        np.column_stack([t, np.full_like(t, 0.8), np.zeros_like(t)]),
        np.column_stack([np.ones_like(t), 0.8 * (2.0 - t), np.zeros_like(t)]),
    )
    rgb[~np.isfinite(deviation)] = 0.6
    return np.asarray(rgb)


def design_overlay(data: Any, curve: np.ndarray) -> dict[str, Any] | None:
    """Scene parts from path.json's ``design`` for the registered curve (n, 3), or None when
    it has none (an older path) or it does not match the curve."""
    design = data.get("design") if isinstance(data, dict) else None
    if not isinstance(design, dict):
        return None
    try:
        outlier = np.asarray(design["outlier"], dtype=bool)
        deviation = np.asarray(
            [np.nan if v is None else v for v in design["deviation_mm"]], dtype=np.float64
        )
        tolerance = float(design["tolerance_mm"])
        loop = design["loop"]
        loop_pos = np.asarray(loop["positions_mm"], dtype=np.float64).reshape(-1, 3)
        bridged = np.asarray(loop["bridged"], dtype=bool)
    except (KeyError, TypeError, ValueError):
        return None
    if len(outlier) != len(curve) or len(deviation) != len(curve) or len(bridged) != len(loop_pos):
        return None
    kept = np.flatnonzero(~outlier)
    a, b = kept, np.roll(kept, -1)
    joined = np.linalg.norm(curve[b] - curve[a], axis=1) <= _GAP_MM
    pairs = np.stack([a[joined], b[joined]], axis=1).reshape(-1)
    colours = deviation_colours(deviation, tolerance)
    nb = np.flatnonzero(bridged & np.roll(bridged, -1))
    bridge = np.stack([loop_pos[nb], loop_pos[(nb + 1) % len(loop_pos)]], axis=1).reshape(-1, 3)
    over = np.isfinite(deviation) & (deviation > tolerance)
    return {
        "curve": {
            "segments": _b64(curve[pairs], "<f4"),
            "colors": _b64(colours[pairs], "<f4"),
            "n_segments": len(pairs) // 2,
            "tolerance_mm": tolerance,
            "max_deviation_mm": float(np.nanmax(deviation)) if np.isfinite(deviation).any() else 0,
            "n_beyond_tolerance": int(over.sum()),
        },
        "outliers": {"positions": _b64(curve[outlier], "<f4"), "n": int(outlier.sum())},
        "bridges": {"positions": _b64(bridge, "<f4"), "n": len(nb)},
    }


class SceneError(Exception):
    """The job has no model the view can show (message shown in place of the view)."""


def path_artifact(artifacts: Sequence[Artifact]) -> Artifact | None:
    for a in artifacts:
        if a.kind == "toolpath" and a.name.lower().endswith(".json") and "path" in a.name.lower():
            return a
    return None


class SceneCache:
    """Scenes by (model hash, registration hash, path hash); thread-safe, least recently used
    dropped first."""

    def __init__(self, cfg: SceneConfig = SceneConfig()) -> None:
        self.cfg = cfg
        self._items: OrderedDict[tuple[str, ...], bytes] = OrderedDict()
        self._lock = threading.Lock()

    def get(
        self,
        store: ArtifactStore,
        job: Job,
        artifacts: Sequence[Artifact],
        registered_curve: Callable[[], list[Any] | None],
        registration_key: str,
    ) -> bytes:
        """The scene JSON (bytes); ``registered_curve`` reads the curve's points when the scene
        is built. Raises SceneError."""
        model = next(
            (a for a in artifacts if a.kind == "input" and a.name.startswith("input_model")), None
        )
        if model is None:
            raise SceneError("the job has no model artifact")
        path = path_artifact(artifacts)
        key = (model.sha256, registration_key, path.sha256 if path else "")
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        data = self._build(store, job, model, registered_curve(), path)
        with self._lock:
            self._items[key] = data
            while len(self._items) > self.cfg.cache_entries:
                self._items.popitem(last=False)
        return data

    def _build(
        self,
        store: ArtifactStore,
        job: Job,
        model_artifact: Artifact,
        registered_curve: list[Any] | None,
        path: Artifact | None,
    ) -> bytes:
        from aligner_engine.errors import AlignerInputError
        from aligner_engine.io import read_model

        # The engine's reader picks the format from the file name: give it the submitted one.
        suffix = Path(job.model_filename).suffix.lower() or ".ply"
        with tempfile.TemporaryDirectory(prefix="aligner-scene-") as tmp:
            target = Path(tmp) / f"model{suffix}"
            target.write_bytes(store.get(model_artifact.storage_key))
            try:
                model = read_model(target)
            except AlignerInputError as exc:
                raise SceneError(f"the model cannot be read: {exc}") from exc
        scene: dict[str, Any] = {
            "job_id": job.id,
            "model": _decimate(model.points, model.triangles, self.cfg),
        }
        lo = model.points.min(axis=0)
        hi = model.points.max(axis=0)
        scene["bounds"] = {"min": lo.round(3).tolist(), "max": hi.round(3).tolist()}
        curve = None
        if registered_curve:
            curve = np.asarray(registered_curve, dtype=np.float64).reshape(-1, 3)
            scene["curve"] = {"positions": _b64(curve, "<f4"), "n": len(curve)}
        if path is not None:
            try:
                data = json.loads(store.get(path.storage_key))
                parsed = path_axes(data)
            except (ValueError, KeyError, TypeError):
                data, parsed = None, None
            overlay = design_overlay(data, curve) if curve is not None else None
            if overlay is not None:
                scene["curve"].update(overlay["curve"])
                scene["outliers"] = overlay["outliers"]
                scene["bridges"] = overlay["bridges"]
            if parsed is not None:
                segments = _axis_segments(*parsed, self.cfg)
                scene["tool_axes"] = {"positions": _b64(segments, "<f4"), "n": len(segments) // 2}
                scene["path"] = {"positions": _b64(parsed[0], "<f4"), "n": len(parsed[0])}
        return json.dumps(scene, separators=(",", ":")).encode()
