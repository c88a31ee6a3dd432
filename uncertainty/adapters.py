"""Hand ``uncertainty.weights`` output to other back-ends: GTSAM noise models and MASt3R-SLAM.

- ``gtsam_noise_model``: a 3x3 (point residual) or 6x6 (pose, GTSAM tangent order
  [rotation, translation]) information matrix -> ``gtsam.noiseModel.Gaussian.Information``,
  optionally wrapped in a robust M-estimator. GTSAM is imported inside that function only,
  so importing this module stays numpy-only.
- ``mast3r_slam_weight_map``: per-match weights -> the flattened per-pixel (H*W, 1) layout
  of MASt3R-SLAM's tracker (Murai et al., CVPR 2025; ``mast3r_slam/tracker.py``). There the
  keyframe's per-pixel tensors ``Ck`` (confidence), ``valid_match_k`` (bool) and the match
  quality ``Qk = sqrt(Q_f[idx_f2k] * Q_k)`` are all (H*W, 1), indexed by the keyframe pixel
  ``v * W + u`` (row-major), and the residual's square-root information is
  ``valid * sqrt(Qk) / sigma``. A map from this function replaces ``Qk`` there.
"""

from __future__ import annotations

import logging

import numpy as np

from uncertainty.errors import UncertaintyError
from uncertainty.robust import (
    DEFAULT_K,
    RobustKernel,
    check_information,
    check_kernel_width,
    gtsam_robust,
)

logger = logging.getLogger(__name__)

#: Robust kernels and their default widths in whitened units (``uncertainty.robust.DEFAULT_K``,
#: keyed by ``RobustKernel``, a ``str``: ``ROBUST_KERNELS["huber"]`` works).
ROBUST_KERNELS: dict[RobustKernel, float] = DEFAULT_K


def gtsam_noise_model(info: np.ndarray, robust: str | None = None, k: float | None = None):
    """GTSAM noise model with the given information matrix, optionally robust.

    Args:
        info: (3, 3) or (6, 6) float, symmetric positive definite (units: inverse residual
            units squared; for a point residual m^-2; for a pose GTSAM's tangent order
            [rotation, translation]). A pair's ``WeightResult.info[k]``, or a
            ``Constraint.info``.
        robust: None, "huber" or "cauchy" (``ROBUST_KERNELS``; "none" is None); unknown
            names raise ``UnknownNameError`` listing them.
        k: kernel threshold in whitened units; default ``ROBUST_KERNELS[robust]``.

    Returns:
        ``gtsam.noiseModel.Gaussian.Information(info)``, whose ``whiten(r)`` is ``U r`` with
        U^T U = info (the ``sqrt_info`` convention); wrapped in
        ``gtsam.noiseModel.Robust`` with ``mEstimator.Huber`` / ``Cauchy`` if asked
        (``uncertainty.robust.gtsam_robust``).
    """
    info = check_information(info)
    if k is not None:
        check_kernel_width(k)
    import gtsam  # lazy: the rest of the uncertainty room is numpy-only

    return gtsam_robust(gtsam.noiseModel.Gaussian.Information(info), robust, k)


def mast3r_slam_weight_map(
    weights: np.ndarray, v: np.ndarray, u: np.ndarray, shape: tuple[int, int]
) -> np.ndarray:
    """Scatter per-match weights into MASt3R-SLAM's flattened per-pixel layout.

    Args:
        weights: (N,) float >= 0, e.g. ``WeightResult.weight`` (optionally normalised);
            non-finite or negative entries raise.
        v, u: (N,) int, keyframe pixel row and column of each match.
        shape: (H, W) of the keyframe image.

    Returns:
        (H * W, 1) float32, entry ``v * W + u`` holds that match's weight (row-major, like
        ``X.view(-1, 3)`` of an (H, W, 3) pointmap), zero at pixels without a match. If
        several matches hit one pixel (MASt3R-SLAM has at most one per keyframe pixel) the
        largest weight is kept.
    """
    H, W = (int(s) for s in shape)
    w = np.asarray(weights, dtype=np.float64)
    v = np.asarray(v)
    u = np.asarray(u)
    if w.ndim != 1 or v.shape != w.shape or u.shape != w.shape:
        raise UncertaintyError(
            f"mast3r_slam_weight_map: weights, v, u must be (N,) alike, got "
            f"{w.shape}, {v.shape}, {u.shape}"
        )
    if not (np.issubdtype(v.dtype, np.integer) and np.issubdtype(u.dtype, np.integer)):
        raise UncertaintyError("mast3r_slam_weight_map: v and u must be integer pixel indices")
    if w.size and (np.any(~np.isfinite(w)) or np.any(w < 0)):
        raise UncertaintyError("mast3r_slam_weight_map: weights must be finite and >= 0")
    inside = (v >= 0) & (v < H) & (u >= 0) & (u < W)
    if not np.all(inside):
        bad = int(np.argmin(inside))
        raise UncertaintyError(
            f"mast3r_slam_weight_map: pixel (v={int(v[bad])}, u={int(u[bad])}) outside "
            f"the image of shape {(H, W)}; {int(np.count_nonzero(~inside))} such matches"
        )
    out = np.zeros(H * W)
    np.maximum.at(out, v.astype(np.intp) * W + u.astype(np.intp), w)
    return out.astype(np.float32)[:, None]
