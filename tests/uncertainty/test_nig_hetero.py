"""Per-coordinate NIG (uncertainty.nig) and the heteroscedastic Gaussian (uncertainty.hetero)
against scipy's t / invgamma / multivariate normal and Monte Carlo moments."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from uncertainty import hetero, nig
from uncertainty.errors import UncertaintyError, UnknownNameError


def _params(rng, shape):
    return nig.params_from_raw(rng.normal(scale=1.5, size=shape + (4,)))


def test_nig_raw_channel_order_and_constraints_at_extremes():
    raw = np.array([[0.25, 0.0, 0.0, 0.0]])
    gamma, v, alpha, beta = nig.params_from_raw(raw)
    sp0 = np.log(2.0)
    assert nig.RAW_CHANNELS == ("gamma", "v", "alpha", "beta")
    np.testing.assert_allclose([gamma[0], v[0], alpha[0], beta[0]],
                               [0.25, sp0 + 1e-6, 1 + sp0 + 1e-6, sp0 + 1e-6])
    for value in (-1e30, -1e4, -60.0, 0.0, 60.0, 1e4):
        g, v, a, b = nig.params_from_raw(np.full((3, 4), value, dtype=np.float32))
        assert np.all(v > 0) and np.all(a > 1) and np.all(b > 0)
        nig.validate(g, v, a, b)
        assert np.all(np.isfinite(nig.nll(np.zeros(3), g, v, a, b)))


def test_nig_nll_and_logpdf_match_scipy_t():
    rng = np.random.default_rng(0)
    gamma, v, alpha, beta = _params(rng, (200, 3))
    y = gamma + rng.normal(scale=2.0, size=gamma.shape)
    ref = stats.t.logpdf(y, df=2 * alpha, loc=gamma,
                         scale=np.sqrt(beta * (1 + v) / (v * alpha)))
    np.testing.assert_allclose(nig.nll(y, gamma, v, alpha, beta), -ref, rtol=1e-10)
    np.testing.assert_allclose(nig.student_t_logpdf(y, gamma, v, alpha, beta), ref, rtol=1e-10)


def test_nig_decomposition_matches_monte_carlo():
    """s2 ~ InvGamma(alpha, beta), mu | s2 ~ N(gamma, s2 / v), y ~ N(mu, s2)."""
    rng = np.random.default_rng(1)
    gamma, v, alpha, beta = 0.3, 0.7, 6.0, 0.4
    n = 200_000
    s2 = stats.invgamma(alpha, scale=beta).rvs(size=n, random_state=rng)
    mu = gamma + np.sqrt(s2 / v) * rng.normal(size=n)
    y = mu + np.sqrt(s2) * rng.normal(size=n)
    d = nig.decompose(np.array(v), np.array(alpha), np.array(beta))
    for samples, expected in ((s2, d.aleatoric), ((mu - gamma) ** 2, d.epistemic),
                              ((y - gamma) ** 2, d["total"])):
        se = samples.std() / np.sqrt(n)
        assert abs(samples.mean() - expected) < 5 * se, (samples.mean(), expected)
    np.testing.assert_allclose(d.total, beta * (1 + v) / (v * (alpha - 1)), rtol=1e-12)
    with pytest.raises(UnknownNameError, match="aleatoric, epistemic, total"):
        d["predictive"]


def test_nig_regulariser():
    y = np.array([1.0, -2.0])
    gamma = np.array([0.5, 1.0])
    v = np.array([2.0, 0.1])
    alpha = np.array([1.5, 3.0])
    np.testing.assert_allclose(nig.regulariser(y, gamma, v, alpha), [0.5 * 5.5, 3.0 * 3.2])


@pytest.mark.parametrize(
    "field, value, pattern",
    [
        ("v", 0.0, "NIG v: must be finite and > 0"),
        ("alpha", 1.0, "NIG alpha: must be finite and > 1"),
        ("beta", -1.0, "NIG beta"),
        ("gamma", np.nan, "NIG gamma: must be finite"),
    ],
)
def test_nig_validate_raises(field, value, pattern):
    params = dict(zip(("gamma", "v", "alpha", "beta"), _params(np.random.default_rng(2), (4,))))
    params[field] = params[field].copy()
    params[field][1] = value
    with pytest.raises(UncertaintyError, match=pattern):
        nig.validate(**params)
    with pytest.raises(UncertaintyError):
        nig.nll(np.zeros(4), params["gamma"], params["v"], params["alpha"], params["beta"])


# --------------------------------------------------------------------------- hetero


def test_gaussian_nll_matches_scipy_isotropic_and_per_axis():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(30, 3))
    mu = x + rng.normal(scale=0.1, size=(30, 3))
    var_iso = rng.uniform(1e-4, 1e-1, size=30)
    var_axis = rng.uniform(1e-4, 1e-1, size=(30, 3))
    for var in (var_iso, var_axis):
        cov = np.broadcast_to(var[:, None] if var.ndim == 1 else var, (30, 3))
        ref = np.array([stats.multivariate_normal(mu[i], np.diag(cov[i])).logpdf(x[i])
                        for i in range(30)])
        np.testing.assert_allclose(hetero.gaussian_logpdf(x, mu, var), ref, rtol=1e-11)
        np.testing.assert_allclose(hetero.gaussian_nll(x, mu, log_var=np.log(var)), -ref,
                                   rtol=1e-11)


def test_gaussian_nll_rejects_bad_input():
    x = np.zeros((4, 3))
    with pytest.raises(UncertaintyError, match="exactly one"):
        hetero.gaussian_nll(x, x)
    with pytest.raises(UncertaintyError, match="exactly one"):
        hetero.gaussian_nll(x, x, np.ones(4), log_var=np.zeros(4))
    with pytest.raises(UncertaintyError, match="isotropic"):
        hetero.gaussian_nll(x, x, np.ones((4, 2)))
    with pytest.raises(UncertaintyError, match="> 0"):
        hetero.gaussian_nll(x, x, np.array([1.0, 0.0, 1.0, 1.0]))
    with pytest.raises(UncertaintyError, match="finite"):
        hetero.gaussian_nll(x, x, log_var=np.array([0.0, np.inf, 0.0, 0.0]))


def test_var_from_raw_is_positive_and_softplus():
    raw = np.array([-1e4, 0.0, 50.0])
    var = hetero.var_from_raw(raw)
    np.testing.assert_allclose(var, [1e-8, np.log(2) + 1e-8, 50.0 + 1e-8], rtol=1e-12)
