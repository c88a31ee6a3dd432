"""torch_dist against independent references: scipy distributions, numpy twins, gradcheck."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import stats

from uncertainty import torch_dist as td
from uncertainty.errors import UncertaintyError, UnknownNameError

niw = pytest.importorskip("uncertainty.niw")
nig = pytest.importorskip("uncertainty.nig")
hetero = pytest.importorskip("uncertainty.hetero")

torch.set_num_threads(1)
F64 = torch.float64


def _raw_niw(n: int, seed: int, scale: float = 1.5) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return scale * torch.randn(n, 8, generator=g, dtype=F64)


def _points(n: int, seed: int, scale: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return scale * torch.randn(n, 3, generator=g, dtype=F64), torch.randn(
        n, 3, generator=g, dtype=F64
    )


def _extreme_raw(n_cols: int, values=(-1e3, -50.0, -5.0, 0.0, 5.0, 50.0, 1e3)) -> torch.Tensor:
    """Every combination of extreme values per channel (subsampled), float32."""
    grid = torch.cartesian_prod(*[torch.tensor(values)] * n_cols)
    return grid[:: max(1, grid.shape[0] // 20000)].float()


# --------------------------------------------------------------------------- NIW parameters


def test_niw_params_match_numpy_and_satisfy_constraints():
    raw = _raw_niw(64, 0, scale=6.0)
    p = td.niw_params_from_raw(raw)
    kappa, nu, L = niw.params_from_raw(raw.numpy())
    np.testing.assert_allclose(p.kappa.numpy(), kappa, rtol=1e-12)
    np.testing.assert_allclose(p.nu.numpy(), nu, rtol=1e-12)
    np.testing.assert_allclose(p.L.numpy(), L, rtol=1e-12, atol=0)
    assert torch.all(p.kappa >= td.KAPPA_EPS) and torch.all(p.nu > 4)
    assert torch.all(torch.triu(p.L, diagonal=1) == 0)
    assert torch.all(torch.diagonal(p.L, dim1=-2, dim2=-1) > 0)
    np.testing.assert_allclose(p.psi.numpy(), niw.scale_matrix(L), rtol=1e-12, atol=1e-14)


def test_niw_params_of_extreme_raw_pass_the_one_numpy_validity_definition():
    """The torch parameterisation lands inside ``niw.RULES`` even at float32 extremes, and
    shares the numpy twin's channel order, floors and names."""
    p = td.niw_params_from_raw(_extreme_raw(8))
    kappa, nu, L = (t.double().numpy() for t in (p.kappa, p.nu, p.L))
    niw.validate(kappa, nu, L)
    assert niw.valid_mask(kappa, nu, L).all()
    assert td.NIW_RAW_CHANNELS == niw.RAW_CHANNELS and td.D == niw.D
    assert (td.KAPPA_EPS, td.DIAG_EPS, td.NU_EPS) == (niw.KAPPA_EPS, niw.DIAG_EPS, niw.NU_EPS)
    assert td.VARIANTS == niw.VARIANTS and td.READOUTS == niw.READOUTS
    # nu_eps = 0 lets softplus underflow onto the boundary nu = d + 1: the rule rejects it.
    q = td.niw_params_from_raw(torch.full((1, 8), -1e3), nu_eps=0.0)
    with pytest.raises(UncertaintyError, match=r"NIW nu: must be > d \+ 1 = 4"):
        niw.validate(q.kappa.double().numpy(), q.nu.double().numpy(), q.L.double().numpy())


def test_niw_params_at_raw_zero():
    p = td.niw_params_from_raw(torch.zeros(8, dtype=F64))
    log2 = np.log(2.0)
    assert p.kappa.item() == pytest.approx(log2 + 1e-6, rel=1e-12)
    assert p.nu.item() == pytest.approx(4 + log2 + 1e-6, rel=1e-12)
    np.testing.assert_allclose(p.L.numpy(), (log2 + 1e-6) * np.eye(3), rtol=1e-12)


def test_niw_params_rejects_wrong_channel_count():
    with pytest.raises(UncertaintyError, match=r"\(\*, 8\)"):
        td.niw_params_from_raw(torch.zeros(4, 7))


