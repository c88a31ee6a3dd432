"""Robust kernels and whitening: the one place both are defined (numpy; GTSAM on demand).

The frontend's tracker (IRLS on the Mahalanobis norm of each pair), the dense factors of the
backend (per-point and per-edge IRLS inside a ``CustomFactor``) and the GTSAM noise-model
adapters all use these definitions, so one kernel name and one width mean the same thing in
each of them.

Whitening (``slam.types.Correspondences``): a residual ``r`` (3,) m with information
``info = sqrt_info^T sqrt_info`` (m^-2) is whitened to ``e = sqrt_info r`` (dimensionless),
``||e||^2 = r^T info r``; a Jacobian ``dr_dxi`` to ``sqrt_info dr_dxi``.

Kernels, on a whitened distance ``d >= 0`` with width ``k`` (same units as d), as defined in
GTSAM's ``noiseModel::mEstimator`` (Zhang, "Parameter estimation techniques: a tutorial with
application to conic fitting", 1997, table 1)::

    huber   rho(d) = d^2 / 2            (d <= k)     w(d) = 1
                   = k d - k^2 / 2      (d > k)           = k / d
    cauchy  rho(d) = k^2 / 2 log(1 + (d / k)^2)       w(d) = 1 / (1 + (d / k)^2)
    none    rho(d) = d^2 / 2                          w(d) = 1

``w(d) = rho'(d) / d`` is the IRLS weight: scaling residual and Jacobian rows by ``sqrt(w)``
makes the Gauss-Newton gradient equal the gradient of ``sum rho``.
"""

from __future__ import annotations

import enum
import logging

import numpy as np

from uncertainty.errors import UncertaintyError, UnknownNameError
from uncertainty.weights import sqrt_information

logger = logging.getLogger(__name__)

__all__ = [
    "RobustKernel",
    "DEFAULT_K",
    "resolve_kernel",
    "robust_weight",
    "robust_loss",
    "check_kernel_width",
    "gtsam_mestimator",
    "gtsam_robust",
    "check_information",
    "sqrt_information",
    "whiten",
    "whiten_jacobian",
    "information_norm",
]


class RobustKernel(enum.StrEnum):
    """M-estimators on a whitened distance (GTSAM's ``mEstimator`` definitions).

    ``NONE`` is plain least squares; where a kernel is optional, ``None`` means the same.
    """

    HUBER = "huber"
    CAUCHY = "cauchy"
    NONE = "none"


#: Default widths in whitened units (sigmas): the usual 95 %-efficiency constants under
#: Gaussian noise (Huber 1.345, Cauchy 2.3849; Zhang 1997).
DEFAULT_K: dict[RobustKernel, float] = {RobustKernel.HUBER: 1.345, RobustKernel.CAUCHY: 2.3849}


def resolve_kernel(name: str | RobustKernel | None) -> RobustKernel | None:
    """A kernel name (any case) or ``RobustKernel`` -> ``RobustKernel``; None stays None.

    Raises ``UnknownNameError`` listing the valid names for anything else.
    """
    if name is None or isinstance(name, RobustKernel):
        return name
    try:
        return RobustKernel(str(name).lower())
    except ValueError:
        raise UnknownNameError("robust kernel", name, [k.value for k in RobustKernel]) from None


def _is_plain(kernel: RobustKernel | None) -> bool:
    return kernel is None or kernel is RobustKernel.NONE


def robust_weight(kernel: RobustKernel | None, d: np.ndarray, k: float) -> np.ndarray:
    """IRLS weight ``w(d) = rho'(d) / d`` of distances ``d >= 0`` (any shape), width ``k > 0``.

    Same values as ``gtsam.noiseModel.mEstimator.{Huber, Cauchy}.weight``; ones for
    ``None`` / ``NONE``. float64, the shape of ``d``.
    """
    d = np.asarray(d, dtype=np.float64)
    if _is_plain(kernel):
        return np.ones_like(d)
    if kernel is RobustKernel.HUBER:
        return np.where(d <= k, 1.0, k / np.maximum(d, k))
    return 1.0 / (1.0 + (d / k) ** 2)


def robust_loss(kernel: RobustKernel | None, d: np.ndarray, k: float) -> np.ndarray:
    """Robust cost ``rho(d)``, ``rho(d) ~ d^2 / 2`` near 0 (GTSAM's ``mEstimator.loss``).

    ``d >= 0`` any shape, width ``k > 0``; float64, the shape of ``d``.
    """
    d = np.asarray(d, dtype=np.float64)
    if _is_plain(kernel):
        return 0.5 * d**2
    if kernel is RobustKernel.HUBER:
        return np.where(d <= k, 0.5 * d**2, k * d - 0.5 * k**2)
    return 0.5 * k**2 * np.log1p((d / k) ** 2)


