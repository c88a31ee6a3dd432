"""Data that travels inside the ``slam`` room (frontend -> backend)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Correspondences:
    """Matched points of an edge (i, j), enough for the backend to re-linearise a dense factor.

    Attributes:
        p_j: (M, 3) float64, metres, points in camera frame j.
        q_i: (M, 3) float64, metres, the matched points in camera frame i.
        sqrt_info: (M, 3, 3) float64 upper-triangular square-root information (1/m) of the
            point-to-point residual ``r = T_i_j p_j - q_i``: ``info = sqrt_info^T sqrt_info``;
            whitened residual ``e = sqrt_info @ r``.
    """

    p_j: np.ndarray
    q_i: np.ndarray
    sqrt_info: np.ndarray

    def __len__(self) -> int:
        return int(self.p_j.shape[0])


@dataclass(frozen=True)
class Constraint:
    """A relative-pose measurement between keyframes (or frames) i and j.

    Attributes:
        i, j: keyframe ids; ``T_i_j`` maps points of frame j into frame i.
        T_i_j: (4, 4) float64 estimated relative pose.
        info: (6, 6) float64 information of ``T_i_j`` in GTSAM's tangent order
            [rotation, translation], right perturbation (``T_i_j <- T_i_j exp(xi)``).
        corr: correspondences for a dense factor, or None (then only ``info`` is used).
        kind: "odometry" or "loop".
        inlier_fraction: fraction of associated points kept as inliers (tracking quality).
        deflate: whether the backend deflates ``info`` by ``BackendConfig.info_scale``
            (True for measured edges, a sum over correlated points; False for a stated
            prior such as the motion-model edge that bridges a tracking loss).
    """

    i: int
    j: int
    T_i_j: np.ndarray
    info: np.ndarray
    corr: Correspondences | None = None
    kind: str = "odometry"
    inlier_fraction: float = 1.0
    deflate: bool = True