def test_forward_substitution_matches_solve_triangular():
    p = td.niw_params_from_raw(_raw_niw(32, 1))
    r, _ = _points(32, 2)
    z = td.forward_substitution(p.L, r)
    ref = torch.linalg.solve_triangular(p.L, r.unsqueeze(-1), upper=False).squeeze(-1)
    torch.testing.assert_close(z, ref, rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------- Student-t


def test_niw_logpdf_matches_scipy_multivariate_t():
    raw = _raw_niw(40, 3, scale=2.0)
    raw[:5, 0] = -30.0  # kappa at its 1e-6 floor
    raw[5:10, 1] = -20.0  # nu just above 4
    p = td.niw_params_from_raw(raw)
    x, m = _points(40, 4, scale=2.0)
    got = td.niw_logpdf(x, m, p.kappa, p.nu, p.L).numpy()
    kappa, nu, L = p.kappa.numpy(), p.nu.numpy(), p.L.numpy()
    for i in range(40):
        nu_t = nu[i] - 2.0
        shape = (kappa[i] + 1.0) / (kappa[i] * nu_t) * L[i] @ L[i].T
        ref = stats.multivariate_t(loc=m[i].numpy(), shape=shape, df=nu_t).logpdf(x[i].numpy())
        assert got[i] == pytest.approx(ref, rel=1e-9, abs=1e-9), i
    torch.testing.assert_close(td.niw_nll(x, m, p.kappa, p.nu, p.L), -torch.as_tensor(got))


def test_niw_logpdf_matches_numpy_twin():
    p = td.niw_params_from_raw(_raw_niw(200, 5, scale=3.0))
    x, m = _points(200, 6, scale=3.0)
    got = td.niw_logpdf(x, m, p.kappa, p.nu, p.L).numpy()
    ref = niw.student_t_logpdf(x.numpy(), m.numpy(), p.kappa.numpy(), p.nu.numpy(), p.L.numpy())
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-10)


