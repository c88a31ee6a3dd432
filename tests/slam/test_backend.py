"""Tests of slam.backend: loop closure, iSAM2 relinearisation vs batch LM, dense vs between
summary, marginal covariances, robust loop edges, errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from slam.backend import BackendConfig, FactorKind, PoseGraph
from slam.errors import ConfigNameError, SlamError
from slam.factors import DensePairResidual, gauss_newton_information
from slam.geometry import pose_distance, se3_exp, se3_inv, so3_exp, transform
from slam.types import Constraint, Correspondences
from uncertainty.robust import RobustKernel

# Undeflated edges (info_scale 1, the backend's default before it became the calibrated
# 0.034): the covariance checks compare with gauss_newton_information of all points, and the
# deflation tests replace info_scale relative to 1.
PLAIN = BackendConfig(loop_robust=None, point_robust=None, info_scale=1.0)


def circle_poses(n: int, radius: float = 1.5, arc_deg: float = 330.0) -> list[np.ndarray]:
    """Camera-to-world poses on a horizontal arc, cameras looking at the centre."""
    poses = []
    for theta in np.deg2rad(np.linspace(0.0, arc_deg, n)):
        T = np.eye(4)
        T[:3, :3] = so3_exp(np.array([0.0, -theta, 0.0]))
        T[:3, 3] = T[:3, :3] @ np.array([0.0, 0.1 * np.sin(3 * theta), -radius])
        poses.append(T)
    return poses


def edge(rng, i, j, T_i_j_meas, m=300, sigma=0.01, noise=0.0, kind="odometry"):
    """Constraint whose correspondences are consistent with ``T_i_j_meas`` (plus noise)."""
    p_j = rng.uniform([-1.0, -0.8, 1.0], [1.0, 0.8, 3.0], size=(m, 3))
    q_i = transform(T_i_j_meas, p_j) + rng.normal(scale=noise, size=(m, 3))
    # Anisotropic: depth (z) three times less certain than x, y.
    S = np.broadcast_to(np.diag([1.0, 1.0, 1.0 / 3.0]) / sigma, (m, 3, 3)).copy()
    corr = Correspondences(p_j=p_j, q_i=q_i, sqrt_info=S)
    info = gauss_newton_information(T_i_j_meas, corr)
    return Constraint(i=i, j=j, T_i_j=T_i_j_meas, info=info, corr=corr, kind=kind)


def perturb(rng, T, rot, trans):
    xi = np.concatenate([rng.normal(scale=rot, size=3), rng.normal(scale=trans, size=3)])
    return T @ se3_exp(xi)


def build(config, init, constraints, update_each=True):
    graph = PoseGraph(config)
    for kf, T in enumerate(init):
        graph.add_keyframe(kf, T)
        for c in constraints:
            if max(c.i, c.j) == kf:
                graph.add_constraint(c)
        if update_each:
            graph.update()
    return graph


def chained(T0, constraints):
    """Dead reckoning from odometry constraints (i, i+1) in order."""
    poses = [T0]
    for c in constraints:
        if c.kind == "odometry":
            poses.append(poses[-1] @ c.T_i_j)
    return poses


def rms_error(poses, truth):
    errs = [pose_distance(p, t)[0] for p, t in zip(poses, truth, strict=True)]
    return float(np.sqrt(np.mean(np.square(errs))))


def max_pose_error(poses, truth):
    return max(pose_distance(poses[k], truth[k])[0] for k in range(len(truth)))


@pytest.mark.parametrize(
    ("config", "closes"),
    [
        (PLAIN, True),
        # Deflated to the odometry's real error (~1e-3 of the per-point sum), the Cauchy loop
        # kernel accepts the correct loop ...
        (BackendConfig(info_scale=1e-3), True),
        # ... while with the independent-points information the same loop looks like a
        # 100-sigma outlier and is rejected: why info_scale exists (TRUST3R.md).
        (BackendConfig(info_scale=1.0), False),
    ],
)
def test_loop_closure_reduces_end_point_drift(config, closes):
    rng = np.random.default_rng(1)
    truth = circle_poses(10)
    odo = [
        edge(rng, k, k + 1, perturb(rng, se3_inv(truth[k]) @ truth[k + 1], 0.01, 0.02))
        for k in range(9)
    ]
    loop = edge(rng, 9, 0, se3_inv(truth[9]) @ truth[0], kind="loop")
    init = chained(truth[0], odo)
    graph = build(config, init, [*odo, loop])
    poses = graph.finalize()
    drift_odo = pose_distance(init[9], truth[9])[0]
    drift_opt = pose_distance(poses[9], truth[9])[0]
    assert graph.num_keyframes == 10 and graph.num_loop_closures == 1
    assert drift_odo > 0.2
    np.testing.assert_allclose(poses[0], truth[0], atol=1e-5)  # gauge prior holds
    if closes:
        assert drift_opt < 0.25 * drift_odo
        assert rms_error(list(poses.values()), truth) < rms_error(init, truth)
    else:
        assert drift_opt > 0.9 * drift_odo


def _isam_vs_batch(threshold, skip=1, update_each=True, updates=8, extra=None):
    rng = np.random.default_rng(2)
    truth = circle_poses(6, arc_deg=200.0)
    cons = [edge(rng, k, k + 1, se3_inv(truth[k]) @ truth[k + 1], m=200) for k in range(5)]
    cons.append(edge(rng, 5, 0, se3_inv(truth[5]) @ truth[0], m=200, kind="loop"))
    init = [truth[0]] + [perturb(rng, T, 0.15, 0.2) for T in truth[1:]]
    config = dataclasses.replace(PLAIN, isam_relinearize_threshold=threshold, relinearize_skip=skip)
    incremental = build(config, init, cons, update_each=update_each)
    for _ in range(updates):
        incremental.update(extra_iterations=extra)
    batch = build(config, init, cons, update_each=False)
    batch.optimize_batch()
    return incremental.poses(), batch.poses(), truth


def test_isam2_relinearises_dense_factor_and_matches_batch_lm():
    inc, bat, truth = _isam_vs_batch(threshold=PLAIN.isam_relinearize_threshold)
    for kf in bat:
        np.testing.assert_allclose(bat[kf], truth[kf], atol=1e-6)  # noise-free: LM finds truth
        np.testing.assert_allclose(inc[kf], bat[kf], atol=1e-7)


def test_isam2_without_relinearisation_does_not_match():
    """Negative control: a threshold nobody reaches freezes the first linearisation."""
    inc, bat, _ = _isam_vs_batch(threshold=1e6)
    assert max(np.abs(inc[kf] - bat[kf]).max() for kf in bat) > 1e-3


@pytest.mark.parametrize(("skip", "matches"), [(1, True), (10, False)])
def test_relinearize_skip_reaches_isam2(skip, matches):
    """All factors at once, then 6 single iSAM2 steps: with relinearizeSkip=1 each step is a
    Gauss-Newton iteration; with GTSAM's default 10 none of them relinearises."""
    inc, bat, _ = _isam_vs_batch(0.01, skip=skip, update_each=False, updates=6, extra=0)
    gap = max(np.abs(inc[kf] - bat[kf]).max() for kf in bat)
    assert (gap < 1e-6) if matches else (gap > 1e-3)


