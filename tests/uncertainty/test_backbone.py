"""Tests of the embedded RGB-D backbone (uncertainty/backbone.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uncertainty.backbone import (
    BackboneConfig,
    RGBDBackbone,
    fill_depth_holes,
    rgb_to_tensor,
    unproject_depth,
)
from uncertainty.errors import UncertaintyError

torch.set_num_threads(1)

K = np.array([[260.0, 0.0, 159.5], [0.0, 255.0, 119.5], [0.0, 0.0, 1.0]])
TINY = BackboneConfig(c2=4, c4=8, c8=8, c1=4)


def test_fill_depth_holes_keeps_valid_and_fills_holes():
    rng = np.random.default_rng(0)
    depth = torch.from_numpy(rng.uniform(1.0, 3.0, (2, 48, 64)).astype(np.float32))
    depth[0, 10:30, 20:50] = 0.0
    depth[1] = 0.0  # no reading at all
    filled = fill_depth_holes(depth, default=2.5)
    keep = depth > 0
    assert torch.equal(filled[keep], depth[keep])
    assert (filled[0] > 0).all()
    hole = filled[0, 10:30, 20:50]
    assert hole.min() >= 1.0 and hole.max() <= 3.0
    assert torch.allclose(filled[1], torch.full_like(filled[1], 2.5))


def test_fill_depth_holes_recovers_constant_plane():
    depth = torch.full((1, 40, 56), 1.7)
    depth[0, 5:35, 10:40] = 0.0
    assert torch.allclose(fill_depth_holes(depth), torch.full_like(depth, 1.7))


def test_unproject_depth_inverts_the_pinhole_projection():
    # Independent reference: K^-1 [u, v, 1]^T z per pixel (pixel centres at integers), and
    # projecting the points back with K lands on the pixel grid.
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 4.0, (240, 320)).astype(np.float32)
    ours = unproject_depth(torch.from_numpy(depth)[None], torch.from_numpy(K)[None].float())
    ours = ours[0].numpy().astype(np.float64)
    v, u = np.mgrid[:240, :320]
    pix = np.stack([u, v, np.ones_like(u)], axis=-1).astype(np.float64)
    ref = (pix @ np.linalg.inv(K).T) * depth[..., None].astype(np.float64)
    np.testing.assert_allclose(ours, ref, rtol=1e-6, atol=1e-6)
    back = ours @ K.T
    np.testing.assert_allclose(back[..., :2] / back[..., 2:], pix[..., :2], atol=1e-3)


def _inputs(B=2, H=48, W=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(B, 3, H, W, generator=g)
    depth = 1.0 + 2.0 * torch.rand(B, H, W, generator=g)
    depth[:, 5:15, 5:25] = 0.0
    Kt = torch.from_numpy(K).float().expand(B, 3, 3).clone()
    return rgb, depth, Kt


def test_forward_shapes_and_initial_output_is_the_filled_prior():
    torch.manual_seed(0)
    model = RGBDBackbone(TINY).eval()
    rgb, depth, Kt = _inputs()
    out = model(rgb, depth, Kt)
    assert out.points.shape == (2, 48, 64, 3)
    assert out.depth.shape == out.conf_logit.shape == (2, 48, 64)
    assert out.enc.shape == out.dec.shape == (2, TINY.c8, 6, 8)
    assert out.features.shape == (2, TINY.feature_channels, 6, 8)
    # Zero-initialised output layer: depth = hole-filled sensor depth, conf = 2.
    prior = fill_depth_holes(depth).clamp(TINY.min_depth, TINY.max_depth)
    torch.testing.assert_close(out.depth, prior)
    torch.testing.assert_close(out.points, unproject_depth(prior, Kt))
    torch.testing.assert_close(out.conf, torch.full_like(out.conf, 2.0))


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    model = RGBDBackbone(TINY)
    rgb, depth, Kt = _inputs()
    out = model(rgb, depth, Kt)
    (out.points.square().mean() + out.conf_logit.mean()).backward()
    assert model.out.weight.grad.abs().sum() > 0
    # After one step on the output layer, the stem receives gradient too.
    with torch.no_grad():
        model.out.weight.normal_(std=0.1)
    model.zero_grad()
    out = model(rgb, depth, Kt)
    (out.points.square().mean() + out.conf_logit.mean()).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert model.enc2.weight.grad.abs().sum() > 0


def test_refined_depth_stays_in_range_and_within_residual_bound():
    torch.manual_seed(0)
    model = RGBDBackbone(TINY).eval()
    with torch.no_grad():
        model.out.bias[0] = 50.0  # saturate the residual
    rgb, depth, Kt = _inputs()
    out = model(rgb, depth, Kt)
    prior = fill_depth_holes(depth).clamp(TINY.min_depth, TINY.max_depth)
    ratio = out.depth / prior
    assert (ratio <= np.exp(TINY.max_residual) * (1 + 1e-5)).all()
    assert (out.depth <= TINY.max_depth).all() and (out.depth >= TINY.min_depth).all()


def test_bad_shapes_raise():
    model = RGBDBackbone(TINY)
    rgb, depth, Kt = _inputs(H=50, W=64)
    with pytest.raises(UncertaintyError, match="multiples of 8"):
        model(rgb, depth, Kt)
    rgb, depth, Kt = _inputs()
    with pytest.raises(UncertaintyError, match="K must be"):
        model(rgb, depth, Kt[:1])
    with pytest.raises(UncertaintyError, match="expected rgb"):
        model(rgb[:, :2], depth, Kt)


def test_rgb_to_tensor_layout():
    img = np.zeros((4, 5, 3), np.uint8)
    img[..., 0] = 255
    t = rgb_to_tensor(img)
    assert t.shape == (1, 3, 4, 5)
    assert float(t[0, 0].min()) == 1.0 and float(t[0, 1:].max()) == 0.0
