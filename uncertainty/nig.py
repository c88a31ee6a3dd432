"""Per-coordinate Normal-Inverse-Gamma (NIG) evidential regression, numpy only.

The factorised alternative to the NIW head (TRUST3R.md section 5; Amini et al., "Deep
Evidential Regression", NeurIPS 2020): each coordinate y of a point has its own NIG
(gamma, v, alpha, beta) with v > 0, alpha > 1, beta > 0, i.e.

    mu | s2 ~ N(gamma, s2 / v),    s2 ~ Gamma^-1(alpha, beta).

Marginalising gives a Student-t with mean gamma, dof 2 alpha and
scale^2 = beta (1 + v) / (v alpha).

Conventions: raw head output has 4 channels on the last axis in the order
``RAW_CHANNELS = (gamma, v, alpha, beta)``; every other argument is broadcastable, with any
leading shape ``*`` (typically (N, 3): N points, one NIG per coordinate). gamma and y are
metres, beta and the variances m^2, v and alpha dimensionless. Computation is float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import gammaln

from uncertainty.errors import UncertaintyError, UnknownNameError
from uncertainty.niw import softplus

#: Names of the 4 raw channels, in order.
RAW_CHANNELS: tuple[str, ...] = ("gamma", "v", "alpha", "beta")
#: Names of the decomposition fields.
FIELDS: tuple[str, ...] = ("aleatoric", "epistemic", "total")


def params_from_raw(
    raw: np.ndarray, eps: float = 1e-6
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Map raw outputs (*, 4) [gamma, v, alpha, beta] to NIG parameters, each (*,) float64.

    gamma = raw (m); v = softplus + eps; alpha = 1 + softplus + eps; beta = softplus + eps
    (m^2). ``eps`` keeps the constraints strict when softplus underflows.
    """
    raw = np.asarray(raw, dtype=np.float64)
    if raw.ndim < 1 or raw.shape[-1] != len(RAW_CHANNELS):
        raise UncertaintyError(
            f"nig.params_from_raw: raw must be (*, 4) with channels {list(RAW_CHANNELS)}, "
            f"got shape {raw.shape}"
        )
    gamma = raw[..., 0].copy()
    v = softplus(raw[..., 1]) + eps
    alpha = 1.0 + softplus(raw[..., 2]) + eps
    beta = softplus(raw[..., 3]) + eps
    return gamma, v, alpha, beta


def validate(gamma, v, alpha, beta) -> None:
    """Raise ``UncertaintyError`` unless all are finite, broadcastable, v > 0, alpha > 1, beta > 0.

    The message names the field, the rule, the number of bad entries and the first one.
    """
    arrays = {n: np.asarray(a, dtype=np.float64) for n, a in
              zip(RAW_CHANNELS, (gamma, v, alpha, beta))}
    try:
        np.broadcast_shapes(*(a.shape for a in arrays.values()))
    except ValueError:
        shapes = {n: a.shape for n, a in arrays.items()}
        raise UncertaintyError(f"NIG parameters: shapes do not broadcast: {shapes}") from None
    rules = {"gamma": (None, "finite"), "v": (0.0, "> 0"), "alpha": (1.0, "> 1"),
             "beta": (0.0, "> 0")}
    for name, arr in arrays.items():
        low, text = rules[name]
        bad = ~np.isfinite(arr)
        if low is not None:
            bad |= ~(arr > low)
        if np.any(bad):
            idx = tuple(int(i) for i in np.argwhere(bad)[0]) if arr.ndim else ()
            raise UncertaintyError(
                f"NIG {name}: must be finite and {text}; {int(np.count_nonzero(bad))} of "
                f"{arr.size} entries violate it, first at index {idx}: {float(arr[idx])!r}"
            )


def _f64(*arrays):
    return (np.asarray(a, dtype=np.float64) for a in arrays)


def nll(y, gamma, v, alpha, beta, *, check: bool = True) -> np.ndarray:
    """Per-coordinate NIG negative log marginal likelihood (TRUST3R.md section 5, Amini eq. 8).

        NLL = 0.5 log(pi / v) - alpha log(2 beta (1 + v))
              + (alpha + 0.5) log(v (y - gamma)^2 + 2 beta (1 + v))
              + lgamma(alpha) - lgamma(alpha + 0.5)

    Args: y, gamma (*,) m; v, alpha (*,); beta (*,) m^2 (broadcastable). Returns (*,) float64.
    """
    if check:
        validate(gamma, v, alpha, beta)
    y, gamma, v, alpha, beta = _f64(y, gamma, v, alpha, beta)
    omega = 2.0 * beta * (1.0 + v)
    return (
        0.5 * np.log(np.pi / v)
        - alpha * np.log(omega)
        + (alpha + 0.5) * np.log(v * (y - gamma) ** 2 + omega)
        + gammaln(alpha)
        - gammaln(alpha + 0.5)
    )


def student_t_params(gamma, v, alpha, beta) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(df, loc, scale) of the NIG's Student-t marginal, each (*,) float64.

    df = 2 alpha, loc = gamma (m), scale = sqrt(beta (1 + v) / (v alpha)) (m).
    """
    gamma, v, alpha, beta = _f64(gamma, v, alpha, beta)
    return 2.0 * alpha, gamma, np.sqrt(beta * (1.0 + v) / (v * alpha))


def student_t_logpdf(y, gamma, v, alpha, beta, *, check: bool = True) -> np.ndarray:
    """Log-density of y under the Student-t marginal (``student_t_params``), (*,) float64.

    Written in the standard (df, loc, scale) form, independent of ``nll``'s algebra; the two
    agree, ``student_t_logpdf == -nll``.
    """
    if check:
        validate(gamma, v, alpha, beta)
    y = np.asarray(y, dtype=np.float64)
    df, loc, scale = student_t_params(gamma, v, alpha, beta)
    z = (y - loc) / scale
    return (
        gammaln(0.5 * (df + 1.0))
        - gammaln(0.5 * df)
        - 0.5 * np.log(df * np.pi)
        - np.log(scale)
        - 0.5 * (df + 1.0) * np.log1p(z * z / df)
    )


def regulariser(y, gamma, v, alpha) -> np.ndarray:
    """Evidence regulariser |y - gamma| (2 v + alpha), (*,) float64, metres (TRUST3R.md sec. 5)."""
    y, gamma, v, alpha = _f64(y, gamma, v, alpha)
    return np.abs(y - gamma) * (2.0 * v + alpha)


@dataclass(frozen=True, eq=False)
class NIGDecomposition:
    """Per-coordinate variances of an NIG, each (*,) float64, m^2 (TRUST3R.md section 5).

    aleatoric = E[s2] = beta / (alpha - 1); epistemic = Var[mu] = beta / (v (alpha - 1));
    total = aleatoric + epistemic = beta (1 + v) / (v (alpha - 1)). ``d[name]`` works too.
    """

    aleatoric: np.ndarray
    epistemic: np.ndarray
    total: np.ndarray

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in FIELDS:
            raise UnknownNameError("NIG decomposition field", name, FIELDS)
        return getattr(self, name)


def decompose(v, alpha, beta, *, check: bool = True) -> NIGDecomposition:
    """Aleatoric / epistemic / total variance of each coordinate (see ``NIGDecomposition``)."""
    if check:
        validate(0.0, v, alpha, beta)
    v, alpha, beta = _f64(v, alpha, beta)
    alea = beta / (alpha - 1.0)
    epi = alea / v
    return NIGDecomposition(aleatoric=alea, epistemic=epi, total=alea + epi)
