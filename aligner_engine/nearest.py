"""Nearest points: on a point set (for one batch of queries, without keeping the tree) and on
segments and closed polylines."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def nearest(reference: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (k,) float64 and index (k,) int64 of the nearest of reference (n, 3) to each
    of query (k, 3).

    The tree serves this one batch only, so it is built unbalanced and without shrinking its
    nodes: half the build time of the default tree, for queries a few percent slower (the
    same answers).
    """
    tree = cKDTree(reference, balanced_tree=False, compact_nodes=False)
    distance, index = tree.query(query)
    return np.asarray(distance), np.asarray(index)


def largest_nearest_distance(reference: np.ndarray, line: np.ndarray, stride: int = 5) -> float:
    """The largest distance from a point of ``line`` (k, 3), points in order along a line, to
    the nearest of reference (n, 3): max of nearest(reference, line)[0], without measuring
    every point. Every stride-th point is measured first; a point's distance is at most that
    of the measured one nearest along the line plus the distance between them, so only the
    points where that bound exceeds the largest found are measured too (the same answer)."""
    tree = cKDTree(reference, balanced_tree=False, compact_nodes=False)
    measured = np.arange(0, len(line), stride)
    d = np.asarray(tree.query(line[measured])[0])
    largest = float(d.max())
    by = np.minimum(np.round(np.arange(len(line)) / stride).astype(np.int64), len(measured) - 1)
    bound = d[by] + np.linalg.norm(line - line[measured[by]], axis=1)
    rest = np.flatnonzero(bound > largest)
    if len(rest):
        largest = max(largest, float(np.asarray(tree.query(line[rest])[0]).max()))
    return largest


def segment_offset(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """p (..., 3) less its closest point on the segment a -> b (..., 3)."""
    ab = b - a
    t = np.einsum("...j,...j->...", p - a, ab) / np.maximum(
        np.einsum("...j,...j->...", ab, ab), 1e-12
    )
    return np.asarray(p - (a + np.clip(t, 0.0, 1.0)[..., None] * ab))


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (...,) of p (..., 3) from the segment a -> b (..., 3)."""
    return np.asarray(np.linalg.norm(segment_offset(p, a, b), axis=-1))


def distance_to_closed(query: np.ndarray, vertices: np.ndarray, candidates: int = 3) -> np.ndarray:
    """Distance (k,) of query points (k, 3) to the closed polyline through vertices (n, 3):
    the least over the segments on either side of each query's ``candidates`` nearest
    vertices. Exact where the polyline's closest segment ends at one of them: vertices spaced
    well under the distance between neighbouring stretches of the line (a scallop's flanks);
    elsewhere an overestimate."""
    m = min(candidates, len(vertices))
    tree = cKDTree(vertices, balanced_tree=False, compact_nodes=False)
    j = np.asarray(tree.query(query, k=m)[1]).reshape(len(query), m)
    n = len(vertices)
    q = query[:, None, :]
    here, before, after = vertices[j], vertices[(j - 1) % n], vertices[(j + 1) % n]
    d = np.minimum(segment_distance(q, before, here), segment_distance(q, here, after))
    return np.asarray(d.min(axis=1))
