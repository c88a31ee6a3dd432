"""uncertainty.robust against independent references: GTSAM's own M-estimators and robust
noise models, an explicit numpy Cholesky for the whitening."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from uncertainty.errors import UncertaintyError, UnknownNameError
from uncertainty.robust import (
    DEFAULT_K,
    RobustKernel,
    check_information,
    gtsam_mestimator,
    gtsam_robust,
    information_norm,
    resolve_kernel,
    robust_loss,
    robust_weight,
    sqrt_information,
    whiten,
    whiten_jacobian,
)

GTSAM_KERNELS = {RobustKernel.HUBER: gtsam.noiseModel.mEstimator.Huber,
                 RobustKernel.CAUCHY: gtsam.noiseModel.mEstimator.Cauchy}
# Residuals across the kernels' transition, both sides of k, 0 and far tails.
D = np.concatenate([[0.0, 1e-12, 1e-6], np.linspace(0.01, 6.0, 97), [10.0, 1e3, 1e6]])


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def random_info(rng, m: int) -> np.ndarray:
    """(m, 3, 3) symmetric positive definite, condition up to ~1e3, m^-2."""
    A = rng.normal(size=(m, 3, 3))
    Q, _ = np.linalg.qr(A)
    lam = 10.0 ** rng.uniform(0, 3, size=(m, 3)) * 1e4
    return Q @ (lam[:, :, None] * np.swapaxes(Q, 1, 2))


@pytest.mark.parametrize("kernel", [RobustKernel.HUBER, RobustKernel.CAUCHY])
@pytest.mark.parametrize("k", [0.3, 1.345, 2.3849, 5.0])
def test_weight_and_loss_match_gtsam_mestimators(kernel, k):
    ref = GTSAM_KERNELS[kernel].Create(k)
    np.testing.assert_allclose(robust_weight(kernel, D, k), [ref.weight(x) for x in D],
                               rtol=1e-12, atol=0)
    np.testing.assert_allclose(robust_loss(kernel, D, k), [ref.loss(x) for x in D],
                               rtol=1e-12, atol=0)
    # The factory builds the same estimator.
    built = gtsam_mestimator(kernel.value, k)
    assert [built.weight(x) for x in D] == [ref.weight(x) for x in D]


@pytest.mark.parametrize("kernel", [RobustKernel.HUBER, RobustKernel.CAUCHY])
def test_weight_is_derivative_of_loss_over_distance(kernel):
    """IRLS identity w(d) = rho'(d) / d, by central differences."""
    d, k, h = np.linspace(0.05, 8.0, 200), 1.7, 1e-6
    drho = (robust_loss(kernel, d + h, k) - robust_loss(kernel, d - h, k)) / (2 * h)
    away = np.abs(d - k) > 2 * h  # Huber's rho'' jumps at k
    np.testing.assert_allclose(robust_weight(kernel, d, k)[away], (drho / d)[away], rtol=1e-6)


@pytest.mark.parametrize("kernel", [None, RobustKernel.NONE])
def test_no_kernel_is_least_squares(kernel):
    np.testing.assert_array_equal(robust_weight(kernel, D, 1.0), np.ones_like(D))
    np.testing.assert_array_equal(robust_loss(kernel, D, 1.0), 0.5 * D**2)
    assert robust_weight(kernel, np.zeros((2, 3)), 1.0).shape == (2, 3)


def test_kernel_names_resolve_and_unknown_names_list_the_valid_ones():
    assert resolve_kernel("Huber") is RobustKernel.HUBER
    assert resolve_kernel(RobustKernel.CAUCHY) is RobustKernel.CAUCHY
    assert resolve_kernel(None) is None and resolve_kernel("none") is RobustKernel.NONE
    assert RobustKernel.HUBER == "huber" and f"{RobustKernel.CAUCHY}" == "cauchy"
    with pytest.raises(UnknownNameError, match="'tukey'; valid: cauchy, huber, none"):
        resolve_kernel("tukey")
    assert set(DEFAULT_K) == {RobustKernel.HUBER, RobustKernel.CAUCHY}
    assert DEFAULT_K["huber"] == 1.345  # a StrEnum key is found by its string
    with pytest.raises(UncertaintyError, match="no GTSAM M-estimator"):
        gtsam_mestimator("none")
    for bad in (0.0, -1.0, np.nan, np.inf, True):
        with pytest.raises(UncertaintyError, match="width k"):
            gtsam_mestimator("huber", bad)


