"""A run's uncertainty-weighted map: keyframe pointmaps fused with the estimated poses,
and the sensor-depth reference map it is scored against (``slam.mapping`` does the fusion).

Weight of one observation. A keyframe pixel's point gets the variance its weighting scheme
gives it in tracking: ``uncertainty.weights.compute(scheme, I, f, f, residual=0)`` on the
point paired with itself. For the covariance-based schemes (``sensor``, the NIW and
Student-t readouts, ``hetero``, ...) the pair's covariance is twice the point's, so the
point's variance is half the pair's (``isotropic_variance`` of its inverse information):
metres^2, as calibrated as the predictor. ``uniform`` and ``conf`` have no variance
semantics: their variance is ``sigma0^2 / (2 w)`` (w = 1, or the confidence c), which fixes
the relative weighting (what fusion and filtering at equal kept fractions depend on) and
an arbitrary absolute scale (``sigma0``, 1 cm). Only the pixels the tracker used are fused
(the keyframe's prepared prediction: valid, hole fills masked as in tracking).

Frame of comparison: the estimated map lives in the SLAM world frame (the first keyframe);
``pose_alignment`` maps it into the ground-truth frame with the rigid transform that best
aligns the whole estimated poses (rotations and positions) with the ground truth, so the
map's accuracy includes the pose errors it was fused with. Positions alone (the ATE's
Umeyama fit) leave the rotation about the direction of travel undetermined on a short,
nearly straight path, which moved a 20-frame map by 5 cm.

Reference: the raw sensor depth of every ``every``-th frame, unprojected with the
intrinsics and placed with the ground-truth pose interpolated at the depth time stamp,
fused with equal weights in the same voxel grid.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from slam.errors import SlamError
from slam.mapping import MapConfig, MapPoints, UncertaintyMap, isotropic_variance

log = logging.getLogger(__name__)

__all__ = ["MapBuild", "fuse_keyframes", "observation_variance", "pose_alignment",
           "reference_map"]


def pose_alignment(est_t: np.ndarray, est_T: np.ndarray, gt_t: np.ndarray,
                   gt_T: np.ndarray) -> np.ndarray:
    """(4, 4) rigid ``S`` minimising ``sum ||R R_est_i - R_gt_i||_F^2`` (the chordal mean of
    ``R_gt_i R_est_i^T``, projected onto SO(3) by SVD) and then the positions' squared
    error (``t = mean(p_gt - R p_est)``), over the estimated poses with ground truth
    interpolated at their stamps (``datasets.tum.interpolate_poses``)."""
    from datasets.tum import interpolate_poses

    G, ok = interpolate_poses(gt_t, gt_T, np.asarray(est_t, dtype=np.float64))
    E = np.asarray(est_T, dtype=np.float64)[ok]
    G = G[ok]
    if len(E) < 1:
        raise SlamError("map alignment: no estimated pose has ground truth within 0.1 s")
    M = np.einsum("nij,nkj->ik", G[:, :3, :3], E[:, :3, :3])  # sum R_gt R_est^T
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    S = np.eye(4)
    S[:3, :3] = R
    S[:3, 3] = (G[:, :3, 3] - E[:, :3, 3] @ R.T).mean(0)
    return S


def observation_variance(scheme: str, fields: Mapping[str, np.ndarray],
                         options: Mapping | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(N,) isotropic variance (m^2) of N points under ``scheme`` and (N,) ok mask (module
    docstring); ``fields`` as ``Prediction.sample`` returns them."""
    from uncertainty import weights

    n = len(next(iter(fields.values())))
    res = weights.compute(scheme, np.eye(3), fields, fields, residual=np.zeros((n, 3)),
                          **dict(options or {}))
    info = np.asarray(res.info, dtype=np.float64)
    ok = np.asarray(res.valid, dtype=bool) & np.isfinite(info).all(axis=(1, 2))
    cov, inv_ok = weights.inv_sym3(np.where(ok[:, None, None], info, np.eye(3)))
    ok &= np.asarray(inv_ok, dtype=bool)
    var = 0.5 * isotropic_variance(cov)
    ok &= np.isfinite(var) & (var > 0)
    return np.where(ok, var, np.nan), ok


@dataclass(frozen=True)
class MapBuild:
    """A fused map and what it cost.

    Attributes:
        points: the extracted ``MapPoints``.
        keyframes: keyframes fused; observations: points fused.
        seconds: fusion time; nbytes: the voxel map's buffers.
    """

    points: MapPoints
    keyframes: int
    observations: int
    seconds: float
    nbytes: int


def fuse_keyframes(keyframes: Mapping[int, object], poses: Mapping[int, np.ndarray],
                   scheme: str, config: MapConfig | None = None, *,
                   options: Mapping | None = None) -> MapBuild:
    """Fuse every keyframe's tracked points (``slam.frontend.Keyframe.pred``) at its pose
    ``poses[kf_id]`` (T_w_c, e.g. the optimised keyframe poses) with ``scheme``'s weights."""
    t0 = time.perf_counter()
    grid = UncertaintyMap(config)
    n_obs = 0
    used = 0
    for kf_id, kf in keyframes.items():
        if kf_id not in poses:
            continue
        pred = kf.pred
        v, u = np.nonzero(np.asarray(pred.valid))
        if v.size == 0:
            continue
        fields = pred.sample(v, u)
        fields.pop("valid", None)
        var, ok = observation_variance(scheme, fields, options)
        pts = np.asarray(pred.points, dtype=np.float64)[v[ok], u[ok]]
        grid.integrate(np.asarray(poses[kf_id], dtype=np.float64), pts, var[ok])
        n_obs += int(ok.sum())
        used += 1
    if used == 0:
        raise SlamError("map: no keyframe with a pose and valid points to fuse")
    points = grid.extract()
    return MapBuild(points=points, keyframes=used, observations=n_obs,
                    seconds=time.perf_counter() - t0, nbytes=grid.nbytes)


def reference_map(frames: Iterable, gt_t: np.ndarray, gt_T: np.ndarray,
                  config: MapConfig | None = None, *, every: int = 10,
                  max_depth: float = 6.0) -> MapPoints:
    """Sensor depth of every ``every``-th frame fused with ground-truth poses (equal
    weights; frames without ground truth within 0.1 s are skipped)."""
    from datasets.tum import interpolate_poses

    grid = UncertaintyMap(config)
    used = 0
    for i, frame in enumerate(frames):
        if i % every:
            continue
        stamp = frame.depth_timestamp if frame.depth_timestamp is not None else frame.timestamp
        T, ok = interpolate_poses(gt_t, gt_T, np.array([stamp]))
        if not ok[0]:
            continue
        z = np.nan_to_num(np.asarray(frame.depth, dtype=np.float64), nan=0.0)
        v, u = np.nonzero((z > 0) & (z < max_depth))
        if v.size == 0:
            continue
        K = np.asarray(frame.K, dtype=np.float64)
        zz = z[v, u]
        pts = np.stack([(u - K[0, 2]) * zz / K[0, 0], (v - K[1, 2]) * zz / K[1, 1], zz], 1)
        grid.integrate(T[0], pts, np.full(zz.size, 1e-4))
        used += 1
    if used == 0:
        raise SlamError("reference map: no frame with sensor depth and a ground-truth pose")
    return grid.extract()
