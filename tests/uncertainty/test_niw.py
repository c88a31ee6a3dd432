"""NIW evidential math (uncertainty.niw) against independent references: scipy's
multivariate t and inverse-Wishart, Monte Carlo moments, and plain np.linalg algebra."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from uncertainty import niw
from uncertainty.errors import UncertaintyError, UnknownNameError


def _random_params(rng, n, *, spread=1.0):
    raw = rng.normal(scale=spread, size=(n, 8))
    return niw.params_from_raw(raw)


def _psi_ref(L):
    return np.matmul(L, np.swapaxes(L, -1, -2))


# --------------------------------------------------------------------------- parameters


def test_raw_channel_order_is_kappa_nu_diag_then_lower():
    raw = np.zeros(8)
    raw[5], raw[6], raw[7] = 0.7, -0.3, 0.2
    kappa, nu, L = niw.params_from_raw(raw)
    sp0 = np.log(2.0)
    assert niw.RAW_CHANNELS == ("kappa", "nu", "l00", "l11", "l22", "l10", "l20", "l21")
    assert np.isclose(kappa, sp0 + 1e-6) and np.isclose(nu, 4 + sp0 + 1e-6)
    np.testing.assert_allclose(np.diag(L), sp0 + 1e-6)
    assert (L[1, 0], L[2, 0], L[2, 1]) == (0.7, -0.3, 0.2)
    assert np.all(L[np.triu_indices(3, 1)] == 0)
    raw2 = np.zeros(8)
    raw2[1] = 30.0  # softplus(30) = 30 to 1e-13
    assert np.isclose(niw.params_from_raw(raw2)[1], 34.0 + 1e-6)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("value", [-1e30, -1e4, -60.0, -20.0, 0.0, 20.0, 60.0, 1e4, 1e30])
def test_params_from_raw_constraints_hold_for_extreme_raw(dtype, value):
    raw = np.full((4, 8), value, dtype=dtype)
    raw[1, 5:] = -value  # mixed signs in the unconstrained entries
    kappa, nu, L = niw.params_from_raw(raw)
    assert kappa.dtype == nu.dtype == L.dtype == np.float64
    assert np.all(np.isfinite(kappa)) and np.all(kappa >= 1e-6)
    assert np.all(np.isfinite(nu)) and np.all(nu > 4.0)
    niw.validate(kappa, nu, L)  # lower triangular, positive diagonal, finite
    d = niw.decompose(kappa, nu, L)
    for name in d:  # Psi ~ value^2 = 1e60 at most: still finite in float64
        assert np.all(np.isfinite(d[name]))


def test_params_from_raw_rejects_wrong_channel_count():
    with pytest.raises(UncertaintyError, match="channels"):
        niw.params_from_raw(np.zeros((3, 7)))


# --------------------------------------------------------------------------- validate


def _valid_triplet(n=5):
    return niw.params_from_raw(np.random.default_rng(0).normal(size=(n, 8)))


@pytest.mark.parametrize(
    "field, index, value, pattern",
    [
        ("kappa", (2,), 0.0,
         r"kappa: must be > 0; 1 of 5 entries violate it, first at index \(2,\): 0.0"),
        ("kappa", (1,), -3.0, "kappa: must be > 0"),
        ("nu", (0,), 4.0, "nu: must be > d . 1 = 4"),
        ("nu", (3,), np.nan, "nu: must be finite"),
        ("kappa", (4,), np.inf, "kappa: must be finite"),
        ("L", (1, 0, 2), 0.1, "L: must be lower triangular"),
        ("L", (2, 1, 1), -0.5, "L: diagonal must be > 0"),
        ("L", (2, 2, 2), 0.0, "L: diagonal must be > 0"),
        ("L", (0, 2, 0), np.nan, "L: must be finite"),
    ],
)
def test_validate_names_field_rule_count_and_value(field, index, value, pattern):
    params = dict(zip(("kappa", "nu", "L"), _valid_triplet()))
    params[field] = params[field].copy()
    params[field][index] = value
    with pytest.raises(UncertaintyError, match=pattern) as info:
        niw.validate(**params)
    assert isinstance(info.value, ValueError)


def test_validate_shape_mismatch():
    kappa, nu, L = _valid_triplet()
    with pytest.raises(UncertaintyError, match=r"nu: expected shape \(5,\)"):
        niw.validate(kappa, nu[:4], L)
    with pytest.raises(UncertaintyError, match=r"L: expected shape \(\*, 3, 3\)"):
        niw.validate(kappa, nu, L[..., :2])
    niw.validate(kappa, nu, L)


def test_valid_mask_agrees_with_validate():
    kappa, nu, L = _valid_triplet(6)
    kappa[1], nu[2], L[3, 0, 1], L[4, 1, 1] = -1.0, 3.9, 0.2, np.inf
    np.testing.assert_array_equal(niw.valid_mask(kappa, nu, L), [1, 0, 0, 0, 0, 1])


def test_violations_states_each_rule_once_in_order():
    kappa = np.array([1.0, 0.0, -2.0, np.nan, 1e-300])
    assert [v.rule for v in niw.violations("kappa", kappa)] == list(niw.RULES["kappa"])
    finite, positive = niw.violations("kappa", kappa)
    np.testing.assert_array_equal(finite.bad, [0, 0, 0, 1, 0])
    np.testing.assert_array_equal(positive.bad, [0, 1, 1, 0, 0])  # nan only breaks finite
    nu = np.array([4.0, np.nextafter(4.0, 5.0), 3.0, np.inf])
    np.testing.assert_array_equal(niw.violations("nu", nu)[1].bad, [1, 0, 1, 0])
    assert niw.NU_MIN == niw.D + 1 and niw.KAPPA_MIN == 0.0
    with pytest.raises(UnknownNameError, match="kappa"):
        niw.violations("Psi", kappa)


def test_violations_upper_tolerance_is_relative_to_the_largest_lower_entry():
    L = np.tile(np.diag([2.0, 1.0, 0.5]), (3, 1, 1))
    L[1, 0, 2] = 1e-7 * 2.0 * 0.9  # inside 1e-7 of max |lower| = 2
    L[2, 0, 2] = 1e-7 * 2.0 * 1.1  # outside
    rows = niw.matrix_rows(L)
    exact = niw.violations("L", rows)[1]
    loose = niw.violations("L", rows, upper_rel_tol=1e-7)[1]
    np.testing.assert_array_equal(exact.bad, [0, 1, 1])
    np.testing.assert_array_equal(loose.bad, [0, 0, 1])
    assert "within 1e-07 relative" in loose.rule and exact.rule == niw.RULES["L"][1]
    with pytest.raises(UncertaintyError, match=r"component rows \(9, \*\)"):
        niw.violations("L", L)  # (*, 3, 3) instead of matrix_rows(L)


# --------------------------------------------------------------------------- Student-t


def test_predictive_matches_definition():
    kappa, nu, L = _random_params(np.random.default_rng(1), 50)
    nu_t, Sigma_t, chol_t = niw.predictive(kappa, nu, L)
    np.testing.assert_allclose(nu_t, nu - 2)
    ref = ((kappa + 1) / (kappa * (nu - 2)))[:, None, None] * _psi_ref(L)
    np.testing.assert_allclose(Sigma_t, ref, rtol=1e-12)
    np.testing.assert_allclose(chol_t @ np.swapaxes(chol_t, -1, -2), ref, rtol=1e-12)
    np.testing.assert_allclose(chol_t, np.linalg.cholesky(ref), rtol=1e-10, atol=1e-14)


def _scipy_logpdf(x, m, kappa, nu, L):
    nu_t, Sigma_t, _ = niw.predictive(kappa, nu, L)
    return np.array([
        stats.multivariate_t(loc=m[i], shape=Sigma_t[i], df=nu_t[i]).logpdf(x[i])
        for i in range(len(x))
    ])


def test_student_t_logpdf_matches_scipy_multivariate_t():
    rng = np.random.default_rng(2)
    n = 40
    kappa, nu, L = _random_params(rng, n, spread=1.0)
    m = rng.normal(size=(n, 3))
    x = m + rng.normal(scale=2.0, size=(n, 3))
    np.testing.assert_allclose(
        niw.student_t_logpdf(x, m, kappa, nu, L), _scipy_logpdf(x, m, kappa, nu, L), rtol=1e-10
    )
    np.testing.assert_allclose(niw.nll(x, m, kappa, nu, L), -_scipy_logpdf(x, m, kappa, nu, L),
                               rtol=1e-10)


def test_student_t_logpdf_float32_edge_ranges_match_scipy():
    """kappa at its floor 1e-6, nu just above 4 (nu_t ~ 2), mm-scale and anisotropic Psi.

    (scipy refuses cond(Sigma_t) beyond ~1e9; worse conditioning is tested against mpmath.)
    """
    rng = np.random.default_rng(3)
    kappa = np.array([1e-6, 1e-6, 1e3, 0.5, 2e-6], dtype=np.float32)
    nu = np.array([4.000001, 4.5, 4.000001, 300.0, 4.01], dtype=np.float32)
    L = np.zeros((5, 3, 3), dtype=np.float32)
    L[:, 0, 0] = [1e-2, 1e-2, 2.0, 1e-3, 1e-3]
    L[:, 1, 1] = [1.0, 5e-2, 1e-2, 2e-3, 5e-3]
    L[:, 2, 2] = [5e-2, 3.0, 1.0, 1e-3, 1.0]
    L[:, 1, 0] = [0.8, -0.5, 1.0, 1e-3, 0.0]
    L[:, 2, 0] = [0.3, 0.2, -1.0, 0.0, 1e-3]
    L[:, 2, 1] = [-0.2, 0.9, 0.5, 1e-3, -0.1]
    m = rng.normal(size=(5, 3)).astype(np.float32)
    x = (m + rng.normal(scale=0.3, size=(5, 3))).astype(np.float32)
    got = niw.student_t_logpdf(x, m, kappa, nu, L)
    assert got.dtype == np.float64 and np.all(np.isfinite(got))
    k64, n64, L64 = (a.astype(np.float64) for a in (kappa, nu, L))
    ref = _scipy_logpdf(x.astype(np.float64), m.astype(np.float64), k64, n64, L64)
    np.testing.assert_allclose(got, ref, rtol=1e-7)


def test_student_t_logpdf_ill_conditioned_matches_40_digit_reference():
    """cond(Sigma_t) up to ~1e9, where scipy's eigen-based density already loses ~1e-8."""
    mp = pytest.importorskip("mpmath")
    mp.mp.dps = 40
    rng = np.random.default_rng(2)
    kappa, nu, L = _random_params(rng, 40, spread=2.0)
    m = rng.normal(size=(40, 3))
    x = m + rng.normal(scale=2.0, size=(40, 3))
    got = niw.student_t_logpdf(x, m, kappa, nu, L)
    nu_t, Sigma_t, _ = niw.predictive(kappa, nu, L)
    assert np.max(np.linalg.cond(Sigma_t)) > 1e8
    for i in range(40):
        S = mp.matrix(Sigma_t[i].tolist())
        r = mp.matrix((x[i] - m[i]).tolist())
        delta = (r.T * mp.inverse(S) * r)[0]
        t = mp.mpf(float(nu_t[i]))
        ref = (mp.loggamma((t + 3) / 2) - mp.loggamma(t / 2) - mp.mpf(1.5) * mp.log(t * mp.pi)
               - mp.log(mp.det(S)) / 2 - (t + 3) / 2 * mp.log(1 + delta / t))
        assert abs(got[i] - float(ref)) <= 1e-9 * abs(float(ref)), (i, got[i], ref)


