"""Ray-basis NIW covariance, closed-form Cholesky, full-resolution cues, regression loss."""

from __future__ import annotations

import pytest
import torch

from uncertainty.backbone import CUE_CHANNELS, CUE_HOLE_REACH, CUE_NAMES, pixel_cues
from uncertainty.heads import (
    HeadConfig,
    Trust3RConfig,
    Trust3RHead,
    cholesky3,
    fine_input,
    ray_rotation,
    to_camera_basis,
)
from uncertainty.losses import NIWLossConfig, niw_loss_terms


def _rays(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(n, 3, generator=g, dtype=torch.float64)
    p[:, 2] = p[:, 2].abs() + 0.3
    return p


def test_ray_rotation_maps_the_optical_axis_onto_the_ray():
    p = _rays(200)
    R = ray_rotation(p)
    d = p / p.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(R[..., :, 2], d)
    eye = torch.eye(3, dtype=torch.float64).expand(200, 3, 3)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(200, dtype=torch.float64))
    # The centre pixel's ray is the optical axis: no rotation.
    torch.testing.assert_close(ray_rotation(torch.tensor([[0.0, 0.0, 2.0]])), torch.eye(3)[None])


def test_cholesky3_matches_lapack_and_has_correct_gradients():
    g = torch.Generator().manual_seed(1)
    A = torch.randn(50, 3, 3, generator=g, dtype=torch.float64)
    S = A @ A.transpose(-1, -2) + 0.05 * torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(cholesky3(S), torch.linalg.cholesky(S))
    S0 = S[:3].clone().requires_grad_(True)
    # Differentiate through a symmetric parameterisation (the function reads the lower half).
    assert torch.autograd.gradcheck(lambda s: cholesky3(0.5 * (s + s.transpose(-1, -2))), (S0,))


def test_ray_basis_covariance_is_the_rotated_one():
    p = _rays(64, seed=2)
    g = torch.Generator().manual_seed(3)
    L = torch.tril(torch.randn(64, 3, 3, generator=g, dtype=torch.float64))
    L.diagonal(dim1=-2, dim2=-1).abs_().add_(0.1)
    Lc = to_camera_basis(L, p)
    R = ray_rotation(p)
    torch.testing.assert_close(Lc @ Lc.transpose(-1, -2),
                               R @ L @ L.transpose(-1, -2) @ R.transpose(-1, -2))
    assert torch.all(torch.triu(Lc, diagonal=1) == 0)
    assert torch.all(Lc.diagonal(dim1=-2, dim2=-1) > 0)


def test_ray_basis_head_puts_an_axial_psi_along_each_pixels_ray():
    """A head whose ray-basis Psi is elongated along its third axis predicts, in the camera
    frame, a Psi whose major axis is the pixel's viewing ray, also at the image corners."""
    torch.manual_seed(0)
    head = Trust3RHead(Trust3RConfig(HeadConfig(in_channels=4, hidden=8, upsample=8),
                                     ray_basis=True, shared_trunk=True))
    with torch.no_grad():  # raw L diagonal: softplus(raw); make the third axis 10x longer
        head.joint.output.bias.zero_()
        f2 = 64
        for ch, val in ((2, -4.0), (3, -4.0), (4, 2.0)):  # l00, l11, l22 (NIW_RAW_CHANNELS)
            head.joint.output.bias[ch * f2:(ch + 1) * f2] = val
    H, W = 24, 32
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32),
                          torch.arange(W, dtype=torch.float32), indexing="ij")
    z = torch.full((H, W), 2.0)
    X0 = torch.stack([(u - 16) / 20 * z, (v - 12) / 20 * z, z], -1)[None]
    out = head(torch.zeros(1, 4, 3, 4), X0)
    Psi = out.L @ out.L.transpose(-1, -2)
    major = torch.linalg.eigh(Psi)[1][..., -1]
    ray = X0 / X0.norm(dim=-1, keepdim=True)
    cos = (major * ray).sum(-1).abs()
    assert cos.min() > 0.999


def test_pixel_cues_channels():
    depth = torch.full((1, 40, 50), 2.0)
    depth[0, 10:20, 10:20] = 0.0  # a hole
    depth[0, :, 35:] = 3.0  # a step
    z = depth.clone()
    z[depth == 0] = 2.0
    v, u = torch.meshgrid(torch.arange(40.0), torch.arange(50.0), indexing="ij")
    pts = torch.stack([(u - 25) / 50 * z[0], (v - 20) / 50 * z[0], z[0]], -1)[None]
    cues = pixel_cues(depth, z, pts)
    assert cues.shape == (1, CUE_CHANNELS, 40, 50) and len(CUE_NAMES) == CUE_CHANNELS
    c = dict(zip(CUE_NAMES, cues[0]))
    assert torch.equal(c["measured"], (depth[0] > 0).float())
    hd = c["hole_distance"]
    assert hd[15, 15] < 0 < hd[15, 21]  # inside the hole negative, outside positive
    assert hd[15, 21] < hd[15, 25] <= 1.0  # grows away from the hole
    assert hd[39, 0] == pytest.approx(1.0)  # far from any hole: saturated
    assert hd.min() >= -1.0 and CUE_HOLE_REACH > 1
    assert c["depth_gradient"][5, 34] > 0.1 and c["depth_gradient"][5, 5] == 0
    torch.testing.assert_close(c["log_depth"][0, 0], torch.log(torch.tensor(2.0)))
    # centre pixel looks straight ahead
    assert abs(float(c["ray_x"][20, 25])) < 1e-6 and abs(float(c["ray_y"][20, 25])) < 1e-6
    assert float(c["ray_x"][20, 0]) < 0


def test_fine_input_sources():
    fine, cues = torch.zeros(2, 8, 4, 4), torch.ones(2, 7, 4, 4)
    assert fine_input("features", fine, cues) is fine
    assert fine_input("cues", fine, cues) is cues
    both = fine_input("both", fine, cues)
    assert both.shape == (2, 15, 4, 4) and both[:, 8:].eq(1).all()
    with pytest.raises(Exception, match="valid"):
        fine_input("nope", fine, cues)


def test_regression_term_is_the_mean_relative_error():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 5, 6, 3, generator=g, dtype=torch.float64)
    x[..., 2] = x[..., 2].abs() + 1.0
    m = x + 0.01 * torch.randn(x.shape, generator=g, dtype=torch.float64)
    kappa = torch.ones(2, 5, 6, dtype=torch.float64)
    nu = torch.full((2, 5, 6), 6.0, dtype=torch.float64)
    L = 0.1 * torch.eye(3, dtype=torch.float64).expand(2, 5, 6, 3, 3)
    valid = torch.ones(2, 5, 6, dtype=torch.bool)
    valid[0, 0] = False

    class P:
        pass

    p = P()
    p.m, p.kappa, p.nu, p.L, p.gate = m, kappa, nu, L, None
    base = niw_loss_terms(p, x, valid, NIWLossConfig())
    assert base.regression is None
    t = niw_loss_terms(p, x, valid, NIWLossConfig(lambda_reg=2.0))
    want = ((m - x).norm(dim=-1) / x[..., 2])[valid].mean()
    torch.testing.assert_close(t.regression, want)
    torch.testing.assert_close(t.total, base.total + 2.0 * want)
    rel = niw_loss_terms(p, x, valid, NIWLossConfig(evidence_scale="relative"))
    want_evi = ((m - x).square().sum(-1) * (kappa + nu) / x[..., 2].square())[valid].mean()
    torch.testing.assert_close(rel.evidence, want_evi)
    with pytest.raises(Exception, match="valid"):
        NIWLossConfig(evidence_scale="nope")
