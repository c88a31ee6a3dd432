"""GTSAM factors of the pose graph: a dense, uncertainty-weighted pairwise factor and its
Gaussian "between" summary.

Residual model (one edge (i, j), M matched points)::

    T_i_j = T_w_i^-1 T_w_j
    r_k   = T_i_j p_k - q_k                  (3,)  metres, frame i
    e_k   = sqrt_info_k r_k                  (3,)  whitened, dimensionless
    cost  = scale * sum_k rho(||e_k||)       rho(d) = d^2 / 2 without a kernel

Jacobians are w.r.t. right perturbations ``T_w_x <- T_w_x exp(xi)``, ``xi = [omega, v]``
(GTSAM's Pose3 chart); with ``y_k = T_i_j p_k``::

    dr_k/dxi_j = R_i_j [-[p_k]x, I]          dr_k/dxi_i = [[y_k]x, -I]

The whole edge is ONE ``gtsam.CustomFactor``: the whitening happens inside the factor,
vectorised over points, and its linearisation is compressed from 3M rows to the 13 of an
equivalent QR factor (``custom_factor``), which is all iSAM2 has to keep per edge.

Robust kernels (per point and per edge) are applied by iteratively reweighted least squares
inside the factor, exactly as ``gtsam.noiseModel.Robust`` does for a whole factor: when GTSAM
only asks for the error, the returned residual is rescaled so that ``0.5 ||out||^2`` is the
robust cost; when it linearises, residual rows and Jacobian rows are scaled by ``sqrt(w)``
with ``w = rho'(d) / d`` from the current residual, so the Gauss-Newton gradient equals the
gradient of the robust cost. A kernel on the 3M-stacked unit noise model itself would
reweight the whole edge with a single weight; per-point IRLS down-weights single bad points.
Kernels, their weights and the whitening are ``uncertainty.robust``'s (``RobustKernel``,
``robust_weight`` and ``robust_loss`` are re-exported here).

``scale`` deflates the information of the edge: per-point terms of a dense pointmap are not
independent (mean-field predictions, neighbouring pixels share their errors), so summing
them as independent is over-confident. A scale of ``1 / n_eff`` (effective-sample factor)
gives a covariance of the right size. Kernels act on the undeflated per-point distance,
which is the per-point statistical model; the deflation only multiplies the total.
"""

from __future__ import annotations

import logging

import gtsam
import numpy as np

from slam.errors import SlamError
from slam.geometry import se3_exp, se3_inv
from slam.types import Correspondences
from uncertainty.errors import UncertaintyError, UnknownNameError
from uncertainty.robust import (  # RobustKernel, robust_weight, robust_loss: re-exported
    RobustKernel,
    check_information,
    gtsam_robust,
    resolve_kernel,
    robust_loss,
    robust_weight,
    whiten,
    whiten_jacobian,
)

logger = logging.getLogger(__name__)

__all__ = [
    "RobustKernel",
    "DensePairResidual",
    "robust_weight",
    "robust_loss",
    "dense_pair_factor",
    "between_summary_factor",
    "gauss_newton_information",
    "custom_factor",
    "subsample_correspondences",
    "per_point_factors",
]


def _kernel(name: str | RobustKernel | None) -> RobustKernel | None:
    """``uncertainty.robust.resolve_kernel`` with this room's error; "none" -> None."""
    try:
        kernel = resolve_kernel(name)
    except UnknownNameError as err:
        raise SlamError(str(err)) from None
    return None if kernel is RobustKernel.NONE else kernel


def _check_corr(corr: Correspondences) -> None:
    p, q, s = corr.p_j, corr.q_i, corr.sqrt_info
    m = p.shape[0] if p.ndim == 2 else -1
    if p.shape != (m, 3) or q.shape != (m, 3) or s.shape != (m, 3, 3) or m < 1:
        raise SlamError(
            "correspondences: expected p_j (M, 3), q_i (M, 3), sqrt_info (M, 3, 3) with M >= 1, "
            f"got {p.shape}, {q.shape}, {s.shape}"
        )
    for name, a in (("p_j", p), ("q_i", q), ("sqrt_info", s)):
        if not np.all(np.isfinite(a)):
            raise SlamError(f"correspondences: {name} holds non-finite values")


def _check_positive(name: str, value: float) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0.0:
        raise SlamError(f"{name} must be a finite positive number, got {value}")
    return value