def test_student_t_logpdf_is_finite_at_network_extremes():
    """Tiny diagonal (1e-6 m), kappa 1e-6, nu -> 4+, residuals up to 100 m: no NaN/inf."""
    raw = np.random.default_rng(4).uniform(-40, 40, size=(2000, 8)).astype(np.float32)
    raw[:, 0] = -40.0
    kappa, nu, L = niw.params_from_raw(raw)
    x = np.random.default_rng(5).normal(scale=100.0, size=(2000, 3)).astype(np.float32)
    lp = niw.student_t_logpdf(x, np.zeros_like(x), kappa, nu, L)
    assert np.all(np.isfinite(lp))
    reg = niw.evidence_regulariser(x, np.zeros_like(x), kappa, nu, L, variant="public_code")
    assert np.all(np.isfinite(reg))


# --------------------------------------------------------------------------- decomposition


def test_decomposition_matches_monte_carlo_inverse_wishart():
    """Sigma ~ W^-1(Psi, nu), mu | Sigma ~ N(m, Sigma / kappa), x | mu, Sigma ~ N(mu, Sigma)."""
    rng = np.random.default_rng(6)
    kappa, nu = 0.6, 11.0
    L = np.array([[0.5, 0, 0], [0.2, 0.3, 0], [-0.1, 0.15, 0.4]])
    psi = L @ L.T
    m = np.array([0.1, -0.2, 2.0])
    n = 40_000
    Sigma = stats.invwishart(df=nu, scale=psi).rvs(size=n, random_state=rng)
    chol = np.linalg.cholesky(Sigma)
    mu = m + np.einsum("nij,nj->ni", chol, rng.normal(size=(n, 3))) / np.sqrt(kappa)
    x = mu + np.einsum("nij,nj->ni", chol, rng.normal(size=(n, 3)))
    d = niw.decompose(np.array([kappa]), np.array([nu]), L[None])

    def check(samples, expected):
        mean = samples.mean(axis=0)
        se = samples.std(axis=0) / np.sqrt(n)
        z = np.abs(mean - expected) / se
        assert np.all(z < 5.0), (mean, expected, z)

    check(Sigma, d.aleatoric[0])  # E[Sigma]
    dmu = mu - m
    check(dmu[:, :, None] * dmu[:, None, :], d.epistemic[0])  # Cov[mu], mean known
    dx = x - m
    check(dx[:, :, None] * dx[:, None, :], d.total[0])  # Cov[x]
    np.testing.assert_allclose(d.predictive, d.total, rtol=1e-12)
    # and the closed forms themselves
    np.testing.assert_allclose(d.aleatoric[0], psi / (nu - 4), rtol=1e-12)
    np.testing.assert_allclose(d.epistemic[0], psi / (kappa * (nu - 4)), rtol=1e-12)


