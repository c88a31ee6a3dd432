"""Losses against independent numpy/scipy references, masking, empty masks and gradcheck."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import stats

from uncertainty import heads as H
from uncertainty import losses as Lo
from uncertainty import torch_dist as td
from uncertainty.errors import UncertaintyError, UnknownNameError
from uncertainty.heads import GaussianOutput, Trust3ROutput, gate_tv

niw = pytest.importorskip("uncertainty.niw")

torch.set_num_threads(1)
F64 = torch.float64
HW = (4, 5)


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _niw_view(seed, batch=1, dtype=F64, gate=True):
    g = _gen(seed)
    raw = torch.randn(batch, *HW, 8, generator=g, dtype=dtype)
    p = td.niw_params_from_raw(raw)
    m = torch.randn(batch, *HW, 3, generator=g, dtype=dtype)
    gate_map = torch.rand(batch, *HW, generator=g, dtype=dtype) if gate else None
    x = m + 0.5 * torch.randn(batch, *HW, 3, generator=g, dtype=dtype)
    valid = torch.rand(batch, *HW, generator=g) > 0.3
    return Trust3ROutput(m=m, kappa=p.kappa, nu=p.nu, L=p.L, gate=gate_map), x, valid


def _niw_reference(views, lambda_uq=0.05, lambda_evi=1e-3, variant="paper"):
    """Pooled mean over valid pixels of both views, from the numpy twin."""
    nll, evi = [], []
    for p, x, v in views:
        sel = v.numpy()
        args = [t.detach().numpy()[sel] for t in (x, p.m, p.kappa, p.nu, p.L)]
        nll.append(niw.nll(*args))
        evi.append(niw.evidence_regulariser(*args, variant=variant))
    nll, evi = np.concatenate(nll), np.concatenate(evi)
    return lambda_uq * (nll.mean() + lambda_evi * evi.mean())


# --------------------------------------------------------------------------- NIW


@pytest.mark.parametrize("variant", td.VARIANTS)
def test_niw_loss_matches_numpy_pooled_over_two_views(variant):
    views = [_niw_view(0), _niw_view(1)]
    preds, xs, valids = zip(*views)
    cfg = Lo.NIWLossConfig(variant=variant)
    got = Lo.niw_loss(list(preds), list(xs), list(valids), cfg)
    assert got.item() == pytest.approx(_niw_reference(views, variant=variant), rel=1e-10)
    terms = Lo.niw_loss_terms(list(preds), list(xs), list(valids), cfg)
    assert int(terms.n_valid) == int(valids[0].sum() + valids[1].sum())
    assert terms.gate_tv.item() == 0.0


def test_niw_loss_stacked_batch_equals_sequence_of_views():
    (p1, x1, v1), (p2, x2, v2) = _niw_view(2), _niw_view(3)
    stacked = Trust3ROutput(
        *(torch.cat([getattr(p1, n), getattr(p2, n)]) for n in ("m", "kappa", "nu", "L", "gate"))
    )
    a = Lo.niw_loss(stacked, torch.cat([x1, x2]), torch.cat([v1, v2]))
    b = Lo.niw_loss((p1, p2), (x1, x2), (v1, v2))
    torch.testing.assert_close(a, b, rtol=1e-12, atol=0)
    # Pooled, not the mean of per-view means (the views have different valid counts).
    per_view = (Lo.niw_loss(p1, x1, v1) + Lo.niw_loss(p2, x2, v2)) / 2
    assert v1.sum() != v2.sum() and not torch.isclose(a, per_view, rtol=1e-9)


def test_niw_loss_weights_and_gate_tv_term():
    p, x, v = _niw_view(4)
    base = Lo.niw_loss_terms(p, x, v, Lo.NIWLossConfig(lambda_uq=1.0, lambda_evi=0.0))
    torch.testing.assert_close(base.total, base.nll)
    cfg = Lo.NIWLossConfig(lambda_uq=0.5, lambda_evi=0.1, lambda_gate_tv=2.0)
    t = Lo.niw_loss_terms(p, x, v, cfg)
    torch.testing.assert_close(t.gate_tv, gate_tv(p.gate, v))
    torch.testing.assert_close(t.total, 0.5 * (t.nll + 0.1 * t.evidence) + 2.0 * gate_tv(p.gate, v))
    # Two views pool their neighbour pairs.
    p2, x2, v2 = _niw_view(14)
    t2 = Lo.niw_loss_terms([p, p2], [x, x2], [v, v2], cfg)
    ref = (H.gate_tv_sum(p.gate, v)[0] + H.gate_tv_sum(p2.gate, v2)[0]) / (
        H.gate_tv_sum(p.gate, v)[1] + H.gate_tv_sum(p2.gate, v2)[1])
    torch.testing.assert_close(t2.gate_tv, ref)
    no_gate = Trust3ROutput(m=p.m, kappa=p.kappa, nu=p.nu, L=p.L, gate=None)
    t0 = Lo.niw_loss_terms(no_gate, x, v, cfg)
    torch.testing.assert_close(t0.total, 0.5 * (t0.nll + 0.1 * t0.evidence))


def test_niw_config_rejects_unknown_variant_and_negative_weights():
    with pytest.raises(UnknownNameError, match="paper, public_code"):
        Lo.NIWLossConfig(variant="sqrt_mahalanobis")
    with pytest.raises(UncertaintyError, match="lambda_evi"):
        Lo.NIWLossConfig(lambda_evi=-1.0)


def test_invalid_targets_may_be_nan():
    p, x, v = _niw_view(5)
    x_nan = x.clone()
    x_nan[~v] = float("nan")
    m = p.m.clone().requires_grad_(True)
    p = Trust3ROutput(m=m, kappa=p.kappa, nu=p.nu, L=p.L, gate=p.gate)
    loss_nan = Lo.niw_loss(p, x_nan, v)
    (g_nan,) = torch.autograd.grad(loss_nan, m)
    loss = Lo.niw_loss(p, x, v)
    (g,) = torch.autograd.grad(loss, m)
    torch.testing.assert_close(loss_nan, loss)
    torch.testing.assert_close(g_nan, g)
    assert torch.all(g_nan[~v] == 0)


def test_view_count_and_shape_mismatches_raise():
    p, x, v = _niw_view(6)
    with pytest.raises(UncertaintyError, match="one of each per view"):
        Lo.niw_loss([p, p], [x], [v, v])
    with pytest.raises(UncertaintyError, match="valid a bool"):
        Lo.niw_loss(p, x, v.float())
    with pytest.raises(UncertaintyError, match="empty sequence"):
        Lo.niw_loss([], [], [])


# --------------------------------------------------------------------------- NIG, Gaussian, DUSt3R


def _nig_view(seed):
    g = _gen(seed)
    p = td.nig_params_from_raw(torch.randn(1, *HW, 3, 4, generator=g, dtype=F64))
    x = p.gamma + torch.randn(1, *HW, 3, generator=g, dtype=F64)
    return p, x, torch.rand(1, *HW, generator=g) > 0.3


def test_nig_loss_matches_scipy_student_t():
    views = [_nig_view(7), _nig_view(8)]
    lam = 0.05
    got = Lo.nig_loss([a for a, _, _ in views], [b for _, b, _ in views],
                      [c for _, _, c in views], Lo.NIGLossConfig(lambda_reg=lam))
    per_pixel = []
    for p, x, v in views:
        sel = v.numpy()
        gamma, nu, alpha, beta, y = (t.numpy()[sel] for t in (p.gamma, p.v, p.alpha, p.beta, x))
        scale = np.sqrt(beta * (1 + nu) / (nu * alpha))
        nll = -stats.t.logpdf(y, df=2 * alpha, loc=gamma, scale=scale)
        reg = np.abs(y - gamma) * (2 * nu + alpha)
        per_pixel.append((nll + lam * reg).mean(-1))
    assert got.item() == pytest.approx(np.concatenate(per_pixel).mean(), rel=1e-10)


@pytest.mark.parametrize("per_axis", [False, True])
def test_gaussian_nll_loss_matches_scipy_norm(per_axis):
    g = _gen(9)
    mean = torch.randn(2, *HW, 3, generator=g, dtype=F64)
    shape = (2, *HW, 3) if per_axis else (2, *HW)
    var = td.var_from_raw(torch.randn(shape, generator=g, dtype=F64))
    x = mean + torch.randn(2, *HW, 3, generator=g, dtype=F64)
    valid = torch.rand(2, *HW, generator=g) > 0.5
    got = Lo.gaussian_nll_loss(GaussianOutput(mean=mean, var=var), x, valid)
    sel = valid.numpy()
    sigma = np.sqrt(var.numpy()[sel] if per_axis else var.numpy()[sel][:, None])
    ref = -stats.norm.logpdf(x.numpy()[sel], loc=mean.numpy()[sel], scale=sigma).sum(-1).mean()
    assert got.item() == pytest.approx(ref, rel=1e-12)


def test_dust3r_conf_loss_closed_form():
    g = _gen(10)
    pts = torch.randn(2, *HW, 3, generator=g, dtype=F64)
    x = torch.randn(2, *HW, 3, generator=g, dtype=F64)
    logit = torch.randn(2, *HW, generator=g, dtype=F64)
    valid = torch.rand(2, *HW, generator=g) > 0.4
    got = Lo.dust3r_conf_loss(pts, logit, x, valid, alpha=0.2)
    sel = valid.numpy()
    conf = 1 + np.exp(logit.numpy()[sel])
    err = np.linalg.norm(pts.numpy()[sel] - x.numpy()[sel], axis=-1)
    assert got.item() == pytest.approx(np.mean(conf * err - 0.2 * np.log(conf)), rel=1e-12)
    two = Lo.dust3r_conf_loss([pts[:1], pts[1:]], [logit[:1], logit[1:]], [x[:1], x[1:]],
                              [valid[:1], valid[1:]])
    torch.testing.assert_close(two, got)
    with pytest.raises(UncertaintyError, match="confidence maps"):
        Lo.dust3r_conf_loss([pts], [logit, logit], [x], [valid])


def test_dust3r_conf_loss_float32_extremes_are_finite():
    logit = torch.tensor([[-1e30, -100.0, 0.0, 100.0, 1e30]]).requires_grad_(True)
    pts = torch.zeros(1, 5, 3, requires_grad=True)
    x = torch.tensor([0.0, 1e-3, 1.0, 1e3, 0.0]).view(1, 5, 1).expand(1, 5, 3)
    loss = Lo.dust3r_conf_loss(pts, logit, x, torch.ones(1, 5, dtype=torch.bool))
    grads = torch.autograd.grad(loss, (logit, pts))
    assert torch.isfinite(loss) and all(torch.isfinite(t).all() for t in grads)


# --------------------------------------------------------------------------- empty mask, safety


def _all_losses(seed, valid_override=None, dtype=F64):
    """Every loss on leaf tensors; returns {name: (loss, leaves)}."""
    p, x, v = _niw_view(seed, dtype=dtype)
    if valid_override is not None:
        v = valid_override(v)
    raw = torch.randn(1, *HW, 8, generator=_gen(seed), dtype=dtype, requires_grad=True)
    m = p.m.clone().requires_grad_(True)
    gate = p.gate.clone().requires_grad_(True)
    q = td.niw_params_from_raw(raw)
    out = {}
    cfg = Lo.NIWLossConfig(lambda_gate_tv=0.1)
    out["niw"] = (Lo.niw_loss(Trust3ROutput(m, q.kappa, q.nu, q.L, gate), x, v, cfg),
                  (raw, m, gate))
    out["niw_public"] = (Lo.niw_loss(Trust3ROutput(m, q.kappa, q.nu, q.L), x, v,
                                     Lo.NIWLossConfig(variant="public_code")), (raw, m))
    nraw = torch.randn(1, *HW, 3, 4, generator=_gen(seed), dtype=dtype, requires_grad=True)
    out["nig"] = (Lo.nig_loss(td.nig_params_from_raw(nraw), x, v), (nraw,))
    s = torch.randn(1, *HW, generator=_gen(seed), dtype=dtype, requires_grad=True)
    out["gauss"] = (Lo.gaussian_nll_loss(GaussianOutput(m, td.var_from_raw(s)), x, v), (m, s))
    out["dust3r"] = (Lo.dust3r_conf_loss(m, s, x, v), (m, s))
    return out


def test_empty_mask_gives_zero_loss_with_a_valid_graph():
    for name, (loss, leaves) in _all_losses(11, lambda v: torch.zeros_like(v)).items():
        assert loss.item() == 0.0, name
        assert loss.requires_grad, name
        grads = torch.autograd.grad(loss, leaves, allow_unused=True, retain_graph=True)
        assert all(g is None or torch.all(g == 0) for g in grads), name


def test_float32_losses_and_grads_finite_at_extreme_raw_values():
    raw = torch.tensor([-1e3, -50.0, 0.0, 50.0, 1e3])
    grid = torch.cartesian_prod(*[raw] * 8)[::13].float()  # (N, 8)
    n = grid.shape[0]
    raw = grid.view(1, n, 8).requires_grad_(True)
    q = td.niw_params_from_raw(raw)
    m = torch.zeros(1, n, 3, requires_grad=True)
    x = 10.0 * torch.randn(1, n, 3, generator=_gen(12))
    valid = torch.ones(1, n, dtype=torch.bool)
    for variant in td.VARIANTS:
        loss = Lo.niw_loss(Trust3ROutput(m, q.kappa, q.nu, q.L), x, valid,
                           Lo.NIWLossConfig(variant=variant))
        grads = torch.autograd.grad(loss, (raw, m), retain_graph=True)
        assert torch.isfinite(loss) and all(torch.isfinite(g).all() for g in grads), variant


# --------------------------------------------------------------------------- gradcheck


@pytest.mark.parametrize("name", ["niw", "niw_public", "nig", "gauss", "dust3r"])
def test_gradcheck_losses(name):
    loss, leaves = _all_losses(13)[name]
    leaves = tuple(t.detach().clone().requires_grad_(True) for t in leaves)
    p, x, v = _niw_view(13)

    def f(*ls):
        if name == "niw":
            raw, m, gate = ls
            q = td.niw_params_from_raw(raw)
            return Lo.niw_loss(Trust3ROutput(m, q.kappa, q.nu, q.L, gate), x, v,
                               Lo.NIWLossConfig(lambda_gate_tv=0.1))
        if name == "niw_public":
            raw, m = ls
            q = td.niw_params_from_raw(raw)
            return Lo.niw_loss(Trust3ROutput(m, q.kappa, q.nu, q.L), x, v,
                               Lo.NIWLossConfig(variant="public_code"))
        if name == "nig":
            return Lo.nig_loss(td.nig_params_from_raw(ls[0]), x, v)
        if name == "gauss":
            m, s = ls
            return Lo.gaussian_nll_loss(GaussianOutput(m, td.var_from_raw(s)), x, v)
        m, s = ls
        return Lo.dust3r_conf_loss(m, s, x, v)

    torch.testing.assert_close(f(*leaves), loss)  # f rebuilds exactly the loss under test
    assert torch.autograd.gradcheck(f, leaves)
