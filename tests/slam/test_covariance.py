"""Pose covariances: composition and relative covariances against Monte Carlo, the file
format, GTSAM's own marginals, and calibration on a sequence with a known noise model."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from slam.covariance import (
    COVARIANCE_HEADER,
    CovarianceWriter,
    compose_frame_covariance,
    covariance_from_information,
    from_upper_triangle,
    interval_pairs,
    nees,
    read_covariances,
    relative_covariance,
    relative_error,
    upper_triangle,
    write_covariances,
)
from slam.errors import SlamError


def _pose(rng, scale=1.0):
    return gtsam.Pose3.Expmap(rng.normal(scale=scale, size=6)).matrix()


def _spd(rng, n, scale):
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T / n + 0.2 * np.eye(n))


def _exp(xi):
    return gtsam.Pose3.Expmap(xi).matrix()


def _log(T):
    return gtsam.Pose3.Logmap(gtsam.Pose3(T))


def _sample_cov(errors):
    e = np.asarray(errors)
    return e.T @ e / len(e)


def test_composed_frame_covariance_matches_monte_carlo():
    rng = np.random.default_rng(0)
    T_w_k, T_k_c = _pose(rng), _pose(rng, 0.3)
    P_k, P_t = _spd(rng, 6, 1e-4), _spd(rng, 6, 4e-5)
    Lk, Lt = np.linalg.cholesky(P_k), np.linalg.cholesky(P_t)
    T_hat = T_w_k @ T_k_c
    errors = []
    for _ in range(20000):
        T = T_w_k @ _exp(Lk @ rng.normal(size=6)) @ T_k_c @ _exp(Lt @ rng.normal(size=6))
        errors.append(_log(np.linalg.inv(T_hat) @ T))  # right perturbation of T_w_c
    P_mc = _sample_cov(errors)
    P = compose_frame_covariance(T_k_c, P_k, P_t)
    np.testing.assert_allclose(P, P_mc, atol=0.05 * np.abs(P).max())


@pytest.mark.parametrize("same", [False, True])
def test_relative_covariance_matches_monte_carlo_with_the_joint_marginal(same):
    rng = np.random.default_rng(1 + same)
    T_w_ka = _pose(rng)
    T_w_kb = T_w_ka if same else T_w_ka @ _pose(rng, 0.3)
    T_ka_a, T_kb_b = _pose(rng, 0.2), _pose(rng, 0.2)
    P_keys = _spd(rng, 6 if same else 12, 1e-4)
    P_ta, P_tb = _spd(rng, 6, 2e-5), _spd(rng, 6, 3e-5)
    L = np.linalg.cholesky(P_keys)
    La, Lb = np.linalg.cholesky(P_ta), np.linalg.cholesky(P_tb)
    T_a = T_w_ka @ T_ka_a
    T_b = T_w_kb @ T_kb_b
    T_ab = np.linalg.inv(T_a) @ T_b
    errors = []
    for _ in range(20000):
        xi = L @ rng.normal(size=L.shape[0])
        xa, xb = (xi, xi) if same else (xi[:6], xi[6:])
        Ta = T_w_ka @ _exp(xa) @ T_ka_a @ _exp(La @ rng.normal(size=6))
        Tb = T_w_kb @ _exp(xb) @ T_kb_b @ _exp(Lb @ rng.normal(size=6))
        errors.append(relative_error(T_ab, np.linalg.inv(Ta) @ Tb))
    P_mc = _sample_cov(errors)
    P = relative_covariance(T_ka_a, T_kb_b, T_ab, P_keys, P_ta, P_tb, same_keyframe=same)
    np.testing.assert_allclose(P, P_mc, atol=0.05 * np.abs(P).max())
    if same:  # the shared keyframe cancels: only the two tracking terms remain
        no_key = relative_covariance(T_ka_a, T_kb_b, T_ab, np.zeros((6, 6)), P_ta, P_tb,
                                     same_keyframe=True)
        np.testing.assert_allclose(P, no_key, atol=1e-12)


def test_nees_is_chi_square_for_errors_drawn_from_the_covariance():
    rng = np.random.default_rng(3)
    P = _spd(rng, 6, 1e-3)
    L = np.linalg.cholesky(P)
    values = np.array([nees(L @ rng.normal(size=6), P) for _ in range(4000)])
    assert values.mean() / 6 == pytest.approx(1.0, abs=0.05)
    assert np.mean(values <= chi2.ppf(0.95, 6)) == pytest.approx(0.95, abs=0.015)
    assert np.isnan(nees(np.ones(6), np.zeros((6, 6))))


def test_covariance_from_information_and_degenerate_information():
    rng = np.random.default_rng(4)
    W = _spd(rng, 6, 50.0)
    np.testing.assert_allclose(covariance_from_information(W, 0.1) @ (0.1 * W), np.eye(6),
                               atol=1e-9)
    assert np.isnan(covariance_from_information(np.zeros((6, 6)))).all()


def test_covariance_file_round_trips_and_is_written_incrementally(tmp_path):
    rng = np.random.default_rng(5)
    covs = np.stack([_spd(rng, 6, 1e-4) for _ in range(4)])
    stamps = np.array([0.0, 0.033333, 0.066667, 0.1])
    np.testing.assert_array_equal(from_upper_triangle(upper_triangle(covs[0])), covs[0])
    path = tmp_path / "covariances.txt"
    w = CovarianceWriter(path)
    assert path.read_text().splitlines() == [COVARIANCE_HEADER]
    w.append(stamps[0], covs[0])
    t, got = read_covariances(path)  # readable while the run goes on
    assert t.tolist() == [0.0] and got.shape == (1, 6, 6)
    w.rewrite(stamps, covs)
    w.close()
    t, got = read_covariances(path)
    np.testing.assert_allclose(t, stamps)
    np.testing.assert_allclose(got, covs, rtol=1e-8)
    line = path.read_text().splitlines()[1].split()
    assert len(line) == 22  # stamp + 21 upper-triangle entries
    write_covariances(tmp_path / "b.txt", stamps[:1], np.full((1, 6, 6), np.nan))
    assert np.isnan(read_covariances(tmp_path / "b.txt")[1]).all()


def test_malformed_covariance_file_names_the_line(tmp_path):
    path = tmp_path / "c.txt"
    path.write_text(COVARIANCE_HEADER + "\n0.0 1 2 3\n")
    with pytest.raises(SlamError, match=r"c.txt:2: expected a time stamp and 21 values"):
        read_covariances(path)


def test_interval_pairs():
    t = np.array([0.0, 0.5, 1.0, 1.6, 3.0])
    assert interval_pairs(t, None) == [(0, 1), (1, 2), (2, 3), (3, 4)]
    # (1, 3) is 1.1 s: kept; (2, 4) is 2.0 s: too long; (3, 4) 1.4 s: too long.
    assert interval_pairs(t, 1.0) == [(0, 2), (1, 3)]


def test_keyframe_covariances_are_gtsam_marginals_and_the_file_matches(tmp_path,
                                                                       synthetic_small):
    from datasets.tum import TumSequence
    from slam.config import PipelineConfig
    from slam.pipeline import run_slam
    from uncertainty.predictors import make_predictor

    seq = TumSequence(synthetic_small, max_frames=20)
    path = tmp_path / "covariances.txt"
    res = run_slam(seq, make_predictor("sensor"), PipelineConfig(), covariance_path=path)
    t, covs = read_covariances(path)
    np.testing.assert_allclose(t, res.timestamps, atol=1e-6)
    np.testing.assert_allclose(covs, res.covariances, rtol=1e-6, atol=1e-15)
    for P in covs[1:]:
        assert np.linalg.eigvalsh(P).min() > 0
    # A keyframe's own covariance is its GTSAM marginal.
    kf_frames = [i for i, T in enumerate(res.T_w_c)
                 if any(np.allclose(T, K) for K in res.keyframe_poses.values())]
    assert len(kf_frames) >= 2
    for i in kf_frames[1:]:
        k = next(k for k, K in res.keyframe_poses.items() if np.allclose(res.T_w_c[i], K))
        np.testing.assert_allclose(covs[i], res.keyframe_covariances[k], rtol=1e-6,
                                   atol=1e-15)
    # Relative covariances for the NEES: consecutive frames and 1 s intervals.
    assert len(res.relative_covariances["frame"]) == len(res.timestamps) - 1
    assert all(p.b > p.a for p in res.relative_covariances["frame"])


def test_no_covariance_file_or_cost_when_off(tmp_path, synthetic_small):
    from datasets.tum import TumSequence
    from slam.config import PipelineConfig
    from slam.pipeline import run_slam
    from uncertainty.predictors import make_predictor

    seq = TumSequence(synthetic_small, max_frames=8)
    res = run_slam(seq, make_predictor("sensor"), PipelineConfig(covariances=False),
                   covariance_path=tmp_path / "c.txt")
    assert res.covariances is None and res.relative_covariances is None
    assert not (tmp_path / "c.txt").exists()


def _nees_of_run(folder, info_scale, frame_info_scale):
    import dataclasses

    from datasets.tum import TumSequence
    from slam.config import PipelineConfig
    from slam.covariance import nees_report
    from slam.pipeline import run_slam
    from uncertainty.predictors import make_predictor

    seq = TumSequence(folder)
    base = PipelineConfig()
    cfg = dataclasses.replace(
        base, backend=dataclasses.replace(base.backend, info_scale=info_scale),
        frame_info_scale=frame_info_scale)
    res = run_slam(seq, make_predictor("sensor"), cfg)
    return {k: nees_report(p, *seq.groundtruth, k) for k, p in res.relative_covariances.items()}


@pytest.mark.slow
def test_calibration_fitted_on_one_synthetic_sequence_holds_on_another(synthetic_small,
                                                                       tmp_path):
    """The sensor predictor on synthetic depth has a known noise model. Undeflated, the
    summed per-point information is over-confident by orders of magnitude (correlated
    terms); one scale per block fitted on one sequence calibrates another one."""
    from datasets.synthetic import SyntheticConfig, generate_sequence
    from slam.covariance import fit_information_scale

    other = tmp_path / "seq23"
    generate_sequence(other, frames=40, seed=23, config=SyntheticConfig(width=320, height=240))
    raw = _nees_of_run(synthetic_small, 1.0, 1.0)
    assert raw["frame"].summary()["nees_inside_95"] < 0.5  # over-confident without deflation
    s = fit_information_scale(raw["1s"].nees, 1.0)
    s_frame = fit_information_scale(raw["frame"].nees, 1.0)
    assert 0 < s < 1 and 0 < s_frame < 1
    held_out = _nees_of_run(other, s, s_frame)
    for interval in ("frame", "1s"):
        summary = held_out[interval].summary()
        assert summary["nees_intervals"] >= 8, summary
        assert 0.2 < summary["nees_mean"] < 4.0, (interval, summary)
        assert summary["nees_inside_95"] >= 0.75, (interval, summary)