def check_kernel_width(k: float) -> float:
    """``k`` as a float if it is a finite real number > 0, else ``UncertaintyError``."""
    if isinstance(k, bool) or not isinstance(k, (int, float, np.integer, np.floating)) or not (
            np.isfinite(k) and k > 0):
        raise UncertaintyError(f"robust kernel width k: must be finite and > 0, got {k!r}")
    return float(k)


def gtsam_mestimator(kernel: str | RobustKernel, k: float | None = None):
    """``gtsam.noiseModel.mEstimator.Huber`` / ``Cauchy`` of width ``k`` (whitened units).

    ``k=None`` takes ``DEFAULT_K``. A plain kernel (``"none"``) has no M-estimator and
    raises ``UncertaintyError``; use ``gtsam_robust``, which leaves the model as it is.
    GTSAM is imported here only, so importing this module stays numpy-only.
    """
    kernel = resolve_kernel(kernel)
    if _is_plain(kernel):
        raise UncertaintyError(f"robust kernel {kernel!r} has no GTSAM M-estimator")
    width = check_kernel_width(DEFAULT_K[kernel] if k is None else k)
    import gtsam  # lazy: see the docstring

    cls = {RobustKernel.HUBER: gtsam.noiseModel.mEstimator.Huber,
           RobustKernel.CAUCHY: gtsam.noiseModel.mEstimator.Cauchy}[kernel]
    return cls.Create(width)


def gtsam_robust(noise, kernel: str | RobustKernel | None, k: float | None = None):
    """``noise`` wrapped in ``gtsam.noiseModel.Robust`` with ``gtsam_mestimator(kernel, k)``;
    ``noise`` itself for ``None`` / ``"none"``.

    The robust model's ``whiten(r)`` and ``WhitenSystem(A, b)`` are the base model's scaled
    by ``sqrt(w(||e||))``, ``e`` the base-whitened residual (GTSAM's IRLS), with the weight
    ``robust_weight`` computes; ``noise()`` is the base model.
    """
    kernel = resolve_kernel(kernel)
    if _is_plain(kernel):
        return noise
    import gtsam  # lazy: see gtsam_mestimator

    return gtsam.noiseModel.Robust.Create(gtsam_mestimator(kernel, k), noise)


def check_information(info: np.ndarray, shapes: tuple[tuple[int, int], ...] = ((3, 3), (6, 6)),
                      sym_tol: float = 1e-9, name: str = "information") -> np.ndarray:
    """A finite, symmetric (``max |info - info^T| <= sym_tol max |info|``), positive definite
    information matrix of one of ``shapes``; returns its float64 symmetric part.

    Raises ``UncertaintyError`` "``name``: <rule> <value>".
    """
    info = np.asarray(info, dtype=np.float64)
    if info.shape not in shapes:
        shown = " or ".join(str(s) for s in shapes)
        raise UncertaintyError(f"{name}: expected shape {shown}, got {info.shape}")
    if not np.all(np.isfinite(info)):
        raise UncertaintyError(f"{name}: must be finite")
    asym = float(np.max(np.abs(info - info.T)))
    scale = float(np.max(np.abs(info)))
    if asym > sym_tol * max(scale, 1e-300):
        raise UncertaintyError(f"{name}: must be symmetric, max |info - info^T| = {asym:.3g}")
    try:
        np.linalg.cholesky(info)
    except np.linalg.LinAlgError:
        eig = np.linalg.eigvalsh(info)
        raise UncertaintyError(
            f"{name}: must be positive definite (a zero-weight pair has no noise model; "
            f"drop it instead); smallest eigenvalue {eig[0]:.3g}"
        ) from None
    return 0.5 * (info + info.T)


def whiten(sqrt_info: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Whitened residuals ``e_m = sqrt_info_m r_m``: (M, 3, 3) 1/m and (M, 3) m -> (M, 3)."""
    return np.einsum("mab,mb->ma", sqrt_info, r)


def whiten_jacobian(sqrt_info: np.ndarray, dr_dxi: np.ndarray) -> np.ndarray:
    """Whitened Jacobians ``sqrt_info_m dr_dxi_m``: (M, 3, 3) and (M, 3, D) -> (M, 3, D)."""
    return sqrt_info @ dr_dxi


def information_norm(info: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mahalanobis norms without a square root of the information.

    Args:
        info: (M, 3, 3) symmetric information, m^-2.
        r: (M, 3) residuals, m.

    Returns:
        d (M,) with ``d^2 = r^T info r`` (= ``||whiten(sqrt_information(info), r)||^2``;
        rounding below 0 clipped) and ``info r`` (M, 3), the weighted residual of the
        normal equations ``b = sum J^T info r``.
    """
    info_r = (info @ r[:, :, None])[:, :, 0]
    return np.sqrt(np.maximum(np.sum(r * info_r, axis=1), 0.0)), info_r
