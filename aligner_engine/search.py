"""Pose searches: the paper's z-layer search, and the robust global in-plane search.

Both work from the PCA alignment (:mod:`aligner_engine.pca`). The paper's search translates
the curve along the model's PCA z axis and runs ICP from every layer. The robust search scores
every in-plane rotation (full circle, both z signs) and offset around the PCA pose with a
distance field of the model, and returns the best few distinct hypotheses as ICP starts.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from aligner_engine.config import PaperConfig, SearchConfig
from aligner_engine.distance_field import DistanceField
from aligner_engine.icp import PointTarget, icp_point_to_point
from aligner_engine.se3 import apply_T, make_T, rot_x, rot_z

Progress = Callable[[str, float], None]
_ROTATIONS_PER_GATHER = 8


@dataclass(frozen=True)
class LayerScore:
    """One z layer of the paper's search: start offset, ICP result scores, iterations used."""

    dz_mm: float
    mean_mm: float
    max_mm: float
    iterations: int


@dataclass(frozen=True)
class LayerSearchResult:
    """Best pose of a z-layer search and the whole per-layer table."""

    T_model_curve: np.ndarray
    best_dz_mm: float
    layers: tuple[LayerScore, ...]
    poses: tuple[np.ndarray, ...]  # (4, 4) ICP result of each layer, same order as layers


def z_layer_offsets(config: PaperConfig) -> np.ndarray:
    """-range..+range in steps, (k,) float64 (61 layers with the paper's 7.5 / 0.25 mm)."""
    count = round(2 * config.z_range_mm / config.z_step_mm)
    return np.linspace(-config.z_range_mm, config.z_range_mm, count + 1)


def z_layer_search(
    target: PointTarget,
    curve: np.ndarray,
    T_state: np.ndarray,
    z_axis: np.ndarray,
    config: PaperConfig,
    convergence_mm: float,
    progress: Progress | None = None,
) -> LayerSearchResult:
    """The paper's improved ICP (eq. 11): ICP from the state translated by dz along z_axis.

    curve : (n, 3) curve frame; T_state : (4, 4) initial T_model_curve; z_axis : (3,) unit,
    the model's least-variance PCA axis. Layers are ranked by mean nearest distance.
    """
    layers: list[LayerScore] = []
    poses: list[np.ndarray] = []
    offsets = z_layer_offsets(config)
    for i, dz in enumerate(offsets):
        T_start = make_T(np.eye(3), dz * z_axis) @ T_state
        result = icp_point_to_point(
            target, curve, T_start, config.layer_icp_iterations, convergence_mm
        )
        layers.append(LayerScore(float(dz), result.mean_mm, result.max_mm, result.iterations))
        poses.append(result.T_model_curve)
        if progress is not None:
            progress("z_layers", (i + 1) / len(offsets))
    best = int(np.argmin([layer.mean_mm for layer in layers]))
    return LayerSearchResult(poses[best], layers[best].dz_mm, tuple(layers), tuple(poses))


@dataclass(frozen=True)
class Hypothesis:
    """A coarse pose in the model's PCA frame: rotation angle about z, z sign, offset.

    T_model_curve : (4, 4) the pose it stands for; score_mm : truncated mean distance.
    """

    angle_deg: float
    flipped: bool
    offset_mm: np.ndarray
    score_mm: float
    T_model_curve: np.ndarray


def global_search(
    field: DistanceField,
    curve_in_pca: np.ndarray,
    T_model_mpca: np.ndarray,
    T_cpca_curve: np.ndarray,
    config: SearchConfig,
    progress: Progress | None = None,
) -> list[Hypothesis]:
    """Score every in-plane rotation, z sign and offset; return the best distinct ones.

    field : distance field of the model in the model's PCA frame.
    curve_in_pca : (m, 3) scoring points of the curve in the curve's PCA frame (centred).
    T_model_mpca : (4, 4) model PCA frame -> model; T_cpca_curve : (4, 4) curve -> curve PCA.
    Returns up to ``config.n_starts`` hypotheses, best first.
    """
    step_vox = max(1, round(config.offset_step_mm / field.voxel_mm))
    z_step_vox = max(1, round(config.z_step_mm / field.voxel_mm))
    n_xy = round(config.offset_range_mm / (step_vox * field.voxel_mm))
    n_z = round(config.z_range_mm / (z_step_vox * field.voxel_mm))
    shifts_xy = np.arange(-n_xy, n_xy + 1, dtype=np.int64) * step_vox
    shifts_z = np.arange(-n_z, n_z + 1, dtype=np.int64) * z_step_vox
    angles = np.arange(0.0, 360.0, config.angle_step_deg)
    flips = (False, True) if config.both_z_signs else (False,)
    rotations = [(a, f) for f in flips for a in angles]
    windows = field.windows((shifts_xy, shifts_xy, shifts_z), config.truncation_mm)
    R_all = np.array([rot_z(a) @ (rot_x(180.0) if f else np.eye(3)) for a, f in rotations])
    scores = np.empty((len(rotations), len(shifts_xy), len(shifts_xy), len(shifts_z)))
    # A few rotations per gather: fewer calls, while the gathered block stays in cache.
    for i in range(0, len(rotations), _ROTATIONS_PER_GATHER):
        chunk = R_all[i : i + _ROTATIONS_PER_GATHER]
        scores[i : i + len(chunk)] = windows.mean_at(curve_in_pca @ np.swapaxes(chunk, 1, 2))
        if progress is not None:
            progress("search", (i + len(chunk)) / len(rotations))
    chosen: list[Hypothesis] = []
    for flat in _best_first(scores.ravel()):
        r, ix, iy, iz = np.unravel_index(flat, scores.shape)
        angle, flipped = rotations[r]
        # A shift of whole voxels moves every scoring point by the same vector.
        offset = np.array([shifts_xy[ix], shifts_xy[iy], shifts_z[iz]], float) * field.voxel_mm
        if any(_close(angle, flipped, offset, h, config) for h in chosen):
            continue
        T = T_model_mpca @ make_T(R_all[r], offset) @ T_cpca_curve
        chosen.append(Hypothesis(float(angle), flipped, offset, float(scores.flat[flat]), T))
        if len(chosen) >= config.n_starts:
            break
    return chosen


def _best_first(scores: np.ndarray, head: int = 1024) -> Iterator[int]:
    """Every index of scores (k,), lowest score first: the best ``head`` sorted first (a full
    sort of a search's scores costs more than the rest of its bookkeeping), the rest only if
    the caller reads past them, which it rarely does."""
    if len(scores) <= head:
        yield from np.argsort(scores, kind="stable").tolist()
        return
    best = np.argpartition(scores, head)[:head]
    best = best[np.lexsort((best, scores[best]))]
    yield from best.tolist()
    rest = np.ones(len(scores), dtype=bool)
    rest[best] = False
    others = np.flatnonzero(rest)
    yield from others[np.argsort(scores[others], kind="stable")].tolist()


def _close(angle: float, flipped: bool, offset: np.ndarray, h: Hypothesis, c: SearchConfig) -> bool:
    if flipped != h.flipped:
        return False
    d_angle = abs((angle - h.angle_deg + 180.0) % 360.0 - 180.0)
    return d_angle < c.start_separation_deg and bool(
        np.linalg.norm(offset - h.offset_mm) < c.start_separation_mm
    )


def max_nearest_distance(
    target: PointTarget, curve: np.ndarray, T_model_curve: np.ndarray
) -> float:
    """Max over curve points (n, 3) of the nearest model-point distance under T (the paper's L)."""
    distances, _ = target.nearest(apply_T(T_model_curve, curve))
    return float(distances.max())
