"""Tool frames along the loop and the free rotation about the tool axis.

Per point (paper, "Tool path generation"): e1 = tool axis (the outward surface normal, tilted
where needed), e2 = the curve tangent made orthogonal to e1, e3 = e1 × e2. Because the cutter
is rotationally symmetric the rotation about e1 is free. Tying e2 to the tangent makes the
frame turn a full revolution around the arch, i.e. the robot would spin the workpiece once
around per loop. Instead (``twist_mode="min_rotation"``) e2 is carried along the loop by
parallel transport (the rotation-minimising frame: no spin about the axis from one point to the
next), the small mismatch left after one turn of the closed loop (holonomy) is spread evenly so
the frame is continuous across the seam, and one constant angle about the axis is chosen so the
frames stay as close as possible to their mean (the workpiece turns least overall).

The RAPID tool frame (TCP frame) follows ABB's convention: z points out of the spindle into the
work, i.e. z = -e1; x = e2; y = z × x = -e3.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation


def _unit(v: np.ndarray) -> np.ndarray:
    return np.asarray(v / np.linalg.norm(v, axis=-1, keepdims=True), dtype=np.float64)


def closed_tangents(points: np.ndarray) -> np.ndarray:
    """Unit tangents (n, 3) of a closed loop by central differences."""
    return _unit(np.roll(points, -1, axis=0) - np.roll(points, 1, axis=0))


def orthogonalise(vectors: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Components of vectors (n, 3) orthogonal to unit axes (n, 3), normalised."""
    return _unit(vectors - np.einsum("ij,ij->i", vectors, axes)[:, None] * axes)


def _rotate_about(v: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues rotation of v (n, 3) about unit axis (n, 3) by angle (n,) radians."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    k_dot = np.einsum("ij,ij->i", axis, v)[:, None]
    return np.asarray(v * c + np.cross(axis, v) * s + axis * k_dot * (1 - c))


def _transport(
    x: tuple[float, float, float],
    a: tuple[float, float, float],
    b: tuple[float, float, float],
) -> tuple[float, float, float]:
    """x ⟂ a carried to be ⟂ b by the smallest rotation taking a to b:
    R = I + [v]x + [v]x² / (1 + c), v = a × b, c = a · b. Plain floats: this runs once per
    point in a loop, where numpy's per-call overhead would dominate."""
    v0, v1, v2 = a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]
    c = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    w0, w1, w2 = v1 * x[2] - v2 * x[1], v2 * x[0] - v0 * x[2], v0 * x[1] - v1 * x[0]
    k = 1.0 / (1.0 + c)
    u0, u1, u2 = v1 * w2 - v2 * w1, v2 * w0 - v0 * w2, v0 * w1 - v1 * w0
    y0, y1, y2 = x[0] + w0 + k * u0, x[1] + w1 + k * u1, x[2] + w2 + k * u2
    d = y0 * b[0] + y1 * b[1] + y2 * b[2]  # against rounding: back into the plane ⟂ b
    y0, y1, y2 = y0 - d * b[0], y1 - d * b[1], y2 - d * b[2]
    norm = math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
    return (y0 / norm, y1 / norm, y2 / norm)


def min_rotation_x_axes(axes: np.ndarray, tangents: np.ndarray, arc_mm: np.ndarray) -> np.ndarray:
    """Tool x-axes (n, 3) ⟂ axes with no spin about the axis between neighbours, closed.

    Starts from the tangent at point 0, transports around the loop, then spreads the holonomy
    angle linearly in arc length so the last frame joins the first without a jump.
    """
    a = [tuple(v) for v in axes.tolist()]
    x0 = orthogonalise(tangents[:1], axes[:1])[0]
    xs = [(float(x0[0]), float(x0[1]), float(x0[2]))]
    for i in range(1, len(a)):
        xs.append(_transport(xs[-1], a[i - 1], a[i]))
    x = np.array(xs)
    back = np.array(_transport(xs[-1], a[-1], a[0]))  # x[0] as the loop brings it back
    holonomy = np.arctan2(np.dot(np.cross(back, x[0]), axes[0]), np.dot(back, x[0]))
    total = arc_mm[-1]
    return _rotate_about(x, axes, holonomy * arc_mm[:-1] / total)


def best_twist_offset(axes: np.ndarray, x_axes: np.ndarray, steps: int = 72) -> np.ndarray:
    """x_axes rotated by the one angle ψ about their own axes that keeps the frames closest to
    their chordal mean (maximises |Σ R_i(ψ)|_F over ``steps`` angles); returns (n, 3).

    With y = a × x, rotating by ψ gives x' = x cosψ + y sinψ and y' = y cosψ - x sinψ, so
    Σ R_i(ψ) = cosψ·A + sinψ·B + C with A, B, C sums computed once.
    """
    y_axes = np.cross(axes, x_axes)
    zeros = np.zeros_like(axes)
    A = np.stack([x_axes, y_axes, zeros], axis=2).sum(axis=0)
    B = np.stack([y_axes, -x_axes, zeros], axis=2).sum(axis=0)
    C = np.stack([zeros, zeros, axes], axis=2).sum(axis=0)
    psi = np.linspace(0.0, 2 * np.pi, steps, endpoint=False)
    total = (
        np.cos(psi)[:, None, None] * A + np.sin(psi)[:, None, None] * B + C[None, :, :]
    )  # (steps, 3, 3)
    best = psi[int(np.argmax(np.linalg.norm(total, axis=(1, 2))))]
    return np.asarray(x_axes * np.cos(best) + y_axes * np.sin(best))


def tcp_rotations(axes: np.ndarray, x_axes: np.ndarray) -> np.ndarray:
    """RAPID TCP frame rotations (n, 3, 3) in model coordinates: columns x = e2, y = -e3,
    z = -e1 (into the work)."""
    z = -axes
    y = np.cross(z, x_axes)
    return np.stack([x_axes, y, z], axis=2)


def rotations_to_quaternions(R: np.ndarray) -> np.ndarray:
    """Quaternions (n, 4) [w, x, y, z] of rotations (n, 3, 3), normalised, consecutive ones in
    the same hemisphere (q and -q are the same rotation; no sign flips along the path)."""
    xyzw = Rotation.from_matrix(R).as_quat()
    q = np.column_stack([xyzw[:, 3], xyzw[:, :3]])
    # Each quaternion keeps the sign of the one before it (q0 with w >= 0): it flips where
    # it turned against its predecessor as given, so the signs are a running product.
    sign = np.ones(len(q))
    if len(q):
        sign[0] = -1.0 if q[0, 0] < 0 else 1.0
        sign[1:] = np.where(np.einsum("ij,ij->i", q[1:], q[:-1]) < 0, -1.0, 1.0)
    q *= np.cumprod(sign)[:, None]
    return np.asarray(q / np.linalg.norm(q, axis=1, keepdims=True))


def turn_angles_deg(R: np.ndarray) -> np.ndarray:
    """Angle (deg) of the relative rotation between consecutive frames R (n, 3, 3) -> (n - 1,):
    how far the robot turns the workpiece (or the tool) from one target to the next."""
    rel = np.einsum("nji,njk->nik", R[:-1], R[1:])
    return np.asarray(np.rad2deg(Rotation.from_matrix(rel).magnitude()))


def axis_angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles (deg) between unit vectors a (n, 3) and b (n, 3)."""
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    return np.asarray(np.rad2deg(np.arctan2(cross, np.einsum("ij,ij->i", a, b))))