def test_whitening_matches_explicit_cholesky(rng):
    m = 50
    info = random_info(rng, m)
    r = rng.normal(scale=0.01, size=(m, 3))
    J = rng.normal(size=(m, 3, 6))
    U = sqrt_information(info)
    for n in range(m):
        L = np.linalg.cholesky(info[n])  # info = L L^T, upper factor U = L^T
        np.testing.assert_allclose(U[n], L.T, rtol=1e-10, atol=1e-10 * np.abs(L).max())
    e = whiten(U, r)
    np.testing.assert_allclose(e, np.stack([U[n] @ r[n] for n in range(m)]), rtol=1e-12)
    np.testing.assert_allclose(whiten_jacobian(U, J), np.stack([U[n] @ J[n] for n in range(m)]),
                               rtol=1e-12)
    d, info_r = information_norm(info, r)
    maha = np.array([np.sqrt(r[n] @ info[n] @ r[n]) for n in range(m)])
    np.testing.assert_allclose(d, maha, rtol=1e-10)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), maha, rtol=1e-9)
    np.testing.assert_allclose(info_r, np.einsum("mab,mb->ma", info, r), rtol=1e-12)


@pytest.mark.parametrize("kernel", ["huber", "cauchy", "none", None])
def test_gtsam_robust_noise_model_whitens_and_reweighs_like_the_numpy_kernels(rng, kernel):
    info = random_info(rng, 1)[0]
    k = 1.5
    base = gtsam.noiseModel.Gaussian.Information(info)
    model = gtsam_robust(base, kernel, k)
    if kernel in (None, "none"):
        assert model is base
        return
    assert isinstance(model, gtsam.noiseModel.Robust)
    U = sqrt_information(info)
    for scale in (0.002, 0.01, 0.05):  # whitened norms below and above k
        r = rng.normal(scale=scale, size=3)
        e = U @ r
        d = float(np.linalg.norm(e))
        np.testing.assert_allclose(model.noise().whiten(r), e, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(model.unweightedWhiten(r), e, rtol=1e-10, atol=1e-12)
        w = float(robust_weight(resolve_kernel(kernel), d, k))
        assert model.weight(e) == pytest.approx(w, rel=1e-12)  # GTSAM's weight of e
        # Robust whitening (GTSAM's IRLS): U r scaled by sqrt(w(||U r||)).
        np.testing.assert_allclose(model.whiten(r), np.sqrt(w) * e, rtol=1e-10, atol=1e-14)
        # WhitenSystem, as a factor's linearisation runs it: A = sqrt(w) U dr/dx and
        # b = -sqrt(w) U r; the factor's error is rho(||U r||).
        factor = gtsam.PriorFactorVector(1, np.zeros(3), model)
        values = gtsam.Values()
        values.insert(1, r)
        A, b = factor.linearize(values).jacobian()
        np.testing.assert_allclose(A, np.sqrt(w) * U, rtol=1e-10, atol=1e-10 * np.abs(U).max())
        np.testing.assert_allclose(b, -np.sqrt(w) * e, rtol=1e-10, atol=1e-14)
        rho = float(robust_loss(resolve_kernel(kernel), d, k))
        assert factor.error(values) == pytest.approx(rho, rel=1e-12)


def test_check_information_rules():
    np.testing.assert_array_equal(check_information(np.diag([1.0, 2.0, 3.0])),
                                  np.diag([1.0, 2.0, 3.0]))
    with pytest.raises(UncertaintyError, match=r"info: expected shape \(6, 6\), got \(3, 3\)"):
        check_information(np.eye(3), shapes=((6, 6),), name="info")
    with pytest.raises(UncertaintyError, match="finite"):
        check_information(np.full((3, 3), np.nan))
    with pytest.raises(UncertaintyError, match="symmetric"):
        check_information(np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]))
    with pytest.raises(UncertaintyError, match="positive definite"):
        check_information(-np.eye(6))
