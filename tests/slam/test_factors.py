"""Tests of slam.factors against independent references: GTSAM's numerical derivatives,
GTSAM's own Pose3 Jacobians and M-estimators, a plain numpy loop, closed-form Kabsch."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11

from slam.errors import SlamError
from slam.factors import (
    DensePairResidual,
    between_summary_factor,
    custom_factor,
    dense_pair_factor,
    gauss_newton_information,
    per_point_factors,
    robust_weight,
    subsample_correspondences,
)
from slam.geometry import se3_exp, se3_inv, transform
from slam.types import Correspondences
from uncertainty.robust import resolve_kernel

KI, KJ = gtsam.symbol("x", 0), gtsam.symbol("x", 1)


def random_pose(rng: np.random.Generator, rot: float = 1.0, trans: float = 1.0) -> np.ndarray:
    return se3_exp(np.concatenate([rng.normal(scale=rot, size=3), rng.normal(scale=trans, size=3)]))


def random_sqrt_info(rng: np.random.Generator, m: int, sigma: float = 0.02) -> np.ndarray:
    """Upper-triangular, positive diagonal, anisotropic (1/m)."""
    S = np.triu(rng.normal(scale=0.3, size=(m, 3, 3)), 1)
    diag = rng.uniform(0.5, 2.0, size=(m, 3))
    S[:, np.arange(3), np.arange(3)] = diag
    return S / sigma


def make_corr(rng, T_i_j, m, noise=0.0, sigma=0.02, outliers=0.0):
    p_j = rng.uniform([-1.5, -1.0, 0.8], [1.5, 1.0, 4.0], size=(m, 3))
    q_i = transform(T_i_j, p_j) + rng.normal(scale=noise, size=(m, 3))
    n_out = int(round(outliers * m))
    q_i[:n_out] += rng.normal(scale=0.5, size=(n_out, 3))
    return Correspondences(p_j=p_j, q_i=q_i, sqrt_info=random_sqrt_info(rng, m, sigma))


def values_of(T_w_i, T_w_j) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(KI, gtsam.Pose3(T_w_i))
    v.insert(KJ, gtsam.Pose3(T_w_j))
    return v


def linearized(factor, T_w_i, T_w_j):
    """(A (3M, 12), e (3M,)): GTSAM's linearisation 0.5 ||A dx - b||^2 with e = -b."""
    A, b = factor.linearize(values_of(T_w_i, T_w_j)).jacobian()
    return A, -b


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def test_unknown_kernel_is_a_slam_error_and_none_means_no_kernel(rng):
    """The kernels themselves are tested against GTSAM in tests/uncertainty/test_robust.py."""
    corr = make_corr(rng, np.eye(4), 10)
    for where in ("robust", "edge_robust"):
        with pytest.raises(SlamError, match="unknown robust kernel 'tukey'; valid: cauchy, huber"):
            dense_pair_factor(KI, KJ, corr, **{where: "tukey"})
    with pytest.raises(SlamError, match="unknown robust kernel 'tukey'"):
        between_summary_factor(KI, KJ, np.eye(4), np.eye(6), robust="tukey")
    # "none" is no kernel: no edge minimisation (no T_i_j_ref needed), the plain cost.
    T_w_j = random_pose(rng, 0.01, 0.01)
    plain = dense_pair_factor(KI, KJ, corr).error(values_of(np.eye(4), T_w_j))
    named = dense_pair_factor(KI, KJ, corr, robust="none", edge_robust="none")
    assert named.error(values_of(np.eye(4), T_w_j)) == plain


@pytest.mark.parametrize("robust", [None, "huber", "cauchy"])
def test_error_is_robust_sum_of_whitened_point_residuals(rng, robust):
    T_w_i, T_w_j = random_pose(rng), random_pose(rng)
    T_i_j = np.linalg.inv(T_w_i) @ T_w_j
    corr = make_corr(rng, T_i_j @ random_pose(rng, 0.02, 0.03), 40)
    k, scale = 2.0, 0.37
    factor = dense_pair_factor(KI, KJ, corr, robust=robust, k=k, scale=scale)
    ref = {"huber": gtsam.noiseModel.mEstimator.Huber.Create(k),
           "cauchy": gtsam.noiseModel.mEstimator.Cauchy.Create(k)}.get(robust)  # fmt: skip
    expected = 0.0
    for p, q, S in zip(corr.p_j, corr.q_i, corr.sqrt_info, strict=True):
        e = S @ (T_i_j[:3, :3] @ p + T_i_j[:3, 3] - q)
        d = float(np.sqrt(e @ e))
        expected += 0.5 * d * d if ref is None else ref.loss(d)
    assert factor.dim() == 13  # compressed (see test_compressed_factor_is_the_same_quadratic)
    assert factor.error(values_of(T_w_i, T_w_j)) == pytest.approx(scale * expected, rel=1e-10)
    full = dense_pair_factor(KI, KJ, corr, robust=robust, k=k, scale=scale, compress=False)
    assert full.dim() == 3 * len(corr)
    assert full.error(values_of(T_w_i, T_w_j)) == pytest.approx(scale * expected, rel=1e-10)