def test_niw_predictive_scale_and_factor():
    p = td.niw_params_from_raw(_raw_niw(16, 7))
    nu_t, sigma_t, chol_t = td.niw_predictive(p.kappa, p.nu, p.L)
    ref_nu_t, ref_sigma, ref_chol = niw.predictive(p.kappa.numpy(), p.nu.numpy(), p.L.numpy())
    np.testing.assert_allclose(nu_t.numpy(), ref_nu_t, rtol=1e-12)
    np.testing.assert_allclose(sigma_t.numpy(), ref_sigma, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(chol_t @ chol_t.transpose(-1, -2), sigma_t)


def test_mahalanobis_matches_dense_solve():
    p = td.niw_params_from_raw(_raw_niw(16, 8))
    x, m = _points(16, 9)
    got = td.mahalanobis_psi(x, m, p.L).numpy()
    r = (x - m).numpy()
    ref = np.einsum("ni,ni->n", r, np.linalg.solve(p.psi.numpy(), r[..., None])[..., 0])
    np.testing.assert_allclose(got, ref, rtol=1e-9)


# --------------------------------------------------------------------------- decomposition


def test_niw_decomposition_matches_inverse_wishart_moments():
    """aleatoric = E[Sigma] from scipy's inverse Wishart; epistemic = E[Sigma] / kappa."""
    p = td.niw_params_from_raw(_raw_niw(6, 10))
    dec = td.niw_decompose(p.kappa, p.nu, p.L)
    for i in range(6):
        e_sigma = stats.invwishart(df=p.nu[i].item(), scale=p.psi[i].numpy()).mean()
        kappa = p.kappa[i].item()
        np.testing.assert_allclose(dec.aleatoric[i].numpy(), e_sigma, rtol=1e-10)
        np.testing.assert_allclose(dec.epistemic[i].numpy(), e_sigma / kappa, rtol=1e-10)
        np.testing.assert_allclose(dec.total[i].numpy(), e_sigma * (1 + 1 / kappa), rtol=1e-10)
        np.testing.assert_allclose(dec.predictive[i].numpy(), dec.total[i].numpy(), rtol=1e-10)
    trace = torch.diagonal(dec.epistemic, dim1=-2, dim2=-1).sum(-1)
    torch.testing.assert_close(dec.readout("epistemic"), trace)


def test_niw_total_covariance_matches_monte_carlo_of_the_hierarchy():
    """Sample Sigma ~ W^-1(Psi, nu), mu ~ N(m, Sigma/kappa), x ~ N(mu, Sigma); Cov[x] = total."""
    kappa, nu = 1.5, 12.0
    L = np.array([[0.3, 0.0, 0.0], [0.1, 0.2, 0.0], [-0.2, 0.05, 0.4]])
    psi = L @ L.T
    rng = np.random.default_rng(0)
    n = 100_000
    sigmas = stats.invwishart(df=nu, scale=psi).rvs(size=n, random_state=rng)
    chol = np.linalg.cholesky(sigmas)
    mu = np.einsum("nij,nj->ni", chol, rng.standard_normal((n, 3))) / np.sqrt(kappa)
    x = mu + np.einsum("nij,nj->ni", chol, rng.standard_normal((n, 3)))
    dec = td.niw_decompose(
        torch.tensor(kappa, dtype=F64), torch.tensor(nu, dtype=F64), torch.tensor(L)
    )
    cov = np.cov(x.T)
    np.testing.assert_allclose(cov, dec.total.numpy(), atol=0.03 * np.abs(cov).max())
    np.testing.assert_allclose(np.cov(mu.T), dec.epistemic.numpy(), atol=0.03 * np.abs(cov).max())


def test_niw_decomposition_variants_match_numpy_twin():
    p = td.niw_params_from_raw(_raw_niw(20, 11, scale=3.0))
    for variant in td.VARIANTS:
        dec = td.niw_decompose(p.kappa, p.nu, p.L, variant)
        ref = niw.decompose(p.kappa.numpy(), p.nu.numpy(), p.L.numpy(), variant)
        for name in ("aleatoric", "epistemic", "total", "predictive"):
            np.testing.assert_allclose(dec[name].numpy(), ref[name], rtol=1e-10,
                                       atol=1e-14, err_msg=f"{variant} {name}")
        for name in td.READOUTS:
            np.testing.assert_allclose(dec.readout(name).numpy(), ref.readout(name), rtol=1e-10)


def test_public_code_decomposition_is_diag_psi_over_nu_minus_2():
    p = td.niw_params_from_raw(_raw_niw(8, 12))
    dec = td.niw_decompose(p.kappa, p.nu, p.L, "public_code")
    diag_psi = torch.diagonal(p.psi, dim1=-2, dim2=-1)
    alea = diag_psi / (p.nu - 2).unsqueeze(-1)
    torch.testing.assert_close(dec.aleatoric, torch.diag_embed(alea))
    torch.testing.assert_close(dec.epistemic, torch.diag_embed(alea / p.kappa.unsqueeze(-1)))
    assert dec.variant is td.Variant.PUBLIC_CODE


def test_unknown_names_raise_and_list_valid_ones():
    p = td.niw_params_from_raw(torch.zeros(2, 8))
    x = torch.zeros(2, 3)
    with pytest.raises(UnknownNameError, match="paper, public_code"):
        td.niw_decompose(p.kappa, p.nu, p.L, "papr")
    with pytest.raises(UnknownNameError, match="paper"):
        td.niw_evidence_regulariser(x, x, p.kappa, p.nu, p.L, "sqrt")
    with pytest.raises(UnknownNameError, match="aleatoric, epistemic, total"):
        td.niw_decompose(p.kappa, p.nu, p.L).readout("predictive_trace")
    with pytest.raises(UnknownNameError, match="predictive"):
        td.niw_decompose(p.kappa, p.nu, p.L)["sigma"]


# --------------------------------------------------------------------------- regulariser


def test_evidence_regulariser_both_variants():
    p = td.niw_params_from_raw(_raw_niw(30, 13, scale=2.0))
    x, m = _points(30, 14)
    k, nu, L = (t.numpy() for t in (p.kappa, p.nu, p.L))
    r = (x - m).numpy()
    paper = td.niw_evidence_regulariser(x, m, p.kappa, p.nu, p.L).numpy()
    np.testing.assert_allclose(paper, (r**2).sum(-1) * (k + nu), rtol=1e-12)
    public = td.niw_evidence_regulariser(x, m, p.kappa, p.nu, p.L, "public_code").numpy()
    maha = np.einsum("ni,ni->n", r, np.linalg.solve(L @ L.transpose(0, 2, 1), r[..., None])[..., 0])
    np.testing.assert_allclose(public, np.sqrt(maha) * (k + nu), rtol=1e-9)
    for variant in td.VARIANTS:
        got = td.niw_evidence_regulariser(x, m, p.kappa, p.nu, p.L, variant).numpy()
        ref = niw.evidence_regulariser(x.numpy(), m.numpy(), k, nu, L, variant)
        np.testing.assert_allclose(got, ref, rtol=1e-10)


def test_safe_norm_value_and_zero_subgradient():
    w = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [1e30, -1e30, 1e29]], requires_grad=True)
    n = td.safe_norm(w)
    assert n[0].item() == pytest.approx(5.0)
    assert n[1].item() == 0.0
    assert n[2].item() == pytest.approx(np.sqrt(2.01) * 1e30, rel=1e-6)
    n.sum().backward()
    assert torch.isfinite(w.grad).all()
    torch.testing.assert_close(w.grad[0], torch.tensor([0.6, 0.8, 0.0]))
    assert torch.all(w.grad[1] == 0)