def _check_pose(name: str, T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SlamError(f"{name}: expected a finite (4, 4) rigid transform, got shape {T.shape}")
    return T


class DensePairResidual:
    """Whitened, robustly weighted point-to-point residuals of one edge (pure numpy).

    Holds float64 copies of the correspondences; the GTSAM factor calls ``evaluate``.

    Args:
        corr: p_j (M, 3) m, frame j; q_i (M, 3) m, frame i; sqrt_info (M, 3, 3) 1/m.
        robust: per-point kernel on ``d_k = ||e_k||`` or None.
        k: per-point kernel width, in whitened units (sigmas of the 3D residual).
        scale: information deflation factor (> 0) multiplying the whole cost.
        edge_robust: kernel on the edge's 6-DoF Mahalanobis distance ``d_edge`` or None.
            ``d_edge^2 = 2 (cost - cost_min)``, where ``cost_min`` is the minimum of this
            edge's cost over the relative pose, found by Gauss-Newton from ``T_i_j_ref``.
            To second order ``d_edge^2 = delta^T H delta`` with ``delta`` the relative-pose
            error and H the edge's Gauss-Newton information, i.e. the same distance that
            ``gtsam.noiseModel.Robust`` sees on a ``BetweenFactorPose3`` summary, so one k
            means the same thing for dense and between loop edges.
        edge_k: edge kernel width, sigmas of the 6-DoF distance.
        T_i_j_ref: (4, 4) measured relative pose; required with ``edge_robust``.
    """

    def __init__(
        self,
        corr: Correspondences,
        *,
        robust: str | RobustKernel | None = None,
        k: float = 3.0,
        scale: float = 1.0,
        edge_robust: str | RobustKernel | None = None,
        edge_k: float = 3.0,
        T_i_j_ref: np.ndarray | None = None,
    ) -> None:
        _check_corr(corr)
        self.p_j = np.ascontiguousarray(corr.p_j, dtype=np.float64)
        self.q_i = np.ascontiguousarray(corr.q_i, dtype=np.float64)
        self.sqrt_info = np.ascontiguousarray(corr.sqrt_info, dtype=np.float64)
        self.robust = _kernel(robust)
        self.k = _check_positive("k", k)
        self.scale = _check_positive("scale", scale)
        self.edge_robust = _kernel(edge_robust)
        self.edge_k = _check_positive("edge_k", edge_k)
        self.cost_min = 0.0
        if self.edge_robust is not None:
            if T_i_j_ref is None:
                raise SlamError("edge_robust needs T_i_j_ref, the measured relative pose")
            _, self.cost_min = self.minimise_relative(_check_pose("T_i_j_ref", T_i_j_ref))

    def __len__(self) -> int:
        return int(self.p_j.shape[0])

    @property
    def dim(self) -> int:
        """Residual dimension 3M."""
        return 3 * len(self)

    def _point_terms(self, T_i_j: np.ndarray):
        """Per-point whitened residuals e (M, 3), transformed points y (M, 3), d (M,)."""
        R, t = T_i_j[:3, :3], T_i_j[:3, 3]
        y = self.p_j @ R.T + t
        e = whiten(self.sqrt_info, y - self.q_i)
        d = np.sqrt(np.einsum("ma,ma->m", e, e))
        return e, y, d

    def cost_relative(self, T_i_j: np.ndarray) -> float:
        """Cost of the edge (without the edge kernel) at relative pose ``T_i_j`` (4, 4)."""
        _, _, d = self._point_terms(T_i_j)
        return float(self.scale * robust_loss(self.robust, d, self.k).sum())

    def jacobian_relative(self, T_i_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """IRLS-weighted residual (3M,) and Jacobian (3M, 6) w.r.t. ``T_i_j <- T_i_j exp(xi)``.

        Includes per-point weights and ``scale``, not the edge kernel.
        """
        e, _, d = self._point_terms(T_i_j)
        sw = np.sqrt(self.scale * robust_weight(self.robust, d, self.k))[:, None]
        J = self._jacobian_j(T_i_j[:3, :3])
        return (sw * e).reshape(-1), (sw[:, :, None] * J).reshape(-1, 6)

    def _jacobian_j(self, R_i_j: np.ndarray) -> np.ndarray:
        """(M, 3, 6) whitened ``sqrt_info R_i_j [-[p]x, I]`` (also d/dxi of T_i_j)."""
        SR = whiten_jacobian(self.sqrt_info, R_i_j)
        # Row a of A [p]x is cross(A[a], p), so the rows of -SR [p]x are cross(p, SR[a]).
        return np.concatenate([np.cross(self.p_j[:, None, :], SR), SR], axis=2)

    def _jacobian_i(self, y: np.ndarray) -> np.ndarray:
        """(M, 3, 6) whitened ``sqrt_info [[y]x, -I]`` with y = T_i_j p_j."""
        S = self.sqrt_info
        return np.concatenate([np.cross(S, y[:, None, :]), -S], axis=2)

    def minimise_relative(
        self, T_i_j: np.ndarray, iterations: int = 10
    ) -> tuple[np.ndarray, float]:
        """Gauss-Newton (IRLS) on the relative pose alone; returns (T_i_j (4, 4), cost)."""
        best_T, best_cost = T_i_j, self.cost_relative(T_i_j)
        T = T_i_j
        for _ in range(iterations):
            b, J = self.jacobian_relative(T)
            try:
                xi = -np.linalg.solve(J.T @ J, J.T @ b)
            except np.linalg.LinAlgError:
                break
            T = T @ se3_exp(xi)
            cost = self.cost_relative(T)
            if cost >= best_cost:
                break
            converged = best_cost - cost <= 1e-12 * max(best_cost, 1e-300)
            best_T, best_cost = T, cost
            if converged or np.linalg.norm(xi) < 1e-12:
                break
        return best_T, best_cost

    def evaluate(
        self, T_w_i: np.ndarray, T_w_j: np.ndarray, jacobians: bool
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Factor residual (3M,) and, if asked, Jacobians (3M, 6) w.r.t. T_w_i and T_w_j.

        Without Jacobians, ``0.5 ||out||^2`` equals the robust cost (what GTSAM's ``error``
        reports); with them, ``out`` and the Jacobians are the IRLS-weighted whitened
        residual and its derivative at fixed weights (what ``linearize`` needs).
        """
        T_i_j = se3_inv(T_w_i) @ T_w_j
        e, y, d = self._point_terms(T_i_j)
        w_pt = robust_weight(self.robust, d, self.k)
        rho_pt = robust_loss(self.robust, d, self.k)
        cost = float(self.scale * rho_pt.sum())
        # Edge kernel on d_edge^2 = 2 (cost - cost_min); below the minimum (measurement not
        # exactly at the optimum) the plain cost is kept: continuous, with w = 1 at d = 0.
        w_edge, total = 1.0, cost
        excess = cost - self.cost_min
        if self.edge_robust is not None and excess > 0.0:
            d_edge = np.sqrt(2.0 * excess)
            w_edge = float(robust_weight(self.edge_robust, d_edge, self.edge_k))
            total = self.cost_min + float(robust_loss(self.edge_robust, d_edge, self.edge_k))
        if not jacobians:
            d2 = d**2
            tiny = d2 <= 1e-300
            # Per point, |out_k|^2 / 2 = scale * rho(d_k); the edge kernel rescales the total.
            s = np.sqrt(2.0 * self.scale * rho_pt / np.where(tiny, 1.0, d2))
            s = np.where(tiny, np.sqrt(self.scale), s)
            if total != cost:
                s = s * (np.sqrt(total / cost) if cost > 0.0 else 0.0)
            return (s[:, None] * e).reshape(-1), None, None
        sw = np.sqrt(self.scale * w_edge * w_pt)[:, None]
        sw3 = sw[:, :, None]
        return (
            (sw * e).reshape(-1),
            (sw3 * self._jacobian_i(y)).reshape(-1, 6),
            (sw3 * self._jacobian_j(T_i_j[:3, :3])).reshape(-1, 6),
        )


def dense_pair_factor(
    key_i: int,
    key_j: int,
    corr: Correspondences,
    robust: str | RobustKernel | None = None,
    k: float = 3.0,
    scale: float = 1.0,
    *,
    edge_robust: str | RobustKernel | None = None,
    edge_k: float = 3.0,
    T_i_j_ref: np.ndarray | None = None,
    compress: bool = True,
) -> gtsam.CustomFactor:
    """One vectorised ``gtsam.CustomFactor`` on (key_i, key_j) holding all M correspondences.

    Args:
        key_i, key_j: GTSAM keys of the Pose3 values ``T_w_i``, ``T_w_j`` (camera-to-world).
        corr: p_j (M, 3) m in frame j, q_i (M, 3) m in frame i, sqrt_info (M, 3, 3) 1/m,
            residual ``r = T_i_j p_j - q_i`` with ``T_i_j = T_w_i^-1 T_w_j``.
        robust: per-point kernel "huber" | "cauchy" | None (per-point IRLS, see module doc).
        k: per-point kernel width in whitened units.
        scale: information deflation (> 0), e.g. ``1 / n_eff``.
        edge_robust, edge_k, T_i_j_ref: optional kernel on the edge's 6-DoF Mahalanobis
            distance (loop closures); see ``DensePairResidual``.
        compress: linearise to the 13-row QR equivalent (``custom_factor``).

    Returns:
        CustomFactor, compressed to 13 rows (``custom_factor``); ``error = scale * sum_k
        rho(||e_k||)`` (``0.5 scale sum ||e_k||^2`` without kernels). Only the given arrays
        are held.
    """
    residual = DensePairResidual(
        corr, robust=robust, k=k, scale=scale,
        edge_robust=edge_robust, edge_k=edge_k, T_i_j_ref=T_i_j_ref,
    )  # fmt: skip
    return custom_factor(key_i, key_j, residual, compress=compress)


#: Rows of a compressed dense factor: its two 6-DoF Jacobians and the residual.
COMPRESSED_ROWS = 13


def _square_root(A: np.ndarray) -> np.ndarray:
    """R (n, n) with ``R^T R = A^T A`` for a tall A (m, n), from the eigen decomposition of
    the n x n Gram matrix (``R = sqrt(L) V^T``; tiny negative eigenvalues of rounding are
    clipped). Any such R gives the same quadratic form; a dense edge's ``[J_i J_j e]`` has
    rank 7 at most (the two poses' Jacobians of a relative-pose residual are linearly
    dependent), so Cholesky would fail and a QR of the 3M rows costs ten times more."""
    lam, V = np.linalg.eigh(A.T @ A)
    return np.sqrt(np.clip(lam, 0.0, None))[:, None] * V.T


def custom_factor(key_i: int, key_j: int, residual: DensePairResidual, *,
                  compress: bool = True) -> gtsam.CustomFactor:
    """Wrap a ``DensePairResidual`` as a ``CustomFactor`` on (key_i, key_j).

    ``compress=False``: the factor returns the 3M whitened residuals (``Unit(3M)`` noise).
    ``compress=True`` (the backend's): the same factor in 13 rows. Where GTSAM linearises,
    the stacked ``[J_i J_j e]`` (3M, 13) is replaced by a 13 x 13 R with
    ``R^T R = [J e]^T [J e]`` (``_square_root``; e.g. the R of its QR decomposition):
    ``||J dx + e||^2 = ||R_J dx + r||^2`` for every ``dx``, so the
    linear factor (information, gradient and error) is the same, while the Gaussian factor
    iSAM2 keeps for every edge is 13 x 12 instead of 3M x 12 (0.58 MB per 2000-point edge:
    what made the backend of eight schemes in lockstep cost most of its memory). Where GTSAM
    only asks for the error, the residual is returned as its norm in the first row. Edges
    with fewer than 13 residual rows are not compressed.

    The closure holds the residual (and its arrays) for the factor's lifetime.
    """
    rows = COMPRESSED_ROWS if compress and residual.dim > COMPRESSED_ROWS else residual.dim

    def error_func(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        keys = this.keys()
        T_w_i = values.atPose3(keys[0]).matrix()
        T_w_j = values.atPose3(keys[1]).matrix()
        out, J_i, J_j = residual.evaluate(T_w_i, T_w_j, jacobians=H is not None)
        if rows == residual.dim:
            if H is not None:
                H[0], H[1] = J_i, J_j
            return out
        if H is None:
            short = np.zeros(rows)
            short[0] = np.linalg.norm(out)
            return short
        R = _square_root(np.concatenate([J_i, J_j, out[:, None]], axis=1))
        H[0], H[1] = np.ascontiguousarray(R[:, :6]), np.ascontiguousarray(R[:, 6:12])
        return np.ascontiguousarray(R[:, 12])

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(rows), [key_i, key_j], error_func)


def gauss_newton_information(
    T_i_j: np.ndarray,
    corr: Correspondences,
    scale: float = 1.0,
    robust: str | RobustKernel | None = None,
    k: float = 3.0,
) -> np.ndarray:
    """Gauss-Newton information ``J^T J`` (6, 6) of the dense residual w.r.t. ``T_i_j``.

    J is the (IRLS-weighted, scaled) whitened Jacobian w.r.t. the right perturbation
    ``T_i_j <- T_i_j exp(xi)``, xi = [omega (rad), v (m)], so the result is the information
    of a ``BetweenFactorPose3(i, j, T_i_j)`` summary of the edge, in GTSAM's tangent order.
    """
    T_i_j = _check_pose("T_i_j", T_i_j)
    res = DensePairResidual(corr, robust=robust, k=k, scale=scale)
    _, J = res.jacobian_relative(T_i_j)
    info = J.T @ J
    return 0.5 * (info + info.T)


def between_summary_factor(
    key_i: int,
    key_j: int,
    T_i_j: np.ndarray,
    info: np.ndarray,
    robust: str | RobustKernel | None = None,
    k: float = 3.0,
) -> gtsam.BetweenFactorPose3:
    """Gaussian summary of an edge: ``BetweenFactorPose3`` with information ``info``.

    Args:
        T_i_j: (4, 4) measured relative pose (frame j -> frame i).
        info: (6, 6) symmetric positive-definite information, [rotation, translation] order.
        robust, k: optional kernel on the 6-DoF whitened error (``noiseModel.Robust``).
    """
    T_i_j = _check_pose("T_i_j", T_i_j)
    try:
        info = check_information(info, shapes=((6, 6),), sym_tol=1e-8, name="info")
    except UncertaintyError as err:
        raise SlamError(str(err)) from None
    kernel = _kernel(robust)
    if kernel is not None:
        k = _check_positive("k", k)
    noise = gtsam_robust(gtsam.noiseModel.Gaussian.Information(info), kernel, k)
    return gtsam.BetweenFactorPose3(key_i, key_j, gtsam.Pose3(T_i_j), noise)


def subsample_correspondences(
    corr: Correspondences, max_points: int, seed: int | tuple[int, ...] = 0
) -> tuple[Correspondences, float]:
    """Deterministic random subsample of at most ``max_points`` correspondences.

    Returns the subsample (indices sorted, original order kept) and the factor M / n by
    which the subsample's information must be multiplied to stay an unbiased estimate of
    the full sum (1.0 when nothing is dropped). A seeded permutation rather than a stride
    avoids aliasing with the image raster the points came from.
    """
    _check_corr(corr)
    m = len(corr)
    if max_points < 1:
        raise SlamError(f"max_points must be >= 1, got {max_points}")
    if m <= max_points:
        return corr, 1.0
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(m, size=max_points, replace=False))
    sub = Correspondences(p_j=corr.p_j[idx], q_i=corr.q_i[idx], sqrt_info=corr.sqrt_info[idx])
    return sub, m / max_points


def per_point_factors(key_i: int, key_j: int, corr: Correspondences) -> list[gtsam.CustomFactor]:
    """Reference only (benchmarks, tests): one ``CustomFactor`` per correspondence.

    Built on GTSAM's own ``Pose3.between`` and ``Pose3.transformFrom`` Jacobians, so it is
    independent of the vectorised derivation. Each has a ``Unit(3)`` noise model and the
    whitened residual ``sqrt_info_k (T_i_j p_k - q_k)``; no kernels, no deflation.
    """
    _check_corr(corr)
    factors = []
    for p, q, S in zip(corr.p_j, corr.q_i, corr.sqrt_info, strict=True):
        p, q, S = p.astype(np.float64), q.astype(np.float64), S.astype(np.float64)

        def error_func(this, values, H, p=p, q=q, S=S):
            keys = this.keys()
            pose_i, pose_j = values.atPose3(keys[0]), values.atPose3(keys[1])
            if H is None:
                return S @ (pose_i.between(pose_j).transformFrom(p) - q)
            D_i = np.zeros((6, 6), order="F")
            D_j = np.zeros((6, 6), order="F")
            D_T = np.zeros((3, 6), order="F")
            T_i_j = pose_i.between(pose_j, D_i, D_j)
            y = T_i_j.transformFrom(p, D_T)
            H[0], H[1] = S @ D_T @ D_i, S @ D_T @ D_j
            return S @ (y - q)

        factors.append(
            gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3), [key_i, key_j], error_func)
        )
    return factors