@pytest.mark.parametrize(("robust", "edge_robust"), [(None, None), ("huber", "cauchy")])
def test_compressed_factor_is_the_same_quadratic(rng, robust, edge_robust):
    """The 13-row QR form has GTSAM's error, information A^T A, gradient A^T b and b^T b of
    the 3M-row factor at any linearisation point, and the same LM solution."""
    T_w_i, T_w_j = random_pose(rng), random_pose(rng)
    T_i_j = se3_inv(T_w_i) @ T_w_j
    corr = make_corr(rng, T_i_j @ random_pose(rng, 0.02, 0.03), 300, noise=0.01, outliers=0.1)
    kw = dict(robust=robust, k=2.0, scale=0.3, edge_robust=edge_robust, T_i_j_ref=T_i_j)
    full = dense_pair_factor(KI, KJ, corr, compress=False, **kw)
    small = dense_pair_factor(KI, KJ, corr, **kw)
    assert (full.dim(), small.dim()) == (900, 13)
    for dx in (np.zeros(12), rng.normal(scale=0.02, size=12)):
        Ti, Tj = T_w_i @ se3_exp(dx[:6]), T_w_j @ se3_exp(dx[6:])
        v = values_of(Ti, Tj)
        assert small.error(v) == pytest.approx(full.error(v), rel=1e-12)
        (A, b), (As, bs) = full.linearize(v).jacobian(), small.linearize(v).jacobian()
        assert As.shape == (13, 12)
        H = A.T @ A
        np.testing.assert_allclose(As.T @ As, H, rtol=0, atol=1e-9 * np.abs(H).max())
        g = A.T @ b
        np.testing.assert_allclose(As.T @ bs, g, rtol=0, atol=1e-9 * np.abs(g).max())
        assert bs @ bs == pytest.approx(b @ b, rel=1e-10)
    # One free pose against a fixed one: LM ends at the same place with either form.
    ends, start_j = [], T_w_j @ se3_exp(rng.normal(scale=0.01, size=6))
    for factor in (full, small):
        graph = gtsam.NonlinearFactorGraph()
        graph.add(factor)
        graph.add(gtsam.PriorFactorPose3(KI, gtsam.Pose3(T_w_i),
                                         gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        ends.append(gtsam.LevenbergMarquardtOptimizer(graph, values_of(T_w_i, start_j)).optimize()
                    .atPose3(KJ).matrix())
    np.testing.assert_allclose(ends[1], ends[0], atol=1e-8)


@pytest.mark.parametrize("robust", [None, "huber", "cauchy"])
def test_jacobians_match_gtsam_numerical_derivative(rng, robust):
    T_w_i, T_w_j = random_pose(rng), random_pose(rng)
    T_i_j = se3_inv(T_w_i) @ T_w_j
    corr = make_corr(rng, T_i_j @ random_pose(rng, 0.02, 0.05), 30, noise=0.01, outliers=0.2)
    scale = 0.6
    plain = DensePairResidual(corr, scale=scale)
    model = DensePairResidual(corr, robust=robust, k=1.5, scale=scale)

    def whitened(pose_i, pose_j):  # unweighted, deflated whitened residual (3M,)
        out, _, _ = plain.evaluate(pose_i.matrix(), pose_j.matrix(), jacobians=False)
        return out

    P_i, P_j = gtsam.Pose3(T_w_i), gtsam.Pose3(T_w_j)
    num_i = numericalDerivative11(lambda x: whitened(x, P_j), P_i, 1e-6)
    num_j = numericalDerivative11(lambda x: whitened(P_i, x), P_j, 1e-6)
    A, e = linearized(custom_factor(KI, KJ, model, compress=False), T_w_i, T_w_j)
    # IRLS: rows of residual and Jacobian scaled by sqrt(w_k) at the linearisation point.
    e0 = whitened(P_i, P_j).reshape(-1, 3)
    w = robust_weight(resolve_kernel(robust), np.linalg.norm(e0, axis=1) / np.sqrt(scale), 1.5)
    sw = np.repeat(np.sqrt(w), 3)[:, None]
    np.testing.assert_allclose(e, sw[:, 0] * e0.reshape(-1), rtol=1e-12, atol=1e-12)
    scale_J = np.abs(num_i).max()
    np.testing.assert_allclose(A[:, :6], sw * num_i, rtol=0, atol=1e-7 * scale_J)
    np.testing.assert_allclose(A[:, 6:], sw * num_j, rtol=0, atol=1e-7 * scale_J)
    if robust is not None:
        assert w.min() < 0.5  # the outliers were actually down-weighted


@pytest.mark.parametrize(
    ("robust", "edge_robust"),
    [(None, None), ("huber", None), ("cauchy", "cauchy"), (None, "huber")],
)
def test_irls_gradient_is_gradient_of_reported_error(rng, robust, edge_robust):
    """J^T e from linearize() equals the numerical gradient of error(): the IRLS system and
    the cost LM evaluates are consistent (as for gtsam.noiseModel.Robust)."""
    T_w_i, T_w_j = random_pose(rng), random_pose(rng)
    T_meas = se3_inv(T_w_i) @ T_w_j
    corr = make_corr(rng, T_meas, 25, noise=0.02, outliers=0.2)
    # Evaluate away from the measurement so the edge kernel is active.
    T_w_j_eval = T_w_j @ se3_exp(np.array([0.02, -0.01, 0.03, 0.05, 0.02, -0.04]))
    factor = dense_pair_factor(
        KI, KJ, corr, robust=robust, k=1.5, scale=0.8,
        edge_robust=edge_robust, edge_k=2.0, T_i_j_ref=T_meas,
    )  # fmt: skip
    A, e = linearized(factor, T_w_i, T_w_j_eval)
    P_i, P_j = gtsam.Pose3(T_w_i), gtsam.Pose3(T_w_j_eval)

    def err_i(x):
        return np.array([factor.error(values_of(x.matrix(), T_w_j_eval))])

    def err_j(x):
        return np.array([factor.error(values_of(T_w_i, x.matrix()))])

    grad = np.concatenate(
        [numericalDerivative11(err_i, P_i, 1e-6)[0], numericalDerivative11(err_j, P_j, 1e-6)[0]]
    )
    np.testing.assert_allclose(A.T @ e, grad, rtol=1e-6, atol=1e-6 * np.abs(grad).max())


def test_dense_linearisation_equals_per_point_gtsam_reference(rng):
    """Sum of one-factor-per-point (GTSAM's own between/transformFrom Jacobians) gives the
    same Gauss-Newton system and error as the vectorised factor."""
    T_w_i, T_w_j = random_pose(rng), random_pose(rng)
    corr = make_corr(rng, se3_inv(T_w_i) @ T_w_j @ random_pose(rng, 0.05, 0.05), 60)
    dense = gtsam.NonlinearFactorGraph()
    dense.add(dense_pair_factor(KI, KJ, corr))
    ref = gtsam.NonlinearFactorGraph()
    for f in per_point_factors(KI, KJ, corr):
        ref.add(f)
    v = values_of(T_w_i, T_w_j)
    order = gtsam.Ordering()
    order.push_back(KI)
    order.push_back(KJ)
    H_d, g_d = dense.linearize(v).hessian(order)
    H_r, g_r = ref.linearize(v).hessian(order)
    np.testing.assert_allclose(H_d, H_r, rtol=1e-10, atol=1e-9 * np.abs(H_r).max())
    np.testing.assert_allclose(g_d, g_r, rtol=1e-10, atol=1e-9 * np.abs(g_r).max())
    assert dense.error(v) == pytest.approx(ref.error(v), rel=1e-12)


def kabsch(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Closed-form least-squares rigid alignment q ~ R p + t (Umeyama 1991, no scale)."""
    mp, mq = p.mean(0), q.mean(0)
    U, _, Vt = np.linalg.svd((q - mq).T @ (p - mp))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    T = np.eye(4)
    T[:3, :3] = U @ D @ Vt
    T[:3, 3] = mq - T[:3, :3] @ mp
    return T


def test_isotropic_dense_optimum_matches_kabsch(rng):
    T_w_i = random_pose(rng)
    T_i_j_true = random_pose(rng, 0.3, 0.5)
    corr = make_corr(rng, T_i_j_true, 200, noise=0.02)
    corr = Correspondences(corr.p_j, corr.q_i, np.broadcast_to(np.eye(3) / 0.02, (200, 3, 3)))
    graph = gtsam.NonlinearFactorGraph()
    graph.add(
        gtsam.PriorFactorPose3(KI, gtsam.Pose3(T_w_i), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9))
    )
    graph.add(dense_pair_factor(KI, KJ, corr))
    init = values_of(T_w_i, T_w_i @ T_i_j_true @ random_pose(rng, 0.1, 0.2))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    result = gtsam.LevenbergMarquardtOptimizer(graph, init, params).optimize()
    T_i_j = se3_inv(result.atPose3(KI).matrix()) @ result.atPose3(KJ).matrix()
    T_ref = kabsch(corr.p_j, corr.q_i)
    np.testing.assert_allclose(T_i_j, T_ref, atol=1e-8)
    assert np.abs(T_ref - T_i_j_true).max() > 1e-4  # noise moved the optimum off the truth


def test_point_irls_rejects_gross_outliers(rng):
    T_i_j_true = random_pose(rng, 0.2, 0.3)
    corr = make_corr(rng, T_i_j_true, 300, noise=0.005, sigma=0.005, outliers=0.25)
    errs = {}
    for robust in (None, "huber", "cauchy"):
        res = DensePairResidual(corr, robust=robust, k=3.0)
        T, _ = res.minimise_relative(T_i_j_true @ random_pose(rng, 0.02, 0.02), 50)
        errs[robust] = np.abs(se3_inv(T_i_j_true) @ T - np.eye(4)).max()
    assert errs["cauchy"] < 2e-3 and errs["huber"] < 0.3 * errs[None]
    assert errs[None] > 5e-3


def test_gauss_newton_information_is_JtJ_of_numerical_jacobian(rng):
    T_i_j = random_pose(rng, 0.3, 0.5)
    corr = make_corr(rng, T_i_j, 50, noise=0.01)
    scale = 0.25
    res = DensePairResidual(corr, scale=scale)

    def whitened(x):
        return res.evaluate(np.eye(4), x.matrix(), jacobians=False)[0]

    J = numericalDerivative11(whitened, gtsam.Pose3(T_i_j), 1e-6)
    info = gauss_newton_information(T_i_j, corr, scale=scale)
    np.testing.assert_allclose(info, J.T @ J, rtol=1e-6, atol=1e-6 * np.abs(info).max())
    assert np.all(np.linalg.eigvalsh(info) > 0)


def test_between_summary_factor_uses_information_and_kernel(rng):
    T_i_j = random_pose(rng, 0.3, 0.5)
    corr = make_corr(rng, T_i_j, 50)
    info = gauss_newton_information(T_i_j, corr)
    f = between_summary_factor(KI, KJ, T_i_j, info)
    np.testing.assert_allclose(f.noiseModel().information(), info, rtol=1e-9)
    xi = np.array([1e-3, -2e-3, 5e-4, 2e-3, 1e-3, -1e-3])
    v = values_of(np.eye(4), T_i_j @ se3_exp(xi))
    assert f.error(v) == pytest.approx(0.5 * xi @ info @ xi, rel=1e-6)
    # Second order agreement with the dense cost it summarises (noise-free points).
    assert dense_pair_factor(KI, KJ, corr).error(v) == pytest.approx(f.error(v), rel=1e-3)
    fr = between_summary_factor(KI, KJ, T_i_j, info, robust="cauchy", k=1.0)
    d = np.sqrt(xi @ info @ xi)
    assert fr.error(v) == pytest.approx(0.5 * np.log1p(d**2), rel=1e-6)
    with pytest.raises(SlamError, match="positive definite"):
        between_summary_factor(KI, KJ, T_i_j, -np.eye(6))


def test_subsample_is_deterministic_and_unbiased(rng):
    T_i_j = random_pose(rng, 0.3, 0.5)
    corr = make_corr(rng, T_i_j, 5000)
    sub_a, f_a = subsample_correspondences(corr, 800, seed=(3, 4))
    sub_b, f_b = subsample_correspondences(corr, 800, seed=(3, 4))
    assert len(sub_a) == 800 and f_a == pytest.approx(5000 / 800) and f_a == f_b
    np.testing.assert_array_equal(sub_a.p_j, sub_b.p_j)
    full = gauss_newton_information(T_i_j, corr)
    approx = gauss_newton_information(T_i_j, sub_a, scale=f_a)
    rel = np.linalg.norm(approx - full) / np.linalg.norm(full)
    assert rel < 0.15
    assert subsample_correspondences(corr, 6000)[1] == 1.0


def test_invalid_inputs_raise_slam_error(rng):
    corr = make_corr(rng, np.eye(4), 10)
    bad = Correspondences(corr.p_j, corr.q_i[:5], corr.sqrt_info)
    with pytest.raises(SlamError, match=r"q_i \(M, 3\)"):
        dense_pair_factor(KI, KJ, bad)
    with pytest.raises(SlamError, match="scale"):
        dense_pair_factor(KI, KJ, corr, scale=0.0)
    with pytest.raises(SlamError, match="T_i_j_ref"):
        dense_pair_factor(KI, KJ, corr, edge_robust="cauchy")


def test_square_root_reproduces_the_gram_matrix_also_when_it_is_singular(rng):
    from slam.factors import _square_root

    A = rng.normal(size=(600, 13))
    singular = A.copy()
    singular[:, 6:12] = A[:, :6] @ rng.normal(size=(6, 6))  # dependent blocks, as J_i, J_j
    for M in (A, singular):
        R = _square_root(M)
        assert R.shape == (13, 13)
        np.testing.assert_allclose(R.T @ R, M.T @ M, atol=1e-9 * np.abs(M.T @ M).max())