def test_between_summary_agrees_with_dense_when_info_is_gauss_newton_hessian():
    rng = np.random.default_rng(3)
    truth = circle_poses(6, arc_deg=250.0)
    cons = []
    pairs = [(k, k + 1, "odometry") for k in range(5)] + [(5, 0, "loop"), (4, 1, "loop")]
    for i, j, kind in pairs:
        c = edge(rng, i, j, se3_inv(truth[i]) @ truth[j], m=150, noise=0.01, kind=kind)
        # Summary = the edge's own optimum and its Gauss-Newton Hessian there.
        T_opt, _ = DensePairResidual(c.corr).minimise_relative(c.T_i_j, 20)
        info = gauss_newton_information(T_opt, c.corr)
        cons.append(dataclasses.replace(c, T_i_j=T_opt, info=info))
    init = chained(truth[0], cons)
    dense = build(PLAIN, init, cons, update_each=False)
    dense.optimize_batch()
    between = build(dataclasses.replace(PLAIN, factor="between"), init, cons, update_each=False)
    between.optimize_batch()
    iso = [dataclasses.replace(c, info=np.eye(6) * np.trace(c.info) / 6) for c in cons]
    wrong = build(dataclasses.replace(PLAIN, factor="between"), init, iso, update_each=False)
    wrong.optimize_batch()
    d_between = max_pose_error(list(between.poses().values()), list(dense.poses().values()))
    d_wrong = max_pose_error(list(wrong.poses().values()), list(dense.poses().values()))
    assert d_between < 1e-5
    assert d_between < 0.05 * d_wrong
    for kf in (2, 4):
        cov_d, cov_b = dense.marginal_covariance(kf), between.marginal_covariance(kf)
        np.testing.assert_allclose(cov_b, cov_d, rtol=1e-3, atol=1e-3 * np.abs(cov_d).max())


