"""Pictures a person would rather look at than read, as PNG bytes (matplotlib, Agg).

- ``registration_png``: the registered trim line on the model (top and side views).
- ``zlayers_png``: the paper's Fig. 12, mean and max distance per z layer of the search.
- ``tool_frames_png``: the paper's Fig. 21, tool frames along the path (red x, green y, blue z).
- ``joints_png``: the arm's six joints along the program with their limits shaded.

Figures are drawn on their own ``Figure`` (no pyplot global state, safe in worker threads);
PNG metadata carries no date, so the same input gives the same bytes.
"""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from aligner_engine.io import Model
from aligner_engine.search import LayerScore
from aligner_engine.toolpath.planner import ToolPath

_MAX_MODEL_POINTS = 20_000


def _png(fig: Figure) -> bytes:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata={"Software": None})
    return buf.getvalue()


def _model_sample(model: Model) -> np.ndarray:
    step = max(1, len(model.points) // _MAX_MODEL_POINTS)
    return np.asarray(model.points[::step])


def _view_frame(curve: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre and rotation (3, 3) (rows u, v, w) of the curve's principal axes, w the normal of
    the arch plane with the model's +y (occlusal in the scans) side up, so "top" looks down
    on the arch whatever the machining frame."""
    centre = curve.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((curve - centre).T))
    R = vecs[:, ::-1].T.copy()
    if R[2] @ np.array([0.0, 1.0, 0.0]) < 0:
        R[2] = -R[2]
    if np.linalg.det(R) < 0:
        R[1] = -R[1]
    return centre, R


def _equal_3d(ax: object, pts: np.ndarray) -> None:
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2
    for setter, c in zip(("set_xlim", "set_ylim", "set_zlim"), centre, strict=True):
        getattr(ax, setter)(c - half, c + half)


def registration_png(model: Model, registered_curve: np.ndarray, title: str = "") -> bytes:
    """Model points (grey) and the registered curve (red) seen from two sides.

    registered_curve : (n, 3) float64 in the model frame. The axes u, v, w are the curve's
    principal axes (w across the arch plane).
    """
    curve = np.asarray(registered_curve, dtype=np.float64)
    centre, R = _view_frame(curve)
    pts = (_model_sample(model) - centre) @ R.T
    curve = (curve - centre) @ R.T
    closed = np.vstack([curve, curve[:1]])
    fig = Figure(figsize=(11, 5.2))
    for k, (elev, azim, label) in enumerate(((90, -90, "top"), (15, -60, "oblique"))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=0.5, c="0.45", alpha=0.3, linewidths=0)
        ax.plot(closed[:, 0], closed[:, 1], closed[:, 2], color="red", lw=1.4)
        ax.view_init(elev=elev, azim=azim)
        _equal_3d(ax, pts)
        ax.set_title(label)
        ax.set_xlabel("u mm")
        ax.set_ylabel("v mm")
        ax.set_zlabel("w mm")
    fig.suptitle(title or f"registered trim line on {model.name}")
    return _png(fig)


def zlayers_png(layers: Sequence[LayerScore], title: str = "") -> bytes:
    """Mean and max distance (mm) against the z offset of each layer (paper Fig. 12).

    With no layers the figure says so (callers give the robust method's z profile instead).
    """
    fig = Figure(figsize=(7, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    if layers:
        dz = np.array([x.dz_mm for x in layers])
        order = np.argsort(dz, kind="stable")
        mean = np.array([x.mean_mm for x in layers])[order]
        mx = np.array([x.max_mm for x in layers])[order]
        ax.plot(dz[order], mean, "o-", label="mean distance")
        ax.plot(dz[order], mx, "s-", label="max distance")
        best = int(np.argmin(mean))
        ax.axvline(dz[order][best], color="0.5", ls="--", lw=0.8)
        ax.set_yscale("log")
        ax.legend()
    else:
        ax.text(0.5, 0.5, "no z layers", ha="center", va="center")
    ax.set_xlabel("z-layer offset dz (mm)")
    ax.set_ylabel("distance (mm)")
    ax.set_title(title or "z-layer scores")
    ax.grid(True, alpha=0.3)
    return _png(fig)


def tool_frames_png(toolpath: ToolPath, model: Model | None = None, n_frames: int = 60) -> bytes:
    """The loop with TCP frames drawn every few points: x red, y green, z blue (paper Fig. 21).

    Arrows are 3 mm long; the tool axis out of the surface is -z. Drawn in the loop's
    principal axes u, v, w (w across the arch plane).
    """
    fig = Figure(figsize=(8, 6.5))
    ax = fig.add_subplot(1, 1, 1, projection="3d")
    centre, Rv = _view_frame(toolpath.loop_points)
    loop = (toolpath.loop_points - centre) @ Rv.T
    if model is not None:
        pts = (_model_sample(model) - centre) @ Rv.T
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=0.6, c="0.6", alpha=0.3, linewidths=0)
    closed = np.vstack([loop, loop[:1]])
    ax.plot(closed[:, 0], closed[:, 1], closed[:, 2], color="k", lw=0.8)
    cut = np.array([k for k, kind in enumerate(toolpath.kinds) if kind == "cut"])
    pick = cut[:: max(1, len(cut) // n_frames)]
    q = toolpath.quaternions[pick]
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    # Rotation matrix columns from [w, x, y, z].
    cols = (
        np.column_stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)]),
        np.column_stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)]),
        np.column_stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)]),
    )
    p = (toolpath.positions[pick] - centre) @ Rv.T
    for col, colour in zip(cols, ("red", "green", "blue"), strict=True):
        d = col @ Rv.T
        ax.quiver(p[:, 0], p[:, 1], p[:, 2], *d.T, length=3.0, color=colour, lw=0.8)
    _equal_3d(ax, loop)
    ax.view_init(elev=35, azim=-60)
    ax.set_xlabel("u mm")
    ax.set_ylabel("v mm")
    ax.set_zlabel("w mm")
    s = toolpath.summary
    ax.set_title(
        f"tool frames: {len(toolpath)} targets, max tilt {s['max_tilt_deg']:.1f}°, "
        f"max {s['max_deg_per_mm']:.1f}°/mm"
    )
    return _png(fig)


def joints_png(
    joints_deg: np.ndarray,
    lower_deg: Sequence[float],
    upper_deg: Sequence[float],
    margin_deg: float,
    kinds: Sequence[str],
    title: str = "",
) -> bytes:
    """The six joints along the program (one panel each, target index on x), the range beyond
    the limits shaded red and the margin inside them amber: "can the arm do it" at a glance.

    joints_deg : (k, 6) in program order; kinds : the role of each target (the cut is drawn
    solid, approach / retract moves dashed).
    """
    q = np.asarray(joints_deg, dtype=np.float64)
    t = np.arange(len(q))
    cut = np.array([kd not in ("approach", "retract") for kd in kinds])
    fig = Figure(figsize=(9, 8.5))
    axes = fig.subplots(6, 1, sharex=True)
    for j, ax in enumerate(axes):
        lo, hi = float(lower_deg[j]), float(upper_deg[j])
        # The whole range, a little beyond the limits, so the distance to them is visible.
        pad = 0.08 * (hi - lo)
        y0, y1 = lo - pad, hi + pad
        ax.axhspan(y0, lo, color="#e06666", alpha=0.4, lw=0)
        ax.axhspan(hi, y1, color="#e06666", alpha=0.4, lw=0)
        ax.axhspan(lo, lo + margin_deg, color="#f6b26b", alpha=0.4, lw=0)
        ax.axhspan(hi - margin_deg, hi, color="#f6b26b", alpha=0.4, lw=0)
        ax.plot(t, np.where(cut, q[:, j], np.nan), color="k", lw=1.0)
        ax.plot(t, np.where(cut, np.nan, q[:, j]), color="k", lw=1.0, ls="--")
        ax.set_ylim(y0, y1)
        ax.set_ylabel(f"J{j + 1} °")
        ax.text(1.005, 0.5, f"{lo:g}..{hi:g}", transform=ax.transAxes, fontsize=7, va="center")
    axes[-1].set_xlabel("target (program order)")
    fig.suptitle(title or "joints along the program", fontsize=9)
    # Fixed margins: tight_layout would cost more than drawing the figure.
    fig.subplots_adjust(left=0.09, right=0.9, top=0.95, bottom=0.06, hspace=0.12)
    return _png(fig)