# --------------------------------------------------------------------------- NIG


def test_nig_params_match_numpy_twin():
    raw = 4.0 * torch.randn(50, 4, generator=torch.Generator().manual_seed(15), dtype=F64)
    p = td.nig_params_from_raw(raw)
    ref = nig.params_from_raw(raw.numpy())
    for got, want in zip((p.gamma, p.v, p.alpha, p.beta), ref):
        np.testing.assert_allclose(got.numpy(), want, rtol=1e-12)
    assert torch.all(p.v > 0) and torch.all(p.alpha > 1) and torch.all(p.beta > 0)
    with pytest.raises(UncertaintyError, match=r"\(\*, 4\)"):
        td.nig_params_from_raw(torch.zeros(3, 5))


def test_nig_nll_matches_scipy_student_t():
    g = torch.Generator().manual_seed(16)
    raw = 2.0 * torch.randn(200, 4, generator=g, dtype=F64)
    p = td.nig_params_from_raw(raw)
    y = p.gamma + 3.0 * torch.randn(200, generator=g, dtype=F64)
    got = td.nig_nll(y, p.gamma, p.v, p.alpha, p.beta).numpy()
    v, a, b = p.v.numpy(), p.alpha.numpy(), p.beta.numpy()
    ref = -stats.t.logpdf(y.numpy(), df=2 * a, loc=p.gamma.numpy(),
                          scale=np.sqrt(b * (1 + v) / (v * a)))
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-10)
    ref_np = nig.nll(y.numpy(), p.gamma.numpy(), v, a, b)
    np.testing.assert_allclose(got, ref_np, rtol=1e-10, atol=1e-10)


def test_nig_decomposition_matches_scipy_moments():
    raw = torch.randn(30, 4, generator=torch.Generator().manual_seed(17), dtype=F64)
    raw[:, 2] += 2.0  # alpha > 2 so the Student-t variance exists
    p = td.nig_params_from_raw(raw)
    dec = td.nig_decompose(p.v, p.alpha, p.beta)
    v, a, b = p.v.numpy(), p.alpha.numpy(), p.beta.numpy()
    np.testing.assert_allclose(dec.aleatoric.numpy(), stats.invgamma(a, scale=b).mean(),
                               rtol=1e-10)
    np.testing.assert_allclose(dec.epistemic.numpy(), stats.invgamma(a, scale=b).mean() / v,
                               rtol=1e-10)
    t_var = stats.t(df=2 * a, scale=np.sqrt(b * (1 + v) / (v * a))).var()
    np.testing.assert_allclose(dec.total.numpy(), t_var, rtol=1e-10)
    ref = nig.decompose(v, a, b)
    np.testing.assert_allclose(dec.total.numpy(), ref.total, rtol=1e-12)


