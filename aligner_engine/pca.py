"""PCA frames of point clouds (the paper's eq. 1-7) and the four initial states.

A PCA frame is a 4x4 transform ``T_cloud_pca``: its rotation columns are the principal axes
(largest variance first) made right-handed (third axis = first x second, as the paper does),
its translation is the centroid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aligner_engine.errors import AlignerInputError
from aligner_engine.se3 import invert_T, make_T, rot_x, rot_y, rot_z


@dataclass(frozen=True)
class PcaFrame:
    """Principal frame of a cloud.

    T_cloud_pca : (4, 4) float64, maps PCA-frame coordinates into the cloud's frame.
    eigenvalues : (3,) float64, variances along the axes, descending.
    """

    T_cloud_pca: np.ndarray
    eigenvalues: np.ndarray

    @property
    def axes(self) -> np.ndarray:
        """(3, 3) float64, columns are the x, y, z principal axes."""
        return self.T_cloud_pca[:3, :3]

    @property
    def centroid(self) -> np.ndarray:
        """(3,) float64."""
        return self.T_cloud_pca[:3, 3]


def pca_frame(points: np.ndarray) -> PcaFrame:
    """Covariance (eq. 1-2) and its SVD (eq. 3); U's columns are the axes, made right-handed.

    points : (n, 3) float64, n >= 3.
    """
    points = np.asarray(points, dtype=np.float64)
    centroid = points.mean(axis=0)
    centered = points - centroid
    covariance = centered.T @ centered / (len(points) - 1)
    U, S, _ = np.linalg.svd(covariance)
    axes = U.copy()
    # The paper replaces the third column by first x second so both frames are right-handed.
    axes[:, 2] = np.cross(axes[:, 0], axes[:, 1])
    return PcaFrame(T_cloud_pca=make_T(axes, centroid), eigenvalues=S)


def check_distinct_axes(frame: PcaFrame, source: str, min_gap: float, all_axes: bool) -> None:
    """Raise AlignerInputError when PCA axes cannot be told apart.

    ``min_gap`` is the smallest relative gap (l_i - l_i+1) / l_i between successive
    eigenvalues. With ``all_axes`` False only the third (occlusal) axis must be distinct.
    """
    l1, l2, l3 = (float(v) for v in frame.eigenvalues)
    if l1 <= 0.0 or l2 <= 1e-12 * l1:
        raise AlignerInputError(source, "points are collinear or identical (PCA is degenerate)")
    if (l2 - l3) / l2 < min_gap:
        raise AlignerInputError(
            source,
            f"PCA second and third axes cannot be told apart (variances {l2:.4g} and {l3:.4g} mm²)",
        )
    if all_axes and (l1 - l2) / l1 < min_gap:
        raise AlignerInputError(
            source,
            f"PCA first and second axes cannot be told apart (variances {l1:.4g} and {l2:.4g} mm²)",
        )


def initial_states(curve_frame: PcaFrame, model_frame: PcaFrame) -> dict[str, np.ndarray]:
    """The paper's four initial states (eq. 8-10), as ``T_model_curve`` (4, 4) each.

    ``aligned`` maps the curve's PCA frame onto the model's; the others add a 180° rotation
    about the (model-aligned) frame's x, y or z axis.
    """
    T_pca_curve = invert_T(curve_frame.T_cloud_pca)
    flips = {
        "aligned": np.eye(3),
        "rot_x": rot_x(180.0),
        "rot_y": rot_y(180.0),
        "rot_z": rot_z(180.0),
    }
    return {
        name: model_frame.T_cloud_pca @ make_T(R, np.zeros(3)) @ T_pca_curve
        for name, R in flips.items()
    }