def test_decomposition_predictive_is_student_t_covariance():
    kappa, nu, L = _random_params(np.random.default_rng(7), 30)
    nu_t, Sigma_t, _ = niw.predictive(kappa, nu, L)
    d = niw.decompose(kappa, nu, L)
    np.testing.assert_allclose(d.predictive, (nu_t / (nu_t - 2))[:, None, None] * Sigma_t,
                               rtol=1e-12)
    np.testing.assert_allclose(d.total, d.aleatoric + d.epistemic, rtol=1e-12)


def test_public_code_variant_is_diagonal_over_nu_minus_2():
    kappa, nu, L = _random_params(np.random.default_rng(8), 20)
    d = niw.decompose(kappa, nu, L, variant="public_code")
    diag_psi = np.diagonal(_psi_ref(L), axis1=-2, axis2=-1)
    np.testing.assert_allclose(d.aleatoric, np.apply_along_axis(np.diag, 1, diag_psi
                                                                / (nu - 2)[:, None]), rtol=1e-12)
    np.testing.assert_allclose(d.epistemic, d.aleatoric / kappa[:, None, None], rtol=1e-12)
    np.testing.assert_allclose(d["total"], d.aleatoric + d.epistemic, rtol=1e-12)
    paper = niw.decompose(kappa, nu, L)
    np.testing.assert_allclose(d.predictive, paper.predictive, rtol=1e-12)


