"""Nearest neighbours for one batch of queries, without keeping the tree."""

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