def test_nig_regulariser_closed_form():
    y = torch.tensor([1.0, -2.0, 0.5], dtype=F64)
    gamma = torch.tensor([0.5, 0.0, 0.5], dtype=F64)
    v = torch.tensor([1.0, 2.0, 3.0], dtype=F64)
    alpha = torch.tensor([1.5, 2.0, 4.0], dtype=F64)
    got = td.nig_regulariser(y, gamma, v, alpha)
    torch.testing.assert_close(got, torch.tensor([0.5 * 3.5, 2.0 * 6.0, 0.0], dtype=F64))


# --------------------------------------------------------------------------- Gaussian


@pytest.mark.parametrize("per_axis", [False, True])
def test_gaussian_nll_matches_scipy_norm(per_axis):
    g = torch.Generator().manual_seed(18)
    x, mu = torch.randn(25, 3, generator=g, dtype=F64), torch.randn(25, 3, generator=g, dtype=F64)
    shape = (25, 3) if per_axis else (25,)
    var = td.var_from_raw(torch.randn(shape, generator=g, dtype=F64))
    sigma = np.sqrt(var.numpy() if per_axis else var.numpy()[:, None])
    ref = -stats.norm.logpdf(x.numpy(), loc=mu.numpy(), scale=sigma).sum(-1)
    np.testing.assert_allclose(td.gaussian_nll(x, mu, var).numpy(), ref, rtol=1e-12)
    np.testing.assert_allclose(td.gaussian_nll(x, mu, log_var=var.log()).numpy(), ref, rtol=1e-12)
    np.testing.assert_allclose(td.gaussian_nll(x, mu, var).numpy(),
                               hetero.gaussian_nll(x.numpy(), mu.numpy(), var.numpy()), rtol=1e-12)


def test_gaussian_nll_argument_errors():
    x = torch.zeros(4, 3)
    with pytest.raises(UncertaintyError, match="exactly one"):
        td.gaussian_nll(x, x)
    with pytest.raises(UncertaintyError, match="exactly one"):
        td.gaussian_nll(x, x, torch.ones(4), log_var=torch.zeros(4))
    with pytest.raises(UncertaintyError, match=r"\(4,\) \(isotropic\)"):
        td.gaussian_nll(x, x, torch.ones(4, 2))


# --------------------------------------------------------------------------- gradients


def test_gradcheck_niw_logpdf_and_regulariser():
    raw = _raw_niw(4, 19).requires_grad_(True)
    x, m = _points(4, 20)
    m.requires_grad_(True)

    def f(raw, m):
        p = td.niw_params_from_raw(raw)
        return (
            td.niw_logpdf(x, m, p.kappa, p.nu, p.L),
            td.niw_evidence_regulariser(x, m, p.kappa, p.nu, p.L, "paper"),
            td.niw_evidence_regulariser(x, m, p.kappa, p.nu, p.L, "public_code"),
            td.niw_decompose(p.kappa, p.nu, p.L).total,
            td.niw_decompose(p.kappa, p.nu, p.L, "public_code").readout("epistemic"),
        )

    assert torch.autograd.gradcheck(f, (raw, m))


def test_gradcheck_nig_and_gaussian():
    g = torch.Generator().manual_seed(21)
    raw = torch.randn(6, 4, generator=g, dtype=F64, requires_grad=True)
    y = torch.randn(6, generator=g, dtype=F64)

    def f_nig(raw):
        p = td.nig_params_from_raw(raw)
        return (
            td.nig_nll(y, p.gamma, p.v, p.alpha, p.beta),
            td.nig_regulariser(y, p.gamma, p.v, p.alpha),
            td.nig_decompose(p.v, p.alpha, p.beta).total,
        )

    assert torch.autograd.gradcheck(f_nig, (raw,))
    x = torch.randn(5, 3, generator=g, dtype=F64)
    mu = torch.randn(5, 3, generator=g, dtype=F64, requires_grad=True)
    s = torch.randn(5, 3, generator=g, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda mu, s: td.gaussian_nll(x, mu, td.var_from_raw(s)),
                                    (mu, s))
    assert torch.autograd.gradcheck(lambda mu, s: td.gaussian_nll(x, mu, log_var=s[:, 0]),
                                    (mu, s))


