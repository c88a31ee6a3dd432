"""uncertainty.adapters: GTSAM noise models whiten like sqrt_info; MASt3R-SLAM weight layout."""

from __future__ import annotations

import numpy as np
import pytest

from uncertainty import adapters
from uncertainty import weights as W
from uncertainty.errors import UncertaintyError, UnknownNameError

gtsam = pytest.importorskip("gtsam")


def _spd(rng, d):
    A = rng.normal(size=(d, d))
    return A @ A.T + 0.1 * np.eye(d)


@pytest.mark.parametrize("d", [3, 6])
def test_gaussian_whitening_matches_sqrt_info(d):
    rng = np.random.default_rng(0)
    for _ in range(5):
        info = _spd(rng, d) * 1e4
        model = adapters.gtsam_noise_model(info)
        assert isinstance(model, gtsam.noiseModel.Gaussian)
        r = rng.normal(scale=0.01, size=d)
        e = model.whiten(r)
        np.testing.assert_allclose(e @ e, r @ info @ r, rtol=1e-10)
        if d == 3:
            U = W.sqrt_information(info[None])[0]
            np.testing.assert_allclose(np.linalg.norm(e), np.linalg.norm(U @ r), rtol=1e-10)


def test_weight_result_info_to_noise_model():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(4, 3)) + [0, 0, 2]
    res = W.compute("sensor", np.eye(3), {"points": pts}, {"points": pts})
    r = rng.normal(scale=1e-3, size=3)
    for k in range(4):
        e = adapters.gtsam_noise_model(res.info[k]).whiten(r)
        np.testing.assert_allclose(np.linalg.norm(e), np.linalg.norm(res.sqrt_info[k] @ r),
                                   rtol=1e-9)


@pytest.mark.parametrize("robust, k", [("huber", None), ("huber", 0.5), ("cauchy", None),
                                       ("cauchy", 1.0)])
def test_robust_wrapping_uses_requested_kernel(robust, k):
    info = np.diag([4.0, 9.0, 16.0])
    model = adapters.gtsam_noise_model(info, robust=robust, k=k)
    assert isinstance(model, gtsam.noiseModel.Robust)
    kernel = model.robust()
    threshold = adapters.ROBUST_KERNELS[robust] if k is None else k
    # Huber weight is 1 inside the threshold and k/|e| outside; Cauchy 1 / (1 + (e/k)^2).
    e = 3.0 * threshold
    expected = threshold / e if robust == "huber" else 1.0 / (1.0 + (e / threshold) ** 2)
    assert np.isclose(kernel.weight(e), expected)
    np.testing.assert_allclose(model.noise().whiten(np.ones(3)), [2.0, 3.0, 4.0])


def test_no_kernel_gives_the_gaussian_model():
    for robust in (None, "none"):
        model = adapters.gtsam_noise_model(np.diag([4.0, 9.0, 16.0]), robust=robust)
        assert not isinstance(model, gtsam.noiseModel.Robust)
        np.testing.assert_allclose(model.whiten(np.ones(3)), [2.0, 3.0, 4.0])


def test_noise_model_rejects_bad_information():
    with pytest.raises(UncertaintyError, match="positive definite"):
        adapters.gtsam_noise_model(np.zeros((3, 3)))
    with pytest.raises(UncertaintyError, match=r"\(3, 3\) or \(6, 6\)"):
        adapters.gtsam_noise_model(np.eye(4))
    with pytest.raises(UncertaintyError, match="symmetric"):
        adapters.gtsam_noise_model(np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]))
    with pytest.raises(UnknownNameError, match="cauchy, huber"):
        adapters.gtsam_noise_model(np.eye(3), robust="tukey")
    with pytest.raises(UncertaintyError, match="width k"):
        adapters.gtsam_noise_model(np.eye(3), robust="huber", k=0.0)


def test_mast3r_slam_weight_map_layout():
    H, Wd = 4, 5
    v = np.array([0, 1, 3, 3])
    u = np.array([0, 2, 4, 4])
    w = np.array([0.5, 2.0, 1.0, 3.0])
    out = adapters.mast3r_slam_weight_map(w, v, u, (H, Wd))
    assert out.shape == (H * Wd, 1) and out.dtype == np.float32
    grid = out[:, 0].reshape(H, Wd)  # inverse of MASt3R-SLAM's X.view(-1, .) flattening
    expected = np.zeros((H, Wd))
    expected[0, 0], expected[1, 2], expected[3, 4] = 0.5, 2.0, 3.0  # duplicate pixel: max
    np.testing.assert_array_equal(grid, expected.astype(np.float32))
    with pytest.raises(UncertaintyError, match="outside"):
        adapters.mast3r_slam_weight_map(w, v, u + 1, (H, Wd))
    with pytest.raises(UncertaintyError, match="finite"):
        adapters.mast3r_slam_weight_map(np.array([np.nan, 1, 1, 1]), v, u, (H, Wd))