def test_readout_is_trace_and_dict_access():
    kappa, nu, L = _random_params(np.random.default_rng(9), 10)
    d = niw.decompose(kappa, nu, L)
    for name in niw.READOUTS:
        np.testing.assert_allclose(d.readout(name), np.trace(d[name], axis1=1, axis2=2),
                                   rtol=1e-12)
    assert set(d.keys()) == {"aleatoric", "epistemic", "total", "predictive"}
    with pytest.raises(UnknownNameError, match="aleatoric, epistemic, total"):
        d.readout("predictive_trace")
    with pytest.raises(UnknownNameError, match="paper, public_code"):
        niw.decompose(kappa, nu, L, variant="code")


def test_decompose_checks_inputs():
    kappa, nu, L = _random_params(np.random.default_rng(10), 3)
    with pytest.raises(UncertaintyError, match="nu"):
        niw.decompose(kappa, np.full(3, 3.5), L)


# --------------------------------------------------------------------------- regulariser


def test_evidence_regulariser_both_variants():
    rng = np.random.default_rng(11)
    kappa, nu, L = _random_params(rng, 25)
    m = rng.normal(size=(25, 3))
    x = m + rng.normal(size=(25, 3))
    r = x - m
    np.testing.assert_allclose(niw.evidence_regulariser(x, m, kappa, nu, L),
                               np.sum(r**2, axis=1) * (kappa + nu), rtol=1e-12)
    delta = np.einsum("ni,nij,nj->n", r, np.linalg.inv(_psi_ref(L)), r)
    np.testing.assert_allclose(
        niw.evidence_regulariser(x, m, kappa, nu, L, variant="public_code"),
        np.sqrt(delta) * (kappa + nu), rtol=1e-9,
    )


def test_packing_roundtrip():
    S = _psi_ref(_random_params(np.random.default_rng(12), 7)[2])
    packed = niw.pack_sym3(S)
    assert packed.shape == (7, 6)
    np.testing.assert_array_equal(niw.unpack_sym3(packed), S)
    np.testing.assert_array_equal(niw.unpack_sym3(np.asfortranarray(packed)), S)
    np.testing.assert_allclose(niw.scale_matrix(_random_params(np.random.default_rng(12), 7)[2]),
                               S, rtol=1e-14)
