"""Resampling and smoothing along a closed loop (periodic: no seam)."""

from __future__ import annotations

import numpy as np

from aligner_engine.nearest import largest_nearest_distance


def closed_arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length at each point of a closed polyline (n, 3) -> (n + 1,), the last
    entry being the total length (back to the first point)."""
    seg = np.linalg.norm(np.diff(np.vstack([points, points[:1]]), axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample_closed(points: np.ndarray, spacing_mm: float) -> np.ndarray:
    """Points (m, 3) at uniform arc length along the closed polyline points (n, 3).

    m = round(length / spacing_mm), so the real spacing is within half a step of the asked one
    and exactly uniform around the loop.
    """
    points = np.asarray(points, dtype=np.float64)
    s = closed_arc_length(points)
    m = max(8, round(s[-1] / spacing_mm))
    t = np.linspace(0.0, s[-1], m, endpoint=False)
    closed = np.vstack([points, points[:1]])
    return np.column_stack([np.interp(t, s, closed[:, k]) for k in range(3)])


def densify_closed(
    points: np.ndarray, step_mm: float, segments: np.ndarray | None = None
) -> np.ndarray:
    """The closed polyline points (n, 3) with every segment cut into pieces of at most
    step_mm: its own vertices kept (unlike resample_closed, which cuts corners), then the
    inserted ones, in order. segments : (n,) bool, keep only the segments i -> i + 1 marked."""
    a, b = points, np.roll(points, -1, axis=0)
    if segments is not None:
        a, b = a[segments], b[segments]
    length = np.linalg.norm(b - a, axis=1)
    counts = np.maximum(1, np.ceil(length / step_mm).astype(np.int64))
    seg = np.repeat(np.arange(len(a)), counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    t = (offsets / counts[seg])[:, None]
    return np.asarray(a[seg] + t * (b[seg] - a[seg]))


def periodic_window(values: np.ndarray, half: int) -> np.ndarray:
    """values (n, ...) seen through a window of 2 half + 1 samples around each sample of a
    closed loop: (n, 2 half + 1, ...), entry [i, half + k] = values[(i + k) mod n]."""
    n = len(values)
    index = (np.arange(n)[:, None] + np.arange(-half, half + 1)[None, :]) % n
    return np.asarray(values)[index]


def _gaussian(values: np.ndarray, sigma_samples: float, periodic: bool) -> np.ndarray:
    """scipy.ndimage.gaussian_filter1d along axis 0 (normalised kernel of radius 4 sigma) in
    its "wrap" (periodic) or "nearest" (edge values repeated) mode, in numpy (equal to 1e-15):
    the path stage (design, planner, robot) then imports no scipy.ndimage, 55-95 ms of every
    `aligner process` after scipy.spatial on this machine."""
    values = np.asarray(values, dtype=np.float64)
    if sigma_samples <= 0:
        return values.copy()
    half = int(4.0 * sigma_samples + 0.5)
    weights = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma_samples) ** 2)
    weights /= weights.sum()
    if periodic:
        window = periodic_window(values, half)
    else:
        n = len(values)
        index = np.clip(np.arange(n)[:, None] + np.arange(-half, half + 1)[None, :], 0, n - 1)
        window = values[index]
    return np.asarray(np.tensordot(weights, window, axes=(0, 1)))


def smooth_closed(values: np.ndarray, sigma_samples: float) -> np.ndarray:
    """Periodic Gaussian smoothing along axis 0 of values (n, d) (a closed loop)."""
    return _gaussian(values, sigma_samples, periodic=True)


def smooth_open(values: np.ndarray, sigma_samples: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 of values (n, ...) of an open sequence, its end values
    repeated beyond its ends."""
    return _gaussian(values, sigma_samples, periodic=False)


def smooth_directions(vectors: np.ndarray, sigma_samples: float) -> np.ndarray:
    """Periodic Gaussian smoothing of unit vectors (n, 3), renormalised."""
    v = smooth_closed(vectors, sigma_samples)
    return np.asarray(v / np.linalg.norm(v, axis=1, keepdims=True))


def smooth_directions_along(vectors: np.ndarray, arc: np.ndarray, sigma_mm: float) -> np.ndarray:
    """Periodic Gaussian smoothing of unit vectors (n, 3) along a closed loop by arc length
    (sigma_mm), renormalised; arc (n + 1,) is ``closed_arc_length`` of the loop. Each sample
    weighs the length of loop it stands for, so an unevenly sampled loop is smoothed as evenly
    per mm as an even one: a turn is spread over millimetres, not over samples (a per-sample
    filter leaves the same turn on a 0.1 mm step as on a 0.5 mm one)."""
    vectors = np.asarray(vectors, dtype=np.float64)
    n = len(vectors)
    if sigma_mm <= 0 or n < 3:
        return vectors.copy()
    total, s, seg = float(arc[-1]), np.asarray(arc[:-1]), np.diff(arc)
    share = 0.5 * (seg + np.roll(seg, 1))  # the length of loop each sample stands for
    shortest = max(float(seg.min()), 0.25 * total / n)  # slivers shorter than that: truncated
    half = min((n - 1) // 2, int(np.ceil(4.0 * sigma_mm / shortest)))
    index = (np.arange(n)[:, None] + np.arange(-half, half + 1)[None, :]) % n
    d = (s[index] - s[:, None] + 0.5 * total) % total - 0.5 * total  # signed, across the seam
    w = np.exp(-0.5 * (d / sigma_mm) ** 2) * share[index]
    v = np.einsum("ik,ikj->ij", w, vectors[index])
    return np.asarray(v / np.linalg.norm(v, axis=1, keepdims=True))


def polyline_deviation(points: np.ndarray, reference: np.ndarray, step_mm: float = 0.05) -> float:
    """Largest distance (mm) from the closed polyline ``points`` to the closed polyline
    ``reference`` (directed Hausdorff distance, between points every step_mm along both, their
    vertices included): how far the smoothed loop departs from the line it was given.
    Input noise or stray points the smoothing does not follow do not count."""
    dense = densify_closed(points, step_mm)
    return largest_nearest_distance(densify_closed(reference, step_mm), dense)
