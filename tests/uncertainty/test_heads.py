"""Trust3R heads: shapes, exact identity initialisation, gradcheck, MC dropout, a short fit."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn
from torch.func import functional_call

from uncertainty import heads as H
from uncertainty.errors import UncertaintyError, UnknownNameError
from uncertainty.losses import niw_loss
from uncertainty.torch_dist import niw_decompose

torch.set_num_threads(1)
F64 = torch.float64
B, C, h, w, f = 1, 4, 3, 3, 2  # gradcheck size: H = W = 6


def _features(dtype=torch.float32, seed=0, batch=B, hw=(h, w)) -> torch.Tensor:
    return torch.randn(batch, C, *hw, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def _points(dtype=torch.float32, seed=1, batch=B, hw=(h * f, w * f)) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, *hw, 3, generator=g, dtype=dtype) + torch.tensor(
        [0.0, 0.0, 2.0], dtype=dtype
    )


def _config(mode="pixel_shuffle", **kw) -> H.HeadConfig:
    return H.HeadConfig(in_channels=C, hidden=5, num_layers=2, upsample=f, upsample_mode=mode,
                        **kw)


@torch.no_grad()
def _perturb(module: nn.Module, scale: float = 0.3, seed: int = 2) -> nn.Module:
    """Move every parameter off its initial value, so no gradient is identically zero."""
    g = torch.Generator().manual_seed(seed)
    for p in module.parameters():
        p.add_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return module


# --------------------------------------------------------------------------- config, shapes


def test_head_config_validation():
    with pytest.raises(UnknownNameError, match="bilinear, pixel_shuffle"):
        H.HeadConfig(in_channels=4, upsample_mode="nearest")
    with pytest.raises(UncertaintyError, match="dropout"):
        H.HeadConfig(in_channels=4, dropout=1.0)
    with pytest.raises(UncertaintyError, match="upsample"):
        H.HeadConfig(in_channels=4, upsample=0)
    with pytest.raises(AttributeError):
        H.HeadConfig(in_channels=4).hidden = 3  # frozen


@pytest.mark.parametrize("mode", H.UPSAMPLE_MODES)
def test_conv_head_shapes_and_zero_output_at_init(mode):
    head = H.ConvHead(_config(mode), out_channels=7)
    y = head(_features())
    assert y.shape == (B, 7, h * f, w * f)
    assert torch.equal(y, torch.zeros_like(y))
    assert head(_features(), out_hw=(5, 7)).shape == (B, 7, 5, 7)
    with pytest.raises(UncertaintyError, match=r"expected \(B, 4, h, w\)"):
        head(torch.zeros(1, 3, h, w))


def test_niw_head_outputs_valid_parameters_and_starts_at_raw_zero():
    head = H.NIWHead(_config())
    p = head(_features(batch=2))
    assert p.kappa.shape == p.nu.shape == (2, h * f, w * f)
    assert p.L.shape == (2, h * f, w * f, 3, 3)
    log2 = float(np.log(2.0))
    torch.testing.assert_close(p.kappa, torch.full_like(p.kappa, log2 + 1e-6))
    torch.testing.assert_close(p.nu, torch.full_like(p.nu, 4 + log2 + 1e-6))
    p = _perturb(head, scale=2.0)(_features(batch=2))
    assert torch.all(p.kappa > 0) and torch.all(p.nu > 4)
    assert torch.all(torch.triu(p.L, diagonal=1) == 0)
    assert torch.all(torch.diagonal(p.L, dim1=-2, dim2=-1) > 0)


def test_nig_and_hetero_heads_start_at_backbone_points():
    X0 = _points()
    nig = H.NIGHead(_config())(_features(), X0)
    assert torch.equal(nig.gamma, X0)
    assert nig.v.shape == nig.alpha.shape == nig.beta.shape == X0.shape
    assert torch.all(nig.alpha > 1)
    for per_axis, shape in ((False, X0.shape[:-1]), (True, X0.shape)):
        out = H.HeteroHead(_config(), per_axis=per_axis)(_features(), X0)
        assert out.mean is X0 and out.var.shape == shape
        torch.testing.assert_close(out.var, torch.full(shape, float(np.log(2.0)) + 1e-8))


# --------------------------------------------------------------------------- identity init


@pytest.mark.parametrize("extra", [False, True])
def test_separable_smoothing_is_exact_identity_at_init(extra):
    smooth = H.SeparableSmoothing(3, extra_pointwise=extra)
    x = torch.randn(2, 3, 9, 11, generator=torch.Generator().manual_seed(3))
    assert torch.equal(smooth(x), x)
    k = smooth.depthwise.weight
    assert k.shape == (3, 1, 3, 3) and k[:, 0, 1, 1].eq(1).all() and k.abs().sum() == 3
    _perturb(smooth)
    assert not torch.allclose(smooth(x), x)


@pytest.mark.parametrize("mode", H.UPSAMPLE_MODES)
@pytest.mark.parametrize("extra", [False, True])
def test_gated_residual_first_forward_returns_x0_exactly(mode, extra):
    head = H.GatedResidualHead(H.GatedResidualConfig(_config(mode), extra_pointwise=extra))
    X0 = _points(batch=2)
    out = head(_features(batch=2), X0)
    assert torch.equal(out.m, X0)
    assert torch.equal(out.delta, torch.zeros_like(X0))
    assert torch.equal(out.gate, torch.full(X0.shape[:-1], 0.5))
    # After a change of the residual branch, m moves: the identity is not structural.
    _perturb(head.head.output)
    assert not torch.allclose(head(_features(batch=2), X0).m, X0)


def test_trust3r_head_outputs_and_ablation():
    X0 = _points()
    cfg = H.Trust3RConfig(_config())
    out = H.Trust3RHead(cfg)(_features(), X0)
    assert torch.equal(out.m, X0)
    assert out.gate.shape == X0.shape[:-1]
    assert out.L.shape == X0.shape[:-1] + (3, 3)
    ablation = H.Trust3RHead(H.Trust3RConfig(_config(), gated_residual=False))
    assert ablation.mean is None
    out = _perturb(ablation)(_features(), X0)
    assert out.m is X0 and out.gate is None
    with pytest.raises(UncertaintyError, match=r"\(B, H, W, 3\)"):
        ablation(_features(), X0[..., :2])


def test_smoothing_acts_on_the_mean_path_only():
    head = H.Trust3RHead(H.Trust3RConfig(_config()))
    assert not any(isinstance(m, H.SeparableSmoothing) for m in head.niw.modules())
    _perturb(head)
    feats, X0 = _features(), _points()
    before = head(feats, X0)
    with torch.no_grad():
        for m in head.mean.modules():
            if isinstance(m, H.SeparableSmoothing):
                m.reset_to_identity()
    after = head(feats, X0)
    assert not torch.allclose(before.m, after.m)
    for name in ("kappa", "nu", "L"):
        assert torch.equal(getattr(before, name), getattr(after, name))


# --------------------------------------------------------------------------- gradcheck


def _as_tuple(out):
    fields = [getattr(out, n) for n in ("m", "gamma", "mean", "kappa", "nu", "L", "v", "alpha",
                                       "beta", "var", "gate", "delta") if hasattr(out, n)]
    return tuple(t for t in fields if t is not None)


HEADS = {
    "niw": lambda mode: H.NIWHead(_config(mode)),
    "nig": lambda mode: H.NIGHead(_config(mode)),
    "hetero": lambda mode: H.HeteroHead(_config(mode), per_axis=True),
    "gated": lambda mode: H.GatedResidualHead(H.GatedResidualConfig(_config(mode),
                                                                    extra_pointwise=True)),
    "trust3r": lambda mode: H.Trust3RHead(H.Trust3RConfig(_config(mode))),
}


def _call(head, feats, X0):
    return head(feats) if isinstance(head, H.NIWHead) else head(feats, X0)


@pytest.mark.parametrize("mode", H.UPSAMPLE_MODES)
@pytest.mark.parametrize("name", sorted(HEADS))
def test_gradcheck_heads_wrt_inputs_and_parameters(name, mode):
    head = _perturb(HEADS[name](mode).double()).eval()
    feats = _features(F64).requires_grad_(True)
    X0 = _points(F64).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: _as_tuple(_call(head, a, b)), (feats, X0))

    names, values = zip(*[(k, v.detach().clone().requires_grad_(True))
                          for k, v in head.named_parameters()])

    def by_params(*params):
        out = functional_call(head, dict(zip(names, params)), (feats.detach(), X0.detach())
                              if not isinstance(head, H.NIWHead) else (feats.detach(),))
        # Outputs that do not depend on the parameters (HeteroHead's mean = X0) are left out:
        # fast-mode gradcheck mishandles outputs that do not require grad.
        return tuple(t for t in _as_tuple(out) if t.requires_grad)

    assert torch.autograd.gradcheck(by_params, values, fast_mode=True)


# --------------------------------------------------------------------------- gate TV


def test_gate_tv_matches_numpy_and_respects_mask():
    g = torch.rand(2, 5, 6, generator=torch.Generator().manual_seed(4), dtype=F64)
    a = g.numpy()
    dy, dx = np.abs(np.diff(a, axis=1)), np.abs(np.diff(a, axis=2))
    ref = (dy.sum() + dx.sum()) / (dy.size + dx.size)
    assert H.gate_tv(g).item() == pytest.approx(ref, rel=1e-12)
    valid = torch.ones(2, 5, 6, dtype=torch.bool)
    valid[:, :, 3:] = False
    vy, vx = dy[:, :, :3], dx[:, :, :2]
    ref_masked = (vy.sum() + vx.sum()) / (vy.size + vx.size)
    assert H.gate_tv(g, valid).item() == pytest.approx(ref_masked, rel=1e-12)
    assert H.gate_tv(torch.full((1, 4, 4), 0.3)).item() == 0.0
    empty = H.gate_tv(g.requires_grad_(True), torch.zeros_like(valid))
    assert empty.item() == 0.0
    empty.backward()
    assert torch.all(g.grad == 0)
    assert torch.autograd.gradcheck(lambda t: H.gate_tv(t, valid), (g.detach().requires_grad_(),))


# --------------------------------------------------------------------------- MC dropout


def test_mc_dropout_is_stochastic_only_when_enabled():
    head = _perturb(H.Trust3RHead(H.Trust3RConfig(_config(dropout=0.5)))).eval()
    feats, X0 = _features(), _points()
    a, b = head(feats, X0), head(feats, X0)
    assert torch.equal(a.kappa, b.kappa) and torch.equal(a.m, b.m)
    n = H.set_mc_dropout(head, True)
    assert n == 4  # two blocks in each of the two heads
    torch.manual_seed(0)
    a, b = head(feats, X0), head(feats, X0)
    assert not torch.equal(a.kappa, b.kappa) and not torch.equal(a.m, b.m)
    assert not head.niw.head.trunk[0].training  # convs stay in eval mode
    H.set_mc_dropout(head, False)
    assert torch.equal(head(feats, X0).kappa, head(feats, X0).kappa)


# --------------------------------------------------------------------------- behaviour


def test_niw_head_learns_larger_variance_where_noise_is_larger():
    """Right half of the image has 10x the noise sigma; fresh noise every step."""
    torch.manual_seed(0)
    hh, ww, up = 4, 4, 4
    feats = torch.zeros(1, C, hh, ww)
    feats[:, 0, :, ww // 2:] = 1.0  # the only cue: which half a pixel lies in
    feats[:, 1] = 1.0
    sigma = torch.full((1, hh * up, ww * up), 0.02)
    sigma[..., (ww // 2) * up:] = 0.2
    head = H.Trust3RHead(H.Trust3RConfig(
        H.HeadConfig(in_channels=C, hidden=16, upsample=up), gated_residual=False))
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    X0 = torch.zeros(1, hh * up, ww * up, 3)
    valid = torch.ones(1, hh * up, ww * up, dtype=torch.bool)
    losses = []
    for _ in range(300):
        x = X0 + sigma.unsqueeze(-1) * torch.randn_like(X0)
        loss = niw_loss(head(feats, X0), x, valid)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-30:]) < losses[0] - 0.15
    with torch.no_grad():
        out = head(feats, X0)
    var = niw_decompose(out.kappa, out.nu, out.L).readout("total") / 3  # per-axis m^2
    left, right = var[..., : (ww // 2) * up].mean().item(), var[..., (ww // 2) * up:].mean().item()
    assert right / left > 20.0
    # Roughly calibrated: within a factor 3 of the true per-axis variance.
    assert 0.02**2 / 3 < left < 3 * 0.02**2
    assert 0.2**2 / 3 < right < 3 * 0.2**2


@pytest.mark.parametrize("mode", ["pixel_shuffle", "bilinear"])
def test_conv_head_projection_equals_conv_then_upsampling(mode):
    """The fused projection + shuffle equals a 1x1 conv followed by nn.PixelShuffle (or
    bilinear upsampling), with trained-like (non-zero) output weights."""
    torch.manual_seed(0)
    cfg = H.HeadConfig(in_channels=6, hidden=5, num_layers=1, upsample=4, upsample_mode=mode)
    head = H.ConvHead(cfg, 3)
    nn.init.normal_(head.output.weight)
    nn.init.normal_(head.output.bias)
    x = torch.randn(2, 6, 3, 5)
    ref = head.output(head.trunk(x))
    if mode == "pixel_shuffle":
        ref = nn.PixelShuffle(4)(ref)
    else:
        ref = torch.nn.functional.interpolate(ref, scale_factor=4, mode="bilinear",
                                              align_corners=False)
    torch.testing.assert_close(head(x), ref, rtol=1e-5, atol=1e-5)


def test_fine_feature_path_starts_at_zero_standardises_and_checks_its_input():
    torch.manual_seed(1)
    cfg = H.HeadConfig(in_channels=6, hidden=5, num_layers=1, upsample=4, fine_channels=3,
                       fine_hidden=4)
    head = H.ConvHead(cfg, 2)
    x, fine = torch.randn(2, 6, 3, 5), 10.0 + 5.0 * torch.randn(2, 3, 12, 20)
    assert torch.count_nonzero(head(x, fine=fine)) == 0  # both output layers start at zero
    head.set_fine_statistics(fine)
    z = (fine - head.fine_mean) * head.fine_scale
    torch.testing.assert_close(z.mean(dim=(0, 2, 3)), torch.zeros(3), atol=1e-5, rtol=0)
    torch.testing.assert_close(z.std(dim=(0, 2, 3)), torch.ones(3), atol=1e-4, rtol=0)
    # The fine path reaches the output once its last layer is non-zero, pixel by pixel.
    nn.init.normal_(head.fine_out.weight)
    y = head(x, fine=fine)
    fine2 = fine.clone()
    fine2[0, :, 7, 9] += 3.0
    diff = (head(x, fine=fine2) - y).abs().sum(1)
    assert diff[0, 7, 9] > 0 and torch.count_nonzero(diff) == 1
    with pytest.raises(UncertaintyError, match="without the backbone's full-resolution"):
        head(x)
    with pytest.raises(UncertaintyError, match=r"expected \(B=2, 3, H, W\)"):
        head(x, fine=fine[:, :2])
    with pytest.raises(UncertaintyError, match="output size asked"):
        head(x, out_hw=(10, 10), fine=fine)