def test_marginal_covariance_spd_shrinks_with_points_and_deflation():
    rng = np.random.default_rng(4)
    T_i_j = se3_exp(np.array([0.05, -0.1, 0.02, 0.2, 0.0, 0.05]))
    covs = {}
    edges = {m: edge(rng, 0, 1, T_i_j, m=m) for m in (100, 1000)}
    for m, scale in ((100, 1.0), (1000, 1.0), (1000, 0.1)):
        c = edges[m]
        graph = PoseGraph(dataclasses.replace(PLAIN, info_scale=scale))
        graph.add_keyframe(0, np.eye(4))
        graph.add_keyframe(1, T_i_j)
        graph.add_constraint(c)
        graph.update()
        cov = graph.marginal_covariance(1)
        # Relative edges carry no absolute information: keyframe 0 keeps its prior.
        np.testing.assert_allclose(
            graph.marginal_covariance(0), np.eye(6) * 1e-12, rtol=1e-6, atol=1e-20
        )
        assert np.allclose(cov, cov.T, rtol=1e-9, atol=1e-18)
        assert np.all(np.linalg.eigvalsh(cov) > 0)
        # With the first pose fixed, the second's covariance is the inverse edge information
        # (the between transform is expressed in frame 1 = tangent of T_w_1 here).
        expected = np.linalg.inv(scale * gauss_newton_information(T_i_j, c.corr))
        np.testing.assert_allclose(cov, expected, rtol=1e-3, atol=1e-3 * np.abs(expected).max())
        covs[(m, scale)] = cov
    diff = covs[(100, 1.0)] - covs[(1000, 1.0)]
    assert np.all(np.linalg.eigvalsh(diff) > 0)  # Loewner order: more points, smaller cov
    ratio = np.trace(covs[(100, 1.0)]) / np.trace(covs[(1000, 1.0)])
    assert 5.0 < ratio < 20.0
    np.testing.assert_allclose(covs[(1000, 0.1)], 10 * covs[(1000, 1.0)], rtol=1e-4)


