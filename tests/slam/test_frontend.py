"""Frontend: weighted projective ICP against known synthetic motion, Jacobians, outliers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from datasets.tum import TumSequence, interpolate_poses
from slam.errors import ConfigNameError
from slam.frontend import (
    FrontendConfig,
    HoleFills,
    SparseMode,
    Tracker,
    compute_normals,
    normals_at,
)
from slam.geometry import pose_distance, se3_exp, se3_inv, skew, transform
from uncertainty.errors import UnknownNameError
from uncertainty.prediction import Prediction
from uncertainty.predictors import make_predictor
from uncertainty.robust import RobustKernel


def _pair_setup(folder, k):
    seq = TumSequence(folder)
    P, ok = interpolate_poses(*seq.groundtruth, seq.depth_timestamps)
    assert ok.all()
    a, b = seq[0], seq[k]
    return a, b, se3_inv(P[0]) @ P[k]


@pytest.mark.parametrize("scheme", ["uniform", "sensor"])
@pytest.mark.parametrize("k", [2, 4, 6])
def test_recovers_known_motion_noise_free(synthetic_clean, scheme, k):
    a, b, T_gt = _pair_setup(synthetic_clean, k)
    pred = make_predictor("sensor")
    tracker = Tracker(FrontendConfig(scheme=scheme))
    kf = tracker.make_keyframe(0, 0, a.timestamp, a.rgb, pred.predict(a), a.K)
    res = tracker.track(kf, pred.predict(b), b.rgb, np.eye(4))  # from identity: no prior
    dt, dr = pose_distance(T_gt, res.T_i_j)
    motion_t, motion_r = pose_distance(np.eye(4), T_gt)
    assert motion_t > 0.02 and np.degrees(motion_r) > 1.0  # a motion worth recovering
    assert res.ok
    # From identity the basin is limited by the ORB/PnP initialiser (~0.2 deg here).
    assert dt < 5e-3 and np.degrees(dr) < 0.35, (dt, np.degrees(dr))
    # From a nearby start: the optimum of projective association at 320x240 (the nearest-pixel
    # pairing leaves a bias of a few millimetres even on noise-free depth).
    near = T_gt @ se3_exp(np.r_[0.005, -0.005, 0.005, 0.01, 0.0, -0.01])
    res = tracker.align(kf, pred.predict(b), None, near)
    dt, dr = pose_distance(T_gt, res.T_i_j)
    assert dt < 4e-3 and np.degrees(dr) < 0.15, (dt, np.degrees(dr))


@pytest.mark.parametrize("scheme, near_bound_m", [("uniform", 1e-2), ("sensor", 4e-3)])
def test_recovers_known_motion_with_sensor_noise(synthetic_small, scheme, near_bound_m):
    a, b, T_gt = _pair_setup(synthetic_small, 4)
    pred = make_predictor("sensor")
    tracker = Tracker(FrontendConfig(scheme=scheme))
    kf = tracker.make_keyframe(0, 0, a.timestamp, a.rgb, pred.predict(a), a.K)
    motion_t, motion_r = pose_distance(np.eye(4), T_gt)  # 5.5 cm, 1.7 deg
    res = tracker.track(kf, pred.predict(b), b.rgb, np.eye(4))
    dt, dr = pose_distance(T_gt, res.T_i_j)
    assert res.ok
    # From identity the ORB/PnP initialiser's basin decides (OpenCV-version dependent).
    assert dt < 0.5 * motion_t and dr < 0.5 * motion_r, (dt, np.degrees(dr))
    # The dense optimum from a nearby start: the noise-model weighting is the more accurate.
    near = T_gt @ se3_exp(np.r_[0.005, -0.005, 0.005, 0.01, 0.0, -0.01])
    res_near = tracker.align(kf, pred.predict(b), None, near)
    dt, dr = pose_distance(T_gt, res_near.T_i_j)
    assert dt < near_bound_m and np.degrees(dr) < 0.2, (dt, np.degrees(dr))
    # The returned information is the Gauss-Newton Hessian: symmetric positive definite.
    assert np.allclose(res.info, res.info.T)
    assert np.linalg.eigvalsh(res.info).min() > 0
    assert res.corr is not None and len(res.corr) == res.n_inliers


def test_point_jacobian_matches_central_differences():
    """d r / d xi = R [-[p]x, I] for r = T exp(xi) p - q with GTSAM's [omega, v] order."""
    rng = np.random.default_rng(0)
    T = se3_exp(rng.normal(size=6) * 0.3)
    p = rng.normal(size=3)
    J = np.hstack([-T[:3, :3] @ skew(p), T[:3, :3]])
    eps = 1e-6
    J_num = np.zeros((3, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        J_num[:, k] = (transform(T @ se3_exp(d), p) - transform(T @ se3_exp(-d), p)) / (2 * eps)
    np.testing.assert_allclose(J, J_num, atol=1e-8)


def test_normals_at_samples_equal_dense_normals(synthetic_small):
    seq = TumSequence(synthetic_small)
    pred = make_predictor("sensor").predict(seq[0])
    dense = compute_normals(pred.points, pred.valid)
    rng = np.random.default_rng(1)
    v, u = rng.integers(0, 240, 500), rng.integers(0, 320, 500)
    np.testing.assert_allclose(normals_at(pred.points, pred.valid, v, u), dense[v, u], atol=1e-5)
    defined = pred.valid & (np.abs(dense).sum(-1) > 0)
    n = dense[defined]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-5)
    # Oriented towards the camera.
    assert (np.einsum("ni,ni->n", n, pred.points[defined]) <= 0).all()


def _with_niw(pred: Prediction, kappa: np.ndarray, sigma: float = 0.01) -> Prediction:
    H, W = pred.valid.shape
    L = np.zeros((H, W, 3, 3), np.float32)
    L[..., 0, 0] = L[..., 1, 1] = L[..., 2, 2] = sigma
    return dataclasses.replace(pred, kappa=kappa.astype(np.float32),
                               nu=np.full((H, W), 8.0, np.float32), L=L, source="test")


def test_uncertainty_aware_scheme_beats_uniform_with_injected_outliers(synthetic_clean):
    """30% of frame j's points carry a systematic +3% depth error (a few cm along the viewing
    ray, like a biased depth predictor) that the prediction flags with
    low evidence (small kappa: high epistemic variance). Uniform weighting absorbs the bias
    into the pose; the NIW schemes down-weight exactly those points."""
    a, b, T_gt = _pair_setup(synthetic_clean, 3)
    sensor = make_predictor("sensor")
    pa, pb = sensor.predict(a), sensor.predict(b)
    rng = np.random.default_rng(3)
    bad = rng.random(pb.valid.shape) < 0.3
    points = pb.points.copy()
    points[bad] *= np.float32(1.03)
    kappa_b = np.where(bad, 1e-3, 1e3)
    pb = _with_niw(dataclasses.replace(pb, points=points), kappa_b)
    pa = _with_niw(pa, np.full(pa.valid.shape, 1e3))
    pb_clean = _with_niw(sensor.predict(b), np.full(pb.valid.shape, 1e3))

    def error(scheme, pred_j):
        tracker = Tracker(FrontendConfig(scheme=scheme, robust="none", sparse="off"))
        kf = tracker.make_keyframe(0, 0, a.timestamp, a.rgb, pa, a.K)
        res = tracker.track(kf, pred_j, b.rgb, T_gt @ se3_exp(np.r_[0.01, 0, 0, 0.01, 0, 0]))
        return pose_distance(T_gt, res.T_i_j)[0]

    clean = error("uniform", pb_clean)  # projective association's own bias at 320x240
    errors = {scheme: error(scheme, pb) for scheme in ("uniform", "niw_epi", "niw_full")}
    # The bias really hurts uniform weighting ...
    assert errors["uniform"] > 1.5 * clean, (clean, errors)
    # ... and the NIW schemes, which down-weight exactly those points, stay at the clean
    # data's accuracy.
    assert errors["niw_epi"] < 1.2 * clean + 2e-4, (clean, errors)
    assert errors["niw_full"] < 1.2 * clean + 2e-4, (clean, errors)


def test_unknown_scheme_lists_valid_names():
    with pytest.raises(UnknownNameError, match="valid:.*niw_epi.*uniform"):
        Tracker(FrontendConfig(scheme="no_such_scheme"))


def test_points_rejected_by_the_scheme_leave_consistent_correspondences(synthetic_clean):
    """Points whose weights are invalid (here non-finite NIW parameters) are dropped from the
    system and from the correspondences handed to the backend, which stay aligned."""
    a, b, T_gt = _pair_setup(synthetic_clean, 2)
    sensor = make_predictor("sensor")
    pa = _with_niw(sensor.predict(a), np.full((240, 320), 1e3))
    kappa_b = np.full((240, 320), 1e3)
    kappa_b[np.random.default_rng(0).random((240, 320)) < 0.2] = np.nan
    pb = _with_niw(sensor.predict(b), kappa_b)
    tracker = Tracker(FrontendConfig(scheme="niw_full", sparse="off"))
    kf = tracker.make_keyframe(0, 0, a.timestamp, a.rgb, pa, a.K)
    res = tracker.track(kf, pb, b.rgb, T_gt)
    corr = res.corr
    assert len(corr.p_j) == len(corr.q_i) == len(corr.sqrt_info) == res.n_inliers
    # q_i are keyframe points: T_i_j p_j lands on them up to the alignment residual.
    r = transform(res.T_i_j, corr.p_j) - corr.q_i
    assert np.sqrt(np.mean(np.sum(r**2, axis=1))) < 0.02
    assert pose_distance(T_gt, res.T_i_j)[0] < 5e-3


def test_hole_fills_are_masked_for_tracking_unless_asked_for():
    H, W = 6, 8
    pts = np.ones((H, W, 3), np.float32)
    valid = np.ones((H, W), bool)
    measured = valid.copy()
    measured[2:4, 2:5] = False  # hole-filled pixels: predicted, not measured
    pred = Prediction(points=pts, valid=valid, measured=measured)
    masked = Tracker(FrontendConfig()).prepare(pred)
    assert np.array_equal(masked.valid, measured) and masked.points is pred.points
    assert Tracker(FrontendConfig(hole_fills="use")).prepare(pred) is pred
    # A source that does not say what it measured is used as it is.
    plain = Prediction(points=pts, valid=valid)
    assert Tracker(FrontendConfig()).prepare(plain) is plain
    with pytest.raises(UnknownNameError, match="hole_fills"):
        Tracker(FrontendConfig(hole_fills="fill"))


def test_information_is_normalised_to_the_shared_scale(synthetic_clean):
    """Schemes that differ only by a constant factor track identically: only the relative
    weighting of a scheme reaches the solver (and the backend)."""
    a, b, T_gt = _pair_setup(synthetic_clean, 2)
    sensor = make_predictor("sensor")
    pa, pb = sensor.predict(a), sensor.predict(b)
    out = {}
    for sigma0 in (0.002, 0.05):
        tracker = Tracker(FrontendConfig(scheme="uniform", sparse="off",
                                         scheme_options=(("sigma0", sigma0),)))
        kf = tracker.make_keyframe(0, 0, a.timestamp, a.rgb, pa, a.K)
        out[sigma0] = tracker.track(kf, pb, b.rgb, np.eye(4))
    np.testing.assert_allclose(out[0.002].T_i_j, out[0.05].T_i_j, atol=1e-12)
    np.testing.assert_allclose(out[0.002].info, out[0.05].info, rtol=1e-9)


def test_string_options_become_enums_that_compare_equal_to_the_strings():
    cfg = FrontendConfig(robust="cauchy", sparse="off", hole_fills="use")
    assert cfg.robust is RobustKernel.CAUCHY and cfg.robust == "cauchy"
    assert cfg.sparse is SparseMode.OFF and cfg.hole_fills is HoleFills.USE
    assert FrontendConfig().robust is RobustKernel.HUBER  # the default is a member too
    assert dataclasses.replace(cfg, robust="none").robust is RobustKernel.NONE
    assert cfg == FrontendConfig(robust=RobustKernel.CAUCHY, sparse=SparseMode.OFF,
                                 hole_fills=HoleFills.USE)
    with pytest.raises(ConfigNameError, match=r"^FrontendConfig.robust: unknown 'Huber'; "
                                              r"valid: \('huber', 'cauchy', 'none'\)$"):
        FrontendConfig(robust="Huber")
    with pytest.raises(ConfigNameError, match=r"^FrontendConfig.sparse: unknown False"):
        FrontendConfig(sparse=False)


def test_linearise_is_associate_weigh_solve_with_the_gradient_of_the_weighted_cost(
        synthetic_clean):
    """``_linearise`` = ``_associate`` -> ``_weigh`` -> ``_solve``: its b is the gradient of
    0.5 sum r^T W r at fixed pairs and weights (central differences), xi the damped GN step."""
    a, b, T_gt = _pair_setup(synthetic_clean, 2)
    sensor = make_predictor("sensor")
    pa, pb = sensor.predict(a), sensor.predict(b)
    tracker = Tracker(FrontendConfig(sparse="off"))
    kf = tracker.make_keyframe(0, 0, a.timestamp, a.rgb, pa, a.K)
    level = tracker.config.levels[-1]
    T = T_gt @ se3_exp(np.r_[0.002, -0.001, 0.001, 0.005, 0.0, -0.003])
    samples = tracker._samples(pb, None, level)
    pairs = tracker._associate(kf, samples, T, level)
    weighed = tracker._weigh(kf, samples, pairs, T[:3, :3])
    system = tracker._linearise(kf, pb, None, T, level, keep_corr=True, samples=samples)
    assert 6 <= system.n_inliers == len(weighed.p) <= len(pairs.idx)
    assert system.inlier_fraction == system.n_inliers / len(samples.p)
    q = weighed.y - weighed.r

    def cost(xi):
        r = transform(T @ se3_exp(xi), weighed.p) - q
        return 0.5 * np.einsum("ma,mab,mb->", r, weighed.info, r)

    eps = 1e-6
    grad = np.array([(cost(eps * d) - cost(-eps * d)) / (2 * eps) for d in np.eye(6)])
    np.testing.assert_allclose(system.b, grad, rtol=1e-5, atol=1e-6 * np.abs(grad).max())
    np.testing.assert_allclose(system.xi, -np.linalg.solve(system.H + 1e-9 * np.eye(6),
                                                           system.b), rtol=1e-12)
    np.testing.assert_array_equal(system.corr.q_i, q)
    S = system.corr.sqrt_info
    np.testing.assert_allclose(np.swapaxes(S, 1, 2) @ S, weighed.info, rtol=1e-9,
                               atol=1e-9 * np.abs(weighed.info).max())
    with pytest.raises(dataclasses.FrozenInstanceError):
        system.H = None
