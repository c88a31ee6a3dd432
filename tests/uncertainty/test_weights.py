"""uncertainty.weights against independent references: np.linalg inverses and Cholesky,
per-point Student-t IRLS formulas, frame-rotation invariance, and robustness to bad input."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from uncertainty import niw
from uncertainty import weights as W
from uncertainty.errors import UncertaintyError, UnknownNameError
from uncertainty.prediction import Prediction


def _rot(seed):
    return Rotation.random(random_state=seed).as_matrix()


def _niw_pred(rng, n, spread=0.7):
    kappa, nu, L = niw.params_from_raw(rng.normal(scale=spread, size=(n, 8)))
    points = rng.normal(scale=0.5, size=(n, 3)) + [0.0, 0.0, 2.0]
    var = rng.uniform(1e-4, 1e-2, size=n)
    A = rng.normal(scale=0.05, size=(n, 3, 3))
    cov = A @ np.swapaxes(A, 1, 2) + 1e-4 * np.eye(3)
    return {"points": points, "kappa": kappa, "nu": nu, "L": L, "conf": 1 + 4 * rng.random(n),
            "var": var, "cov": cov, "valid": np.ones(n, dtype=bool)}


def _psi(L):
    return L @ np.swapaxes(L, -1, -2)


def _total_ref(p):
    return ((p["kappa"] + 1) / (p["kappa"] * (p["nu"] - 4)))[:, None, None] * _psi(p["L"])


# --------------------------------------------------------------------------- schemes vs references


@pytest.mark.parametrize("n", [50, 2 * W._CHUNK + 7])  # the second spans chunk boundaries
def test_niw_full_equals_linalg_inverse_of_fused_covariance(n):
    rng = np.random.default_rng(0)
    pp, pq, R = _niw_pred(rng, n), _niw_pred(rng, n), _rot(1)
    res = W.compute("niw_full", R, pp, pq, sigma_floor=0.0)
    ref = np.linalg.inv(R @ _total_ref(pp) @ R.T + _total_ref(pq))
    assert res.valid.all()
    np.testing.assert_allclose(res.info, ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())
    np.testing.assert_allclose(res.weight, np.trace(ref, axis1=1, axis2=2) / 3, rtol=1e-8)


@pytest.mark.parametrize("readout", ["aleatoric", "epistemic"])
def test_niw_full_readouts_and_public_code_variant(readout):
    rng = np.random.default_rng(2)
    pp, pq, R = _niw_pred(rng, 40), _niw_pred(rng, 40), _rot(3)
    dp = niw.decompose(pp["kappa"], pp["nu"], pp["L"], "public_code")
    dq = niw.decompose(pq["kappa"], pq["nu"], pq["L"], "public_code")
    res = W.compute("niw_full", R, pp, pq, readout=readout, variant="public_code",
                    sigma_floor=0.0)
    ref = np.linalg.inv(R @ dp[readout] @ R.T + dq[readout])
    np.testing.assert_allclose(res.info, ref, rtol=1e-8)


@pytest.mark.parametrize("scheme, readout", [("niw_alea", "aleatoric"),
                                             ("niw_epi", "epistemic"), ("niw_total", "total")])
def test_niw_isotropic_is_three_over_fused_trace(scheme, readout):
    rng = np.random.default_rng(4)
    pp, pq, R = _niw_pred(rng, 60), _niw_pred(rng, 60), _rot(5)
    c = {"aleatoric": lambda p: 1 / (p["nu"] - 4),
         "epistemic": lambda p: 1 / (p["kappa"] * (p["nu"] - 4)),
         "total": lambda p: (p["kappa"] + 1) / (p["kappa"] * (p["nu"] - 4))}[readout]
    tr = sum(c(p) * np.trace(_psi(p["L"]), axis1=1, axis2=2) for p in (pp, pq))
    res = W.compute(scheme, R, pp, pq)
    np.testing.assert_allclose(res.weight, 3 / tr, rtol=1e-10)
    np.testing.assert_allclose(res.info, (3 / tr)[:, None, None] * np.eye(3), rtol=1e-10)


def test_sigma_floor_adds_an_isotropic_covariance_to_each_point():
    rng = np.random.default_rng(6)
    pp, pq, R = _niw_pred(rng, 30), _niw_pred(rng, 30), _rot(7)
    floor = 0.01
    full = W.compute("niw_full", R, pp, pq, sigma_floor=floor)
    ref = np.linalg.inv(R @ _total_ref(pp) @ R.T + _total_ref(pq) + 2 * floor**2 * np.eye(3))
    np.testing.assert_allclose(full.info, ref, rtol=1e-8)
    d = [niw.decompose(p["kappa"], p["nu"], p["L"], "paper") for p in (pp, pq)]
    tr = sum(np.trace(x["epistemic"], axis1=1, axis2=2) for x in d) + 6 * floor**2
    iso = W.compute("niw_epi", R, pp, pq, sigma_floor=floor)
    np.testing.assert_allclose(iso.weight, 3 / tr, rtol=1e-10)
    # The floor bounds the weight of the most confident points.
    assert iso.weight.max() <= 1 / (2 * floor**2) + 1e-9


def test_niw_isotropic_equals_full_when_covariances_are_isotropic():
    rng = np.random.default_rng(6)
    pp, pq = _niw_pred(rng, 20), _niw_pred(rng, 20)
    for p in (pp, pq):
        p["L"] = rng.uniform(0.01, 0.1, size=20)[:, None, None] * np.eye(3)
    a = W.compute("niw_total", _rot(7), pp, pq)
    b = W.compute("niw_full", _rot(7), pp, pq, readout="total", sigma_floor=0.0)
    np.testing.assert_allclose(a.info, b.info, rtol=1e-9, atol=1e-9 * b.info.max())


@pytest.mark.parametrize("with_residual", [True, False])
def test_student_t_weights_match_formula(with_residual):
    rng = np.random.default_rng(8)
    n = 80
    pp, pq, R = _niw_pred(rng, n), _niw_pred(rng, n), _rot(9)
    r = rng.normal(scale=0.3, size=(n, 3)) if with_residual else None
    res = W.compute("student_t", R, pp, pq, residual=r, sigma_floor=0.0)
    St = [((p["kappa"] + 1) / (p["kappa"] * (p["nu"] - 2)))[:, None, None] * _psi(p["L"])
          for p in (pp, pq)]
    Sigma = R @ St[0] @ R.T + St[1]
    nu_t = np.minimum(pp["nu"], pq["nu"]) - 2
    if r is None:
        delta = np.zeros(n)
    else:
        delta = np.einsum("ni,ni->n", r, np.linalg.solve(Sigma, r[..., None])[..., 0])
    w = (nu_t + 3) / (nu_t + delta)
    ref = w[:, None, None] * np.linalg.inv(Sigma)
    np.testing.assert_allclose(res.info, ref, rtol=1e-8)
    if with_residual:  # outliers are down-weighted relative to the mode
        assert np.all(w < (nu_t + 3) / nu_t)


def test_student_t_sigma_floor_adds_to_each_scale_matrix():
    rng = np.random.default_rng(18)
    n, floor = 40, 0.02
    pp, pq, R = _niw_pred(rng, n), _niw_pred(rng, n), _rot(19)
    res = W.compute("student_t", R, pp, pq, residual=None, sigma_floor=floor)
    St = [((p["kappa"] + 1) / (p["kappa"] * (p["nu"] - 2)))[:, None, None] * _psi(p["L"])
          + floor**2 * np.eye(3) for p in (pp, pq)]
    nu_t = np.minimum(pp["nu"], pq["nu"]) - 2
    ref = ((nu_t + 3) / nu_t)[:, None, None] * np.linalg.inv(R @ St[0] @ R.T + St[1])
    np.testing.assert_allclose(res.info, ref, rtol=1e-8)


def _axial_ref(points, S, floor, f=525.0, sigma_px=0.5):
    d = points / np.linalg.norm(points, axis=1, keepdims=True)
    prec = np.einsum("ni,nij,nj->n", d, np.linalg.inv(S + floor**2 * np.eye(3)), d)
    lat = (points[:, 2] * sigma_px / f) ** 2 + floor**2
    dd = d[:, :, None] * d[:, None, :]
    return (1 / prec)[:, None, None] * dd + lat[:, None, None] * (np.eye(3) - dd)


def test_niw_axial_keeps_the_precision_along_the_ray_and_the_sensor_lateral():
    rng = np.random.default_rng(21)
    n, R = 60, _rot(22)
    pp, pq = _niw_pred(rng, n), _niw_pred(rng, n)
    res = W.compute("niw_axial", R, pp, pq)
    Ap = _axial_ref(pp["points"], _total_ref(pp), 0.001)
    Aq = _axial_ref(pq["points"], _total_ref(pq), 0.001)
    np.testing.assert_allclose(res.info, np.linalg.inv(R @ Ap @ R.T + Aq), rtol=1e-7)
    # A covariance that is already ray-aligned with the sensor's lateral variance is kept:
    # the scheme then equals niw_full on it.
    d = pp["points"] / np.linalg.norm(pp["points"], axis=1, keepdims=True)
    lat = (pp["points"][:, 2] * 0.5 / 525.0) ** 2
    ax = rng.uniform(1e-5, 1e-3, n)
    S = ax[:, None, None] * d[:, :, None] * d[:, None, :] + lat[:, None, None] * (
        np.eye(3) - d[:, :, None] * d[:, None, :])
    A = _axial_ref(pp["points"], S, 0.0)
    np.testing.assert_allclose(A, S, rtol=1e-9, atol=1e-15)


def test_student_t_axial_is_student_t_on_ray_aligned_scales():
    rng = np.random.default_rng(23)
    n, R = 50, _rot(24)
    pp, pq = _niw_pred(rng, n), _niw_pred(rng, n)
    r = rng.normal(scale=0.05, size=(n, 3))
    res = W.compute("student_t_axial", R, pp, pq, residual=r)
    St = [_axial_ref(p["points"], ((p["kappa"] + 1) / (p["kappa"] * (p["nu"] - 2)))[:, None, None]
                     * _psi(p["L"]), 0.001) for p in (pp, pq)]
    Sigma = R @ St[0] @ R.T + St[1]
    nu_t = np.minimum(pp["nu"], pq["nu"]) - 2
    delta = np.einsum("ni,ni->n", r, np.linalg.solve(Sigma, r[..., None])[..., 0])
    ref = ((nu_t + 3) / (nu_t + delta))[:, None, None] * np.linalg.inv(Sigma)
    np.testing.assert_allclose(res.info, ref, rtol=1e-7)


def test_default_scheme_follows_the_fields_a_prediction_carries():
    rng = np.random.default_rng(20)
    niw_fields = _niw_pred(rng, 4)
    assert W.default_scheme(niw_fields) == "niw_axial"
    assert W.default_scheme({"points": niw_fields["points"], "conf": niw_fields["conf"]}) \
        == "conf"
    assert W.default_scheme({"points": niw_fields["points"], "var": np.ones(4)}) == "hetero"
    assert W.default_scheme({"points": niw_fields["points"]}) == "sensor_adaptive"
    # The anchored Trust3R predictions carry a frame noise scale.
    anchored = {**niw_fields, "frame_var": np.ones(4)}
    assert W.default_scheme(anchored) == "niw_anchored_unscaled"
    for _, scheme in W.DEFAULT_SCHEMES:
        assert scheme in W.SCHEMES


def test_conf_scheme_is_geometric_mean_with_threshold():
    rng = np.random.default_rng(10)
    pp, pq = _niw_pred(rng, 30), _niw_pred(rng, 30)
    pp["conf"][:5] = 1.0
    pq["conf"][:5] = 1.0
    res = W.compute("conf", np.eye(3), pp, pq, conf_min=1.2, sigma0=0.02)
    w = np.sqrt(pp["conf"] * pq["conf"])
    expect = np.where(w >= 1.2, w, 0.0) / 0.02**2
    np.testing.assert_allclose(res.weight, expect, rtol=1e-12)
    np.testing.assert_array_equal(res.valid, w >= 1.2)
    assert not res.valid[:5].any()
    np.testing.assert_allclose(res.info, expect[:, None, None] * np.eye(3), rtol=1e-12)
    uni = W.compute("uniform", np.eye(3), pp, pq)
    np.testing.assert_allclose(uni.info, np.broadcast_to(np.eye(3) / 0.01**2, (30, 3, 3)))


def test_sensor_covariance_eigenstructure():
    """Eigenvector along the ray with sigma_axial^2, two perpendicular with sigma_lat^2."""
    pts = np.array([[0.3, -0.2, 1.5], [0.0, 0.0, 4.0], [-1.0, 0.5, 2.5]])
    C = W.sensor_covariance(pts, f=500.0, sigma_px=0.8, axial_floor=2e-3)
    for p, c in zip(pts, C):
        ray = p / np.linalg.norm(p)
        sa2 = (1.425e-3 * p[2] ** 2) ** 2 + 2e-3**2
        sl2 = (p[2] * 0.8 / 500.0) ** 2
        np.testing.assert_allclose(c @ ray, sa2 * ray, rtol=1e-10)
        perp = np.cross(ray, [1.0, 0.0, 0.0])
        perp /= np.linalg.norm(perp)
        np.testing.assert_allclose(c @ perp, sl2 * perp, rtol=1e-9, atol=1e-15)
    bad = W.sensor_covariance(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.nan]]))
    assert np.all(np.isnan(bad))


def test_sensor_covariance_defaults_are_the_kinect_model_of_datasets():
    """Default sensor_covariance = Khoshelham & Elberink's 1.425e-3 z^2 axial sigma with a
    1 mm floor and 0.5 px lateral noise at TUM's 525 px focal length, written out here; the
    ``sensor`` scheme and predictor use the same constants of ``datasets.sensor_model``."""
    from datasets import sensor_model as sm
    from uncertainty.predictors import SensorPredictorConfig

    p = np.array([0.4, -0.3, 2.0])
    C = W.sensor_covariance(p[None])[0]
    ray = p / np.linalg.norm(p)
    sa2 = (1.425e-3 * 2.0**2) ** 2 + 1e-3**2
    sl2 = (2.0 * 0.5 / 525.0) ** 2
    np.testing.assert_allclose(C, sl2 * np.eye(3) + (sa2 - sl2) * np.outer(ray, ray),
                               rtol=1e-12)
    opts = W.SCHEMES["sensor"].options
    assert (opts["f"], opts["sigma_px"], opts["axial_coeff"], opts["axial_floor"]) == (
        sm.KINECT_FOCAL_PX, sm.KINECT_LATERAL_SIGMA_PX, sm.KHOSHELHAM_AXIAL_COEFF,
        sm.KINECT_AXIAL_FLOOR_M)
    assert SensorPredictorConfig().sigma_px == sm.KINECT_LATERAL_SIGMA_PX
    assert sm.khoshelham_axial_sigma(2.0) == pytest.approx(1.425e-3 * 2.0**2)


def test_sensor_scheme_and_hetero_equal_inverse_of_fused_covariance():
    rng = np.random.default_rng(11)
    pp, pq, R = _niw_pred(rng, 40), _niw_pred(rng, 40), _rot(12)
    res = W.compute("sensor", R, pp, pq)
    Cp, Cq = W.sensor_covariance(pp["points"]), W.sensor_covariance(pq["points"])
    np.testing.assert_allclose(res.info, np.linalg.inv(R @ Cp @ R.T + Cq), rtol=1e-8)
    own = W.compute("sensor", R, pp, pq, use_cov=True)  # uses the 'cov' fields
    np.testing.assert_allclose(own.info, np.linalg.inv(R @ pp["cov"] @ R.T + pq["cov"]),
                               rtol=1e-8)
    het = W.compute("hetero", R, pp, pq)
    np.testing.assert_allclose(het.info, own.info, rtol=1e-10)
    del pp["cov"], pq["cov"]
    het_var = W.compute("hetero", R, pp, pq)
    np.testing.assert_allclose(het_var.info, np.eye(3) / (pp["var"] + pq["var"])[:, None, None],
                               rtol=1e-12)


def test_frame_rotation_leaves_whitened_residual_norms_unchanged():
    """Rotate camera j by A and camera i by B: p' = A p, q' = B q, R' = B R A^T, r' = B r."""
    rng = np.random.default_rng(13)
    n = 50
    pp, pq, R = _niw_pred(rng, n), _niw_pred(rng, n), _rot(14)
    r = rng.normal(scale=0.05, size=(n, 3))
    A, B = _rot(15), _rot(16)

    def rotate(p, Q):
        out = dict(p)
        out["points"] = p["points"] @ Q.T
        out["L"] = np.linalg.cholesky(Q @ _psi(p["L"]) @ Q.T)
        out["cov"] = Q @ p["cov"] @ Q.T
        return out

    pp2, pq2, R2, r2 = rotate(pp, A), rotate(pq, B), B @ R @ A.T, r @ B.T
    for scheme in ("uniform", "conf", "niw_alea", "niw_epi", "niw_total", "niw_full",
                   "student_t", "hetero"):  # not sensor/axial: they depend on the ray
        a = W.compute(scheme, R, pp, pq, residual=r)
        b = W.compute(scheme, R2, pp2, pq2, residual=r2)
        ea = np.einsum("ni,nij,nj->n", r, a.info, r)
        eb = np.einsum("ni,nij,nj->n", r2, b.info, r2)
        np.testing.assert_allclose(eb, ea, rtol=1e-7, err_msg=scheme)
        np.testing.assert_allclose(b.weight, a.weight, rtol=1e-7, err_msg=scheme)


# --------------------------------------------------------------------------- robustness


@pytest.mark.parametrize("scheme", list(W.SCHEMES))
def test_invalid_and_non_finite_inputs_give_zero_weight_never_nan(scheme):
    rng = np.random.default_rng(17)
    n = 24
    pp, pq, R = _niw_pred(rng, n), _niw_pred(rng, n), _rot(18)
    r = rng.normal(scale=0.01, size=(n, 3))
    pp["points"][0, 1] = np.nan
    pp["valid"][1] = False
    pq["conf"][2] = np.inf
    pq["kappa"][3] = -1.0
    pp["nu"][4] = 4.0
    pp["L"][5, 0, 2] = 0.3  # not lower triangular
    pq["L"][6, 1, 1] = -0.1
    pq["L"][7, 2, 0] = np.inf
    pp["var"][8] = 0.0
    pq["cov"][9] = -np.eye(3)
    pq["cov"][10, 0, 1] = np.nan
    r[11] = np.nan  # only student_t reads the residual
    pp["points"][12, 2] = -1.0  # behind the camera: invalid for the sensor model only
    field_bad = {"uniform": [0, 1], "conf": [0, 1, 2], "sensor": [0, 1, 12],
                 "niw_alea": [0, 1, 3, 4, 5, 6, 7], "niw_epi": [0, 1, 3, 4, 5, 6, 7],
                 "niw_total": [0, 1, 3, 4, 5, 6, 7], "niw_full": [0, 1, 3, 4, 5, 6, 7],
                 "student_t": [0, 1, 3, 4, 5, 6, 7, 11], "hetero": [0, 1, 9, 10],
                 "niw_axial": [0, 1, 3, 4, 5, 6, 7, 12],
                 "student_t_axial": [0, 1, 3, 4, 5, 6, 7, 11, 12],
                 "sensor_adaptive": [0, 1, 12],
                 "niw_anchored": [0, 1, 3, 4, 5, 6, 7, 12, 13],
                 "niw_anchored_unscaled": [0, 1, 3, 4, 5, 6, 7, 12]}[scheme]
    pp["frame_var"] = np.ones(n)
    pq["frame_var"] = np.full(n, 2.0)
    pq["frame_var"][13] = 0.0  # only niw_anchored reads the frame scale
    with np.errstate(all="raise"):  # no hidden floating-point warnings either
        res = W.compute(scheme, R, pp, pq, residual=r)
    expect_valid = np.ones(n, dtype=bool)
    expect_valid[field_bad] = False
    if scheme == "conf":
        expect_valid &= np.sqrt(pp["conf"] * pq["conf"]) >= 1.5
    np.testing.assert_array_equal(res.valid, expect_valid)
    assert np.all(np.isfinite(res.info)) and np.all(np.isfinite(res.weight))
    assert np.all(res.info[~res.valid] == 0) and np.all(res.weight[~res.valid] == 0)
    assert np.all(res.weight[res.valid] > 0)
    assert np.all(np.isfinite(res.sqrt_info))
    # valid pairs are unaffected by their invalid neighbours
    keep = np.nonzero(res.valid)[0]
    sub = W.compute(scheme, R, {k: v[keep] for k, v in pp.items()},
                    {k: v[keep] for k, v in pq.items()}, residual=r[keep])
    np.testing.assert_allclose(res.info[keep], sub.info, rtol=1e-12)


def test_unknown_scheme_option_and_missing_field_errors():
    rng = np.random.default_rng(19)
    pp, pq = _niw_pred(rng, 5), _niw_pred(rng, 5)
    with pytest.raises(UnknownNameError) as info:
        W.compute("niw_fancy", np.eye(3), pp, pq)
    for name in W.SCHEMES:
        assert name in str(info.value)
    with pytest.raises(UncertaintyError, match="unknown option.*'sigma_px'"):
        W.compute("niw_full", np.eye(3), pp, pq, sigma_px=1.0)
    with pytest.raises(UnknownNameError, match="aleatoric, epistemic, total"):
        W.compute("niw_full", np.eye(3), pp, pq, readout="mean")
    del pq["kappa"]
    with pytest.raises(UncertaintyError, match="scheme 'niw_epi' needs field 'kappa' in pred_q"):
        W.compute("niw_epi", np.eye(3), pp, pq)
    with pytest.raises(UncertaintyError, match="'cov' or 'var'"):
        W.compute("hetero", np.eye(3), {"points": pp["points"]}, {"points": pp["points"]})


def test_global_shape_errors_raise():
    rng = np.random.default_rng(20)
    pp, pq = _niw_pred(rng, 6), _niw_pred(rng, 5)
    with pytest.raises(UncertaintyError, match="6 points but pred_q has 5"):
        W.compute("niw_full", np.eye(3), pp, pq)
    pq = _niw_pred(rng, 6)
    with pytest.raises(UncertaintyError, match="rotation"):
        W.compute("niw_full", 2 * np.eye(3), pp, pq)
    with pytest.raises(UncertaintyError, match=r"residual: expected shape \(6, 3\)"):
        W.compute("student_t", np.eye(3), pp, pq, residual=np.zeros((6, 2)))
    pq["L"] = pq["L"][:, :2]
    with pytest.raises(UncertaintyError, match=r"pred_q\['L'\]: expected shape \(N, 3, 3\)"):
        W.compute("niw_full", np.eye(3), pp, pq)


def test_normalise_option():
    rng = np.random.default_rng(21)
    pp, pq = _niw_pred(rng, 40), _niw_pred(rng, 40)
    base = W.compute("niw_epi", np.eye(3), pp, pq)
    for mode, stat in (("mean", np.mean), ("max", np.max), ("median", np.median)):
        res = W.compute("niw_epi", np.eye(3), pp, pq, normalise=mode)
        assert np.isclose(stat(res.weight), 1.0)
        np.testing.assert_allclose(res.info * stat(base.weight), base.info, rtol=1e-12)
        np.testing.assert_allclose(W.normalise_weights(base.weight, mode), res.weight)
    with pytest.raises(UnknownNameError, match="max, mean, median"):
        W.normalise_weights(base.weight, "sum")


# --------------------------------------------------------------------------- helpers


def test_sqrt_information_upper_triangular_and_reconstructs_info():
    rng = np.random.default_rng(22)
    A = rng.normal(size=(30, 3, 3))
    info = A @ np.swapaxes(A, 1, 2) + 1e-3 * np.eye(3)
    info[0] = 0.0
    v = rng.normal(size=3)
    info[1] = np.outer(v, v)  # rank 1
    info[2] = np.diag([4.0, 0.0, 9.0])  # rank 2
    U = W.sqrt_information(info)
    assert np.all(U[:, [1, 2, 2], [0, 0, 1]] == 0)
    np.testing.assert_allclose(np.swapaxes(U, 1, 2) @ U, info, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(U[3:], np.swapaxes(np.linalg.cholesky(info[3:]), 1, 2),
                               rtol=1e-10)
    assert np.all(U[0] == 0)
    r = rng.normal(size=(30, 3))
    np.testing.assert_allclose(np.sum((U @ r[..., None])[..., 0] ** 2, axis=1),
                               np.einsum("ni,nij,nj->n", r, info, r), rtol=1e-9, atol=1e-12)


def test_inv_sym3_and_fuse_pair_covariance():
    rng = np.random.default_rng(23)
    A = rng.normal(size=(2, 4, 3, 3))
    S = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(3)
    inv, ok = W.inv_sym3(S)
    assert inv.shape == (2, 4, 3, 3) and ok.shape == (2, 4) and ok.all()
    np.testing.assert_allclose(inv, np.linalg.inv(S), rtol=1e-10)
    S[0, 1] = np.diag([1.0, 1.0, 0.0])
    S[1, 2] = -np.eye(3)
    inv, ok = W.inv_sym3(S)
    assert not ok[0, 1] and not ok[1, 2] and np.all(inv[0, 1] == 0) and np.all(inv[1, 2] == 0)
    R = _rot(24)
    Cp, Cq = S[0, 0], S[1, 0]
    np.testing.assert_allclose(W.fuse_pair_covariance(R, Cp[None], Cq[None])[0],
                               R @ Cp @ R.T + Cq, rtol=1e-12)


def test_validity_mask_and_prediction_sample_layout():
    rng = np.random.default_rng(25)
    H, Wd = 6, 8
    kappa, nu, L = niw.params_from_raw(rng.normal(size=(H, Wd, 8)))
    points = (rng.normal(size=(H, Wd, 3)) + [0, 0, 2]).astype(np.float32)
    valid = np.ones((H, Wd), dtype=bool)
    valid[0, 0] = False
    pred = Prediction(points=points, valid=valid, kappa=kappa.astype(np.float32),
                      nu=nu.astype(np.float32), L=L.astype(np.float32))
    v, u = np.array([0, 1, 2, 5]), np.array([0, 3, 4, 7])
    sample = pred.sample(v, u)
    np.testing.assert_array_equal(W.validity_mask(sample), [False, True, True, True])
    res = W.compute("niw_full", np.eye(3), sample, sample)
    np.testing.assert_array_equal(res.valid, [False, True, True, True])


def test_scheme_registry_documents_each_scheme():
    assert set(W.SCHEMES) == {"uniform", "conf", "sensor", "niw_alea", "niw_epi",
                              "niw_total", "niw_full", "student_t", "hetero", "niw_axial",
                              "student_t_axial", "sensor_adaptive", "niw_anchored",
                              "niw_anchored_unscaled"}
    for name, scheme in W.SCHEMES.items():
        assert scheme.name == name and len(scheme.__doc__) > 80
        assert isinstance(scheme.fields, tuple)
    assert W.SCHEMES["niw_full"].fields == ("kappa", "nu", "L")
    with pytest.raises(TypeError):
        W.SCHEMES["new"] = W.SCHEMES["conf"]


def test_numpy_only_modules_do_not_import_torch_or_gtsam():
    code = (
        "import sys\n"
        "import uncertainty.niw, uncertainty.nig, uncertainty.hetero, uncertainty.weights\n"
        "import uncertainty.adapters\n"
        "bad = [m for m in ('torch', 'gtsam') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_information_scale_puts_the_median_per_axis_precision_at_the_reference():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(101, 3, 3))
    info = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(3)
    info *= 1e4 * rng.uniform(0.5, 2.0, size=(101, 1, 1))
    s = W.information_scale(info, sigma_ref=0.01)
    level = np.median(np.cbrt(np.linalg.det(s * info)))
    assert level == pytest.approx(1e4, rel=1e-9)
    # Scale-equivariant: any prior scale of the scheme is removed exactly.
    assert W.information_scale(7.0 * info, sigma_ref=0.01) == pytest.approx(s / 7.0)
    # Rows outside ``valid`` (or singular) do not count; no usable row leaves info as is.
    valid = np.zeros(101, bool)
    valid[:5] = True
    s5 = W.information_scale(info, valid, sigma_ref=0.01)
    assert np.median(np.cbrt(np.linalg.det(s5 * info[:5]))) == pytest.approx(1e4)
    assert W.information_scale(np.zeros((4, 3, 3)), sigma_ref=0.01) == 1.0
    with pytest.raises(UncertaintyError, match="sigma_ref"):
        W.information_scale(info, sigma_ref=0.0)
    with pytest.raises(UncertaintyError, match=r"\(N, 3, 3\)"):
        W.information_scale(np.eye(3), sigma_ref=0.01)


# ------------------------------------------------ compute: options and inputs checked up front

#: (scheme, option): every numeric option of every scheme, with its rule.
_POSITIVE = [(s, o) for s, sch in W.SCHEMES.items() for o in sch.options
             if o in ("sigma0", "f", "sigma_px")]
_NON_NEGATIVE = [(s, o) for s, sch in W.SCHEMES.items() for o in sch.options
                 if o in ("sigma_floor", "axial_floor", "axial_coeff", "conf_min")]


def _ids(pairs):
    return [f"{s}-{o}" for s, o in pairs]


def _compute_inputs(n=8, seed=30):
    rng = np.random.default_rng(seed)
    pp, pq = _niw_pred(rng, n), _niw_pred(rng, n)
    return _rot(seed), pp, pq, rng.normal(scale=0.01, size=(n, 3))


def test_every_numeric_option_has_a_rule():
    numeric = {o for sch in W.SCHEMES.values() for o, d in sch.options.items()
               if not isinstance(d, (str, bool))}
    assert numeric == {o for _, o in _POSITIVE + _NON_NEGATIVE}


def test_sigma0_zero_is_an_uncertainty_error_not_a_zero_division():
    R, pp, pq, _ = _compute_inputs()
    for scheme in ("uniform", "conf"):
        with pytest.raises(UncertaintyError,
                           match=rf"scheme '{scheme}': option 'sigma0' = 0.0 \(must be > 0\)"):
            W.compute(scheme, R, pp, pq, sigma0=0)


@pytest.mark.parametrize("scheme, option", _POSITIVE, ids=_ids(_POSITIVE))
@settings(max_examples=30, deadline=None)
@given(value=st.floats(max_value=0.0, allow_nan=False, allow_infinity=False)
       | st.integers(max_value=0))
def test_positive_options_reject_zero_and_negative(scheme, option, value):
    R, pp, pq, r = _compute_inputs()
    with pytest.raises(UncertaintyError, match=rf"option '{option}' = .* \(must be > 0\)"):
        W.compute(scheme, R, pp, pq, residual=r, **{option: value})


@pytest.mark.parametrize("scheme, option", _NON_NEGATIVE, ids=_ids(_NON_NEGATIVE))
@settings(max_examples=30, deadline=None)
@given(value=st.floats(max_value=0.0, exclude_max=True, allow_nan=False,
                 allow_infinity=False)
       | st.integers(max_value=-1))
def test_non_negative_options_reject_negative(scheme, option, value):
    R, pp, pq, r = _compute_inputs()
    with pytest.raises(UncertaintyError, match=rf"option '{option}' = .* \(must be >= 0\)"):
        W.compute(scheme, R, pp, pq, residual=r, **{option: value})


@pytest.mark.parametrize("scheme, option", _POSITIVE + _NON_NEGATIVE,
                         ids=_ids(_POSITIVE + _NON_NEGATIVE))
@settings(max_examples=30, deadline=None)
@given(value=st.floats(1e-3, 1e3) | st.sampled_from([1, 10, np.float32(0.5), np.float64(2.0)]))
def test_options_in_range_are_accepted(scheme, option, value):
    R, pp, pq, r = _compute_inputs()
    res = W.compute(scheme, R, pp, pq, residual=r, **{option: value})
    assert np.isfinite(res.info).all() and len(res) == 8
    if option in ("sigma_floor", "axial_floor", "axial_coeff", "conf_min"):
        W.compute(scheme, R, pp, pq, residual=r, **{option: 0.0})  # the bound is allowed


@pytest.mark.parametrize("scheme, option", _POSITIVE + _NON_NEGATIVE,
                         ids=_ids(_POSITIVE + _NON_NEGATIVE))
@pytest.mark.parametrize("value, rule", [
    (float("nan"), r"must be finite, got nan"), (float("inf"), r"must be finite, got inf"),
    (-np.inf, r"must be finite, got -inf"), ("0.1", r"must be a real number, got '0.1'"),
    (None, r"must be a real number, got None"), (True, r"must be a real number, got True"),
    (np.array([0.1, 0.2]), r"must be a real number"), (1j, r"must be a real number"),
])
def test_options_must_be_finite_real_numbers(scheme, option, value, rule):
    R, pp, pq, r = _compute_inputs()
    with pytest.raises(UncertaintyError, match=rf"scheme '{scheme}': option '{option}' {rule}"):
        W.compute(scheme, R, pp, pq, residual=r, **{option: value})


def test_boolean_and_string_options():
    R, pp, pq, _ = _compute_inputs()
    with pytest.raises(UncertaintyError, match="option 'use_cov' must be True or False"):
        W.compute("sensor", R, pp, pq, use_cov="yes")
    W.compute("sensor", R, pp, pq, use_cov=np.True_)
    with pytest.raises(UnknownNameError, match="aleatoric, epistemic, total"):
        W.compute("niw_axial", R, pp, pq, readout="mean")
    with pytest.raises(UnknownNameError, match="NIW decomposition variant"):
        W.compute("niw_epi", R, pp, pq, variant="bogus")
    with pytest.raises(UncertaintyError, match="unknown option"):  # names first, then values
        W.compute("uniform", R, pp, pq, sigma_0=0)


@pytest.mark.parametrize("which", ["pred_p", "pred_q"])
@pytest.mark.parametrize("bad", [None, [("points", np.zeros((3, 3)))], np.zeros((3, 3))],
                         ids=["None", "list", "array"])
def test_pred_p_and_pred_q_must_be_mappings(which, bad):
    R, pp, pq, _ = _compute_inputs()
    args = {"pred_p": pp, "pred_q": pq, which: bad}
    with pytest.raises(UncertaintyError,
                       match=rf"^{which}: expected a mapping of per-point fields.*"
                             rf"got {type(bad).__name__}$"):
        W.compute("niw_full", R, args["pred_p"], args["pred_q"])


@pytest.mark.parametrize("R", [None, "eye", np.eye(2), np.eye(4)[:3], [[1, 0, 0], [0, 1]],
                               np.full((3, 3), np.nan), np.diag([1.0, 1.0, np.inf])],
                         ids=["None", "str", "2x2", "3x4", "ragged", "nan", "inf"])
def test_R_must_be_a_finite_3x3_array(R):
    _, pp, pq, _ = _compute_inputs()
    with pytest.raises(UncertaintyError, match=r"^R_i_j: expected a finite \(3, 3\) rotation"):
        W.compute("niw_full", R, pp, pq)


def test_supported_schemes_follow_the_fields_present():
    rng = np.random.default_rng(30)
    p = _niw_pred(rng, 4)
    assert W.supported_schemes({"points": p["points"]}) == ["uniform", "sensor",
                                                             "sensor_adaptive"]
    niw_only = {k: p[k] for k in ("points", "kappa", "nu", "L", "conf")}
    assert W.supported_schemes(niw_only) == [s for s in W.SCHEMES if s != "hetero"]
    assert "hetero" in W.supported_schemes({"points": p["points"], "var": p["var"]})
    assert W.present_fields({"points": p["points"], "conf": None}) == {"points"}
    with pytest.raises(UnknownNameError, match="weighting scheme"):
        W.scheme_fields("nope")


def test_the_standard_set_is_the_default_then_the_baselines_the_prediction_supports():
    rng = np.random.default_rng(31)
    p = _niw_pred(rng, 4)
    niw = {k: p[k] for k in ("points", "kappa", "nu", "L", "conf")}
    assert W.standard_schemes(niw) == ["niw_axial", "sensor", "sensor_adaptive",
                                       "niw_anchored", "conf", "uniform", "niw_epi"]
    anchored = {**niw, "frame_var": np.ones(4)}
    assert W.standard_schemes(anchored) == ["niw_anchored_unscaled", "sensor",
                                            "sensor_adaptive", "niw_anchored", "conf",
                                            "uniform", "niw_epi"]
    assert W.default_scheme(anchored) == "niw_anchored_unscaled"
    # A depth-only prediction: its default (sensor_adaptive) once, then what it supports.
    assert W.standard_schemes({"points": p["points"]}) == ["sensor_adaptive", "sensor",
                                                           "uniform"]
    gaussian = {"points": p["points"], "var": p["var"]}
    assert W.standard_schemes(gaussian) == ["hetero", "sensor", "sensor_adaptive", "uniform"]
    assert W.scheme_set("all", niw) == W.supported_schemes(niw)
    assert W.scheme_set("standard", niw) == W.standard_schemes(niw)
    assert set(W.STANDARD_SCHEMES) <= set(W.SCHEMES)
    with pytest.raises(UnknownNameError, match="unknown scheme set 'most'; valid: all, standard"):
        W.scheme_set("most", niw)


def test_the_module_docstring_names_every_scheme():
    for name in W.SCHEMES:
        assert f"``{name}``" in W.__doc__, name


# ------------------------------------------------ hostile library input (issue 21)


@pytest.mark.parametrize("case, call, message", [
    ("string points", lambda R, pp, pq: W.compute(
        "niw_full", R, {**pp, "points": np.full(pp["points"].shape, "1.0")}, pq),
     r"^pred_p\['points'\]: expected real values, got dtype <U3$"),
    ("complex points", lambda R, pp, pq: W.compute(
        "niw_full", R, pp, {**pq, "points": pq["points"] + 1j}),
     r"^pred_q\['points'\]: expected real values, got dtype complex128$"),
    ("complex R", lambda R, pp, pq: W.compute("niw_full", R + 0j, pp, pq),
     r"^R_i_j: expected a finite \(3, 3\) rotation, got dtype complex128$"),
    ("object kappa", lambda R, pp, pq: W.compute(
        "niw_full", R, {**pp, "kappa": np.array([None] * len(pp["kappa"]))}, pq),
     r"^pred_p\['kappa'\]: expected real values, got dtype object$"),
    ("float valid", lambda R, pp, pq: W.compute(
        "niw_full", R, {**pp, "valid": np.full(len(pp["kappa"]), 0.5)}, pq),
     r"^pred_p\['valid'\]: expected bool or integer values, got dtype float64$"),
    ("ragged points", lambda R, pp, pq: W.compute(
        "uniform", R, {"points": [[1.0, 2.0, 3.0], [1.0]]}, {"points": np.ones((2, 3))}),
     r"^pred_p\['points'\]: expected an array of real numbers"),
    ("a list as the scheme", lambda R, pp, pq: W.compute(["niw_full"], R, pp, pq),
     r"^scheme: expected a scheme name \(str\), got list; valid: .*niw_full"),
    ("a dict as normalise", lambda R, pp, pq: W.compute("niw_full", R, pp, pq,
                                                         normalise={"mean": 1}),
     r"unknown normalisation mode"),
    ("complex residual", lambda R, pp, pq: W.compute(
        "student_t", R, pp, pq, residual=np.zeros((len(pp["kappa"]), 3), complex)),
     r"^residual: expected real values, got dtype complex128$"),
    ("an option beyond float", lambda R, pp, pq: W.compute("uniform", R, pp, pq,
                                                            sigma0=10**400),
     r"^scheme 'uniform': an option is an integer too large for a float$"),
    # Broadcast views declare any number of pairs in a few bytes; 10^12 pairs (73 TiB of
    # result) exceed every machine's memory, 10^9 (75 GiB) most.
    ("10^12 broadcast pairs", lambda R, pp, pq: W.compute(
        "uniform", R, {"points": np.broadcast_to(np.ones(3), (10**12, 3))},
        {"points": np.broadcast_to(np.ones(3), (10**12, 3))}),
     r"^scheme 'uniform': 1000000000000 pairs need 75437.1 GiB for the result, more than "
     r"this machine's memory"),
])
def test_hostile_inputs_are_one_uncertainty_error_and_no_numpy_warning(case, call, message):
    import warnings

    R, pp, pq, _ = _compute_inputs()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a ComplexWarning would fail here
        with pytest.raises(UncertaintyError, match=message) as info:
            call(R, pp, pq)
    assert "\n" not in str(info.value)