@pytest.mark.parametrize("scale", [1.0, 0.034])
def test_undeflated_prior_edge_keeps_its_stated_information(scale):
    """A stated prior (the motion-model edge over a tracking loss) is not a sum over
    correlated points: ``deflate=False`` keeps its information whatever info_scale is."""
    T_i_j = se3_exp(np.array([0.02, 0.01, -0.03, 0.1, 0.0, 0.0]))
    info = np.diag([1 / 0.05**2] * 3 + [1 / 0.05**2] * 3)
    graph = PoseGraph(dataclasses.replace(PLAIN, info_scale=scale))
    graph.add_keyframe(0, np.eye(4))
    graph.add_keyframe(1, T_i_j)
    graph.add_constraint(Constraint(i=0, j=1, T_i_j=T_i_j, info=info, corr=None,
                                    deflate=False))
    graph.update()
    np.testing.assert_allclose(graph.marginal_covariance(1), np.linalg.inv(info), rtol=1e-6,
                               atol=1e-12)
    deflated = PoseGraph(dataclasses.replace(PLAIN, info_scale=0.25))
    deflated.add_keyframe(0, np.eye(4))
    deflated.add_keyframe(1, T_i_j)
    deflated.add_constraint(Constraint(i=0, j=1, T_i_j=T_i_j, info=info, corr=None))
    deflated.update()
    np.testing.assert_allclose(deflated.marginal_covariance(1), 4 * np.linalg.inv(info),
                               rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("factor", ["dense", "between"])
def test_cauchy_loop_edge_suppresses_wrong_loop_closure(factor):
    rng = np.random.default_rng(5)
    truth = circle_poses(8, arc_deg=300.0)
    odo = [edge(rng, k, k + 1, se3_inv(truth[k]) @ truth[k + 1], m=200) for k in range(7)]
    good = edge(rng, 7, 0, se3_inv(truth[7]) @ truth[0], m=200, kind="loop")
    T_bad = se3_inv(truth[7]) @ truth[0] @ se3_exp(np.array([0.0, 0.3, 0.0, 0.4, 0.1, 0.3]))
    bad = edge(rng, 6, 1, T_bad, m=200, kind="loop")
    init = chained(truth[0], odo)
    errors = {}
    for robust in (None, "cauchy"):
        config = BackendConfig(factor=factor, loop_robust=robust, point_robust=None)
        graph = build(config, init, [*odo, good, bad])
        errors[robust] = max_pose_error(list(graph.finalize().values()), truth)
    assert errors[None] > 0.05  # a Gaussian loop edge is pulled away
    assert errors["cauchy"] < 1e-3


def test_memory_bounded_by_max_points_per_edge():
    rng = np.random.default_rng(6)
    T_i_j = se3_exp(np.array([0.0, 0.1, 0.0, 0.3, 0.0, 0.0]))
    graph = PoseGraph(dataclasses.replace(PLAIN, max_points_per_edge=500))
    graph.add_keyframe(0, np.eye(4))
    graph.add_keyframe(1, T_i_j)
    c = edge(rng, 0, 1, T_i_j, m=5000)
    graph.add_constraint(c)
    assert graph.stored_points == 500
    graph.update()
    # Information of the subsample is rescaled by M / n: covariance ~ that of all points.
    full = np.linalg.inv(gauss_newton_information(T_i_j, c.corr))
    cov = graph.marginal_covariance(1)
    assert 0.8 < np.trace(cov) / np.trace(full) < 1.25


def test_loop_candidates_by_pose_proximity():
    graph = PoseGraph(PLAIN)
    for kf, T in enumerate(circle_poses(12, arc_deg=360.0 * 11 / 12)):
        graph.add_keyframe(10 * kf, T)
    # Keyframe 110 sits 30 deg before keyframe 0 on the circle (0.78 m away).
    assert graph.loop_candidates(110, max_dist_m=1.0, max_angle_deg=35.0, min_gap=3) == [0]
    assert graph.loop_candidates(110, max_dist_m=1.0, max_angle_deg=25.0, min_gap=3) == []
    near = graph.loop_candidates(50, max_dist_m=1.0, max_angle_deg=35.0, min_gap=1)
    assert sorted(near) == [40, 60]


def test_errors_are_slam_errors():
    graph = PoseGraph(PLAIN)
    graph.add_keyframe(0, np.eye(4))
    with pytest.raises(SlamError, match="keyframe 0 already"):
        graph.add_keyframe(0, np.eye(4))
    c = Constraint(i=0, j=3, T_i_j=np.eye(4), info=np.eye(6))
    with pytest.raises(SlamError, match="keyframe 3 is not in the pose graph"):
        graph.add_constraint(c)
    graph.add_keyframe(1, np.eye(4))
    with pytest.raises(SlamError, match="unknown kind 'odo'"):
        graph.add_constraint(dataclasses.replace(c, j=1, kind="odo"))
    with pytest.raises(SlamError, match=r"constraint \(0, 1\): info"):
        graph.add_constraint(dataclasses.replace(c, j=1, info=np.zeros((6, 6))))
    # One point constrains 3 of 6 DoF: GTSAM's indeterminant system surfaces as SlamError.
    one = edge(np.random.default_rng(0), 0, 1, np.eye(4), m=1)
    graph.add_constraint(one)
    with pytest.raises(SlamError, match="iSAM2 update failed"):
        graph.update()
    with pytest.raises(SlamError, match="valid: \\('dense', 'between'\\)"):
        BackendConfig(factor="sparse")
    with pytest.raises(SlamError, match="valid: 'huber', 'cauchy'"):
        BackendConfig(loop_robust="tukey")


def test_string_options_become_enums_and_none_has_one_spelling():
    cfg = BackendConfig(factor="between", loop_robust="huber", point_robust="none")
    assert cfg.factor is FactorKind.BETWEEN and cfg.factor == "between"
    assert cfg.loop_robust is RobustKernel.HUBER and cfg.point_robust is None
    assert dataclasses.replace(cfg, factor="dense").factor is FactorKind.DENSE
    with pytest.raises(ConfigNameError, match=r"^BackendConfig.point_robust: unknown 'l2'; "
                                              r"valid: 'huber', 'cauchy', 'none' or None$"):
        BackendConfig(point_robust="l2")


def test_defaults_are_the_calibrated_values_the_pipeline_runs_with():
    cfg = BackendConfig()
    assert cfg.info_scale == 0.034 and cfg.point_robust is None
    assert cfg.lm_relative_error_tol == 1e-6 and cfg.lm_max_iterations == 30
    assert cfg.loop_robust is RobustKernel.CAUCHY and cfg.factor is FactorKind.DENSE
