"""Heteroscedastic Gaussian baseline, numpy only (TRUST3R.md section 6).

A frozen mean mu plus a variance head: x ~ N(mu, diag(var)), with either one isotropic
variance per point (``var`` of shape (*,), the same for x, y, z) or one per axis (``var`` of
shape (*, 3)). The head may output the variance itself or its logarithm.

Units: x and mu in metres, var in m^2, log_var in log(m^2). Computation is float64.
"""

from __future__ import annotations

import numpy as np

from uncertainty.errors import UncertaintyError
from uncertainty.niw import softplus

_LOG_2PI = float(np.log(2.0 * np.pi))


def var_from_raw(raw: np.ndarray, min_var: float = 1e-8) -> np.ndarray:
    """Variance from a raw head output: ``softplus(raw) + min_var`` (m^2), float64, same shape."""
    return softplus(raw) + min_var


def _broadcast_var(name: str, value: np.ndarray, x_shape: tuple[int, ...]) -> np.ndarray:
    """(*,) isotropic -> (*, 1); (*, 3) per-axis unchanged; anything else raises."""
    if value.shape == x_shape[:-1]:
        return value[..., None]
    if value.shape == x_shape:
        return value
    raise UncertaintyError(
        f"hetero {name}: expected {x_shape[:-1]} (isotropic) or {x_shape} (per axis) "
        f"for points of shape {x_shape}, got {value.shape}"
    )


def gaussian_logpdf(
    x: np.ndarray,
    mu: np.ndarray,
    var: np.ndarray | None = None,
    *,
    log_var: np.ndarray | None = None,
) -> np.ndarray:
    """Log-density of x under N(mu, diag(var)) in 3D, summed over the axes, (*,) float64.

        log p(x) = -1/2 sum_k [ log(2 pi) + log var_k + (x_k - mu_k)^2 / var_k ]

    Args:
        x, mu: (*, 3) metres.
        var: (*,) isotropic or (*, 3) per-axis variance, m^2, > 0 and finite.
        log_var: instead of ``var``, its natural log; the log term then uses it directly
            (no exp/log round trip, stable for very small variances).
        Exactly one of ``var`` and ``log_var`` is given.
    """
    x = np.asarray(x, dtype=np.float64)
    mu = np.asarray(mu, dtype=np.float64)
    if x.ndim < 1 or x.shape[-1] != 3 or mu.shape != x.shape:
        raise UncertaintyError(
            f"hetero: x and mu must both be (*, 3), got {x.shape} and {mu.shape}"
        )
    if (var is None) == (log_var is None):
        raise UncertaintyError("hetero: give exactly one of var and log_var")
    if var is not None:
        var = _broadcast_var("var", np.asarray(var, dtype=np.float64), x.shape)
        bad = ~(np.isfinite(var) & (var > 0))
        if np.any(bad):
            raise UncertaintyError(
                f"hetero var: must be finite and > 0; {int(np.count_nonzero(bad))} of "
                f"{bad.size} entries violate it, first: {float(var[bad][0])!r}"
            )
        log_v = np.log(var)
        inv_v = 1.0 / var
    else:
        log_v = _broadcast_var("log_var", np.asarray(log_var, dtype=np.float64), x.shape)
        if not np.all(np.isfinite(log_v)):
            raise UncertaintyError("hetero log_var: must be finite")
        inv_v = np.exp(-log_v)
    sq = (x - mu) ** 2 * inv_v
    # Isotropic var broadcasts as (*, 1): its log term counts once per axis.
    log_term = np.sum(np.broadcast_to(log_v, x.shape), axis=-1)
    return -0.5 * (3.0 * _LOG_2PI + log_term + np.sum(sq, axis=-1))


def gaussian_nll(x, mu, var=None, *, log_var=None) -> np.ndarray:
    """Negative ``gaussian_logpdf``, (*,) float64 (the heteroscedastic baseline's loss)."""
    return -gaussian_logpdf(x, mu, var, log_var=log_var)
