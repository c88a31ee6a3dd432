"""Rigid-body conventions of the project (numpy, float64). Tests pin them.

- Camera frames are OpenCV: x right, y down, z forward.
- ``T_a_b`` (4, 4) maps points from frame b into frame a: ``x_a = R_a_b x_b + t_a_b``.
  ``T_w_c`` is camera-to-world.
- Tangent vectors follow GTSAM's Pose3: ``xi = [omega (3), v (3)]`` (rotation first) with
  right perturbation ``T <- T @ exp(xi)``; every 6x6 covariance/information uses that order.
"""

from __future__ import annotations

import numpy as np

from datasets.camera import unproject  # noqa: F401  (camera geometry lives with the camera)


def skew(w: np.ndarray) -> np.ndarray:
    """(*, 3) -> (*, 3, 3) cross-product matrices, ``skew(a) @ b == cross(a, b)``."""
    w = np.asarray(w, dtype=np.float64)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def so3_exp(omega: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: (3,) axis-angle (rad) -> (3, 3) rotation."""
    omega = np.asarray(omega, dtype=np.float64)
    theta = float(np.linalg.norm(omega))
    W = skew(omega)
    if theta < 1e-8:
        return np.eye(3) + W + 0.5 * W @ W
    return np.eye(3) + np.sin(theta) / theta * W + (1 - np.cos(theta)) / theta**2 * W @ W


def so3_log(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) axis-angle (rad), robust near 0 and pi."""
    R = np.asarray(R, dtype=np.float64)
    cos_t = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos_t))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return 0.5 * w
    if np.pi - theta < 1e-4:
        # Near pi: axis from the symmetric part, sign from the antisymmetric part.
        B = (R + np.eye(3)) / 2.0
        axis = np.sqrt(np.clip(np.diag(B), 0.0, None))
        k = int(np.argmax(axis))
        axis = B[k] / max(axis[k], 1e-12)
        axis /= np.linalg.norm(axis)
        if np.dot(axis, w) < 0:
            axis = -axis
        return theta * axis
    return theta / (2.0 * np.sin(theta)) * w


def _left_jacobian(omega: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(omega))
    W = skew(omega)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * W + W @ W / 6.0
    return (
        np.eye(3)
        + (1 - np.cos(theta)) / theta**2 * W
        + (theta - np.sin(theta)) / theta**3 * W @ W
    )


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """(6,) [omega, v] -> (4, 4), matching ``gtsam.Pose3.Expmap``."""
    xi = np.asarray(xi, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = so3_exp(xi[:3])
    T[:3, 3] = _left_jacobian(xi[:3]) @ xi[3:]
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """(4, 4) -> (6,) [omega, v], inverse of ``se3_exp``."""
    T = np.asarray(T, dtype=np.float64)
    omega = so3_log(T[:3, :3])
    v = np.linalg.solve(_left_jacobian(omega), T[:3, 3])
    return np.concatenate([omega, v])


def se3_inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform without a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def transform(T_a_b: np.ndarray, x_b: np.ndarray) -> np.ndarray:
    """Apply (4, 4) ``T_a_b`` to points (*, 3) in frame b; returns (*, 3) in frame a."""
    x_b = np.asarray(x_b)
    return x_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def adjoint(T: np.ndarray) -> np.ndarray:
    """(6, 6) adjoint of ``T`` in GTSAM's [omega, v] order: exp(Ad_T xi) = T exp(xi) T^-1."""
    R, t = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, 3:] = R
    Ad[3:, :3] = skew(t) @ R
    return Ad


def pose_distance(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation metres, rotation radians) between two poses."""
    D = se3_inv(T_a) @ T_b
    return float(np.linalg.norm(D[:3, 3])), float(np.linalg.norm(so3_log(D[:3, :3])))


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """Project the rotation block of a (4, 4) pose onto SO(3) (SVD), removing the drift that
    products of many rigid transforms accumulate in floating point."""
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    T[:3, :3] = R
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T