# --------------------------------------------------------------------------- float32 safety


def _all_finite(*tensors) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in tensors)


@pytest.mark.parametrize("residual", [0.0, 1e-3, 1.0, 1e3])
def test_niw_float32_extreme_raw_values_and_grads_are_finite(residual):
    raw = _extreme_raw(8).requires_grad_(True)
    m = torch.zeros(raw.shape[0], 3, requires_grad=True)
    x = residual * torch.tensor([1.0, -1.0, 0.5]).expand(raw.shape[0], 3)
    p = td.niw_params_from_raw(raw)
    terms = [td.niw_logpdf(x, m, p.kappa, p.nu, p.L)]
    terms += [td.niw_evidence_regulariser(x, m, p.kappa, p.nu, p.L, v) for v in td.VARIANTS]
    for variant in td.VARIANTS:
        dec = td.niw_decompose(p.kappa, p.nu, p.L, variant)
        terms += [dec.total, dec.predictive] + [dec.readout(n) for n in td.READOUTS]
    assert _all_finite(*terms)
    grads = torch.autograd.grad(sum(t.sum() for t in terms), (raw, m))
    assert _all_finite(*grads)


def test_niw_float32_is_accurate_at_network_extremes():
    """kappa = 1e-6, nu ~ 4 + 1e-3, condition number ~ 1e8: float32 within 1e-4 of float64."""
    g = torch.Generator().manual_seed(22)
    raw = torch.randn(500, 8, generator=g, dtype=F64)
    raw[:, 0] = -40.0
    raw[:, 1] = np.log(np.expm1(1e-3))
    raw[:, 2] = -9.2  # l00 ~ 1e-4 m
    raw[:, 3:5] = 3.0
    raw[:, 5:] *= 10.0
    x, m = _points(500, 23, scale=0.1)
    p64 = td.niw_params_from_raw(raw)
    p32 = td.niw_params_from_raw(raw.float())
    ref = td.niw_logpdf(x, m, p64.kappa, p64.nu, p64.L)
    got = td.niw_logpdf(x.float(), m.float(), p32.kappa, p32.nu, p32.L).double()
    torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("residual", [0.0, 1e-3, 1e3])
def test_nig_and_gaussian_float32_extremes_are_finite(residual):
    raw = _extreme_raw(4).requires_grad_(True)
    y = torch.full((raw.shape[0],), residual)
    p = td.nig_params_from_raw(raw)
    dec = td.nig_decompose(p.v, p.alpha, p.beta)
    terms = [td.nig_nll(y, p.gamma, p.v, p.alpha, p.beta), td.nig_regulariser(
        y, p.gamma, p.v, p.alpha), dec.aleatoric, dec.epistemic, dec.total]
    assert _all_finite(*terms)
    assert _all_finite(torch.autograd.grad(sum(t.sum() for t in terms), raw)[0])

    s = torch.tensor([-1e30, -1e3, -50.0, 0.0, 50.0, 1e3, 1e30]).repeat(3).requires_grad_(True)
    x = torch.full((s.shape[0], 3), residual)
    mu = torch.zeros_like(x)
    nll_var = td.gaussian_nll(x, mu, td.var_from_raw(s))
    nll_log = td.gaussian_nll(x, mu, log_var=s)
    assert _all_finite(nll_var, nll_log)
    assert _all_finite(torch.autograd.grad((nll_var + nll_log).sum(), s)[0])


def test_channels_first_niw_map_equals_the_channels_last_one():
    from uncertainty.torch_dist import niw_params_from_raw, niw_params_from_raw_channels_first

    g = torch.Generator().manual_seed(3)
    raw = torch.randn(2, 8, 5, 7, generator=g, dtype=torch.float64, requires_grad=True)
    a = niw_params_from_raw_channels_first(raw)
    b = niw_params_from_raw(raw.permute(0, 2, 3, 1))
    for name in ("kappa", "nu", "L"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert torch.autograd.gradcheck(
        lambda r: niw_params_from_raw_channels_first(r).L, (raw,))
    with pytest.raises(UncertaintyError, match=r"expected \(B, 8, H, W\)"):
        niw_params_from_raw_channels_first(raw[:, :7])
