"""The conventions the README promises, pinned against GTSAM's own Pose3."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from slam import geometry as G


def _xis(seed, n=20, rot_scale=1.0):
    rng = np.random.default_rng(seed)
    xi = rng.normal(size=(n, 6))
    xi[:, :3] *= rot_scale
    # include the small-angle and near-pi branches of the logarithm
    xi[0, :3] = 1e-9
    xi[1, :3] = np.array([np.pi - 1e-6, 0.0, 0.0])
    return xi


@pytest.mark.parametrize("seed", [0, 1])
def test_se3_exp_and_log_match_gtsam_pose3(seed):
    for xi in _xis(seed):
        T = G.se3_exp(xi)
        np.testing.assert_allclose(T, gtsam.Pose3.Expmap(xi).matrix(), atol=1e-9)
        np.testing.assert_allclose(G.se3_log(T), gtsam.Pose3.Logmap(gtsam.Pose3(T)),
                                   atol=1e-6)


def test_tangent_order_is_rotation_first_with_right_perturbation():
    rng = np.random.default_rng(2)
    T = G.se3_exp(rng.normal(size=6))
    xi = np.array([0.0, 0.0, 0.0, 0.1, -0.2, 0.3])  # pure translation in the body frame
    moved = T @ G.se3_exp(xi)
    expected = gtsam.Pose3(T).retract(xi).matrix()  # GTSAM's retract is the right update
    np.testing.assert_allclose(moved, expected, atol=1e-12)
    np.testing.assert_allclose(moved[:3, 3], T[:3, 3] + T[:3, :3] @ xi[3:], atol=1e-12)


def test_adjoint_matches_gtsam_and_its_defining_identity():
    rng = np.random.default_rng(3)
    for _ in range(10):
        T = G.se3_exp(rng.normal(size=6))
        np.testing.assert_allclose(G.adjoint(T), gtsam.Pose3(T).AdjointMap(), atol=1e-10)
        xi = 0.3 * rng.normal(size=6)
        np.testing.assert_allclose(G.se3_exp(G.adjoint(T) @ xi),
                                   T @ G.se3_exp(xi) @ G.se3_inv(T), atol=1e-9)


def test_inverse_transform_and_pose_distance():
    rng = np.random.default_rng(4)
    T_a_b = G.se3_exp(rng.normal(size=6))
    np.testing.assert_allclose(G.se3_inv(T_a_b), gtsam.Pose3(T_a_b).inverse().matrix(),
                               atol=1e-12)
    x_b = rng.normal(size=(5, 3))
    x_a = G.transform(T_a_b, x_b)
    np.testing.assert_allclose(x_a, [gtsam.Pose3(T_a_b).transformFrom(p) for p in x_b],
                               atol=1e-12)
    d = G.se3_exp(np.array([0.0, 0.0, 0.2, 0.3, 0.0, 0.4]))
    t, r = G.pose_distance(T_a_b, T_a_b @ d)
    assert t == pytest.approx(np.linalg.norm(d[:3, 3]))
    assert r == pytest.approx(0.2)


def test_orthonormalize_projects_onto_so3():
    rng = np.random.default_rng(5)
    T = G.se3_exp(rng.normal(size=6))
    noisy = T.copy()
    noisy[:3, :3] += 1e-4 * rng.normal(size=(3, 3))
    out = G.orthonormalize(noisy)
    np.testing.assert_allclose(out[:3, :3] @ out[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(out[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(out[:3, :3], T[:3, :3], atol=1e-3)
