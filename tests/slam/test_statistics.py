"""slam.statistics: paired ratios, mean/std, and bootstrap intervals checked against
scipy.stats.bootstrap, closed-form bootstrap variances and a plain-loop two-stage bootstrap."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from slam.errors import SlamError
from slam.statistics import (
    BootstrapMethod,
    PairedRatios,
    bootstrap_means,
    mean_std,
    paired_ratios,
    ratio_summary,
)

N_BOOT = 10000


def _scipy_percentile(x, confidence, seed):
    res = stats.bootstrap((np.asarray(x),), np.mean, n_resamples=N_BOOT, method="percentile",
                          confidence_level=confidence, rng=seed)
    return res.confidence_interval.low, res.confidence_interval.high


# ------------------------------------------------------------------ paired_ratios


def test_paired_ratios_pair_runs_and_drop_missing_values():
    values = {
        "conf": {"a": 2.0, "b": 4.0, "c": 1.0, "d": 0.0, "e": 3.0},
        "niw": {"b": 2.0, "a": 1.0, "c": None, "d": 1.0, "e": float("nan"), "f": 1.0},
        "bad": {"a": -1.0, "b": float("inf")},
    }
    r = paired_ratios(values, reference="conf")
    assert r["niw"].run_ids == ("b", "a")  # c: None, d: reference 0, e: NaN, f: no reference
    np.testing.assert_array_equal(np.asarray(r["niw"]), [0.5, 0.5])
    assert len(r["bad"]) == 0 and r["bad"].values.dtype == np.float64
    np.testing.assert_array_equal(r["conf"].values, np.ones(4))  # a, b, c, e
    assert r["niw"].as_dict() == {"b": 0.5, "a": 0.5}
    assert not r["niw"].values.flags.writeable
    with pytest.raises(SlamError, match=r"reference scheme 'uniform' has no values; "
                                        r"schemes: conf, niw, bad"):
        paired_ratios(values, reference="uniform")


def test_mean_std_matches_numpy_and_is_quiet_for_one_value():
    x = [0.031, 0.029, 0.040, 0.035]
    values = {"conf": dict(enumerate(x)), "one": {0: 0.5, 1: None}, "none": {}}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = mean_std(values)
    assert out["conf"].mean == pytest.approx(np.mean(x), rel=1e-15)
    assert out["conf"].std == pytest.approx(np.std(x, ddof=1), rel=1e-15)
    assert out["conf"].n == 4
    assert (out["one"].mean, out["one"].n) == (0.5, 1) and math.isnan(out["one"].std)
    assert out["none"].n == 0 and math.isnan(out["none"].mean)
    assert out["one"].to_dict() == {"mean": 0.5, "std": None, "n": 1}


# ------------------------------------------------------------------ intervals vs scipy


@pytest.mark.parametrize("confidence", [0.95, 0.8])
@pytest.mark.parametrize("n", [5, 20])
def test_plain_interval_agrees_with_scipy_percentile_bootstrap(n, confidence):
    x = np.random.default_rng(n).lognormal(mean=-0.1, sigma=0.2, size=n)
    ours = ratio_summary(x, n_boot=N_BOOT, confidence=confidence, seed=3)
    lo, hi = _scipy_percentile(x, confidence, seed=11)
    assert ours.method == "plain" and not ours.degenerate and ours.n == n
    # Monte-Carlo error of a tail quantile from 1e4 resamples is ~3 % of the bootstrap
    # distribution's sd (~1 % of the interval's width); two independent draws differ by ~1.4x.
    tol = 0.06 * (hi - lo)
    assert ours.ci_low == pytest.approx(lo, abs=tol)
    assert ours.ci_high == pytest.approx(hi, abs=tol)
    assert ours.mean == pytest.approx(np.mean(x), rel=1e-14)
    assert ours.geometric_mean == pytest.approx(stats.gmean(x), rel=1e-12)
    assert (ours.min, ours.max) == (x.min(), x.max())


def test_cluster_interval_with_one_seed_per_sequence_is_the_plain_one():
    x = np.random.default_rng(2).lognormal(sigma=0.3, size=9)
    ratios = PairedRatios(run_ids=tuple((f"seq{k}", 0) for k in range(9)), values=x)
    ours = ratio_summary(ratios, seed=5)
    assert ours.method == "cluster" and ours.n_clusters == 9
    lo, hi = _scipy_percentile(x, 0.95, seed=6)
    assert ours.ci_low == pytest.approx(lo, abs=0.06 * (hi - lo))
    assert ours.ci_high == pytest.approx(hi, abs=0.06 * (hi - lo))


def test_correlated_seeds_widen_the_cluster_interval_to_the_per_sequence_one():
    # Seeds that agree within a sequence add no information: the cluster bootstrap is the
    # bootstrap of the per-sequence values, the plain one is overconfident by ~sqrt(seeds).
    per_seq = np.random.default_rng(4).lognormal(sigma=0.3, size=8)
    ids, vals = [], []
    for s, v in enumerate(per_seq):
        for seed in range(4):
            ids.append((f"s{s}", seed))
            vals.append(v)
    ratios = PairedRatios(run_ids=tuple(ids), values=np.array(vals))
    cluster = ratio_summary(ratios, seed=1)
    plain = ratio_summary(ratios, seed=1, method="plain")
    lo, hi = _scipy_percentile(per_seq, 0.95, seed=2)
    assert cluster.ci_low == pytest.approx(lo, abs=0.06 * (hi - lo))
    assert cluster.ci_high == pytest.approx(hi, abs=0.06 * (hi - lo))
    width_ratio = (cluster.ci_high - cluster.ci_low) / (plain.ci_high - plain.ci_low)
    assert 1.6 < width_ratio < 2.4, width_ratio


# ------------------------------------------------------------------ resampling itself


def test_bootstrap_variances_match_their_closed_forms():
    rng = np.random.default_rng(0)
    S, k = 4, 3
    y = rng.normal(1.0, 0.2, size=(S, k)) + rng.normal(0.0, 0.3, size=(S, 1))
    x = y.reshape(-1)
    n_boot = 200_000
    # Plain: Var* of the mean = (1/n) * (1/n) sum (x - mean)^2.
    plain = bootstrap_means(x, n_boot=n_boot, rng=np.random.default_rng(1))
    assert plain.var() == pytest.approx(np.var(x) / x.size, rel=0.02)
    assert plain.mean() == pytest.approx(x.mean(), abs=3 * plain.std() / math.sqrt(n_boot))
    # Two-stage, equal sizes: the mean of S iid cluster terms T with
    # Var T = var_s(ybar_s) + mean_s(within variance / k)  (divisors S and k, not S-1, k-1).
    clusters = np.repeat(np.arange(S), k)
    two = bootstrap_means(x, n_boot=n_boot, rng=np.random.default_rng(2), clusters=clusters)
    var_t = np.var(y.mean(axis=1)) + np.mean(np.var(y, axis=1) / k)
    assert two.var() == pytest.approx(var_t / S, rel=0.02)
    assert two.mean() == pytest.approx(x.mean(), abs=3 * two.std() / math.sqrt(n_boot))


def _loop_two_stage(x, clusters, n_boot, rng):
    members = [np.flatnonzero(clusters == c) for c in np.unique(clusters)]
    out = np.empty(n_boot)
    for b in range(n_boot):
        drawn = []
        for c in rng.integers(0, len(members), size=len(members)):
            drawn.extend(x[rng.choice(members[c], size=members[c].size, replace=True)])
        out[b] = np.mean(drawn)
    return out


def test_two_stage_with_unequal_seed_counts_matches_a_plain_loop():
    rng = np.random.default_rng(7)
    clusters = np.array([5, 5, 5, 1, 2, 2, 9, 9, 9, 9])  # any labels
    x = rng.lognormal(sigma=0.3, size=clusters.size) * (1 + 0.3 * clusters)
    ours = bootstrap_means(x, n_boot=40_000, rng=np.random.default_rng(8), clusters=clusters)
    ref = _loop_two_stage(x, clusters, 20_000, np.random.default_rng(9))
    sd = ref.std()
    for q in (0.025, 0.25, 0.5, 0.75, 0.975):
        assert np.quantile(ours, q) == pytest.approx(np.quantile(ref, q), abs=0.06 * sd), q
    assert ours.std() == pytest.approx(sd, rel=0.03)


# ------------------------------------------------------------------ properties


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(0.2, 5.0), min_size=2, max_size=12), st.integers(0, 2**31))
def test_interval_contains_the_mean_and_statistics_are_ordered(values, seed):
    s = ratio_summary(values, n_boot=2000, seed=seed)
    assert s.ci_low <= s.mean <= s.ci_high
    assert s.min <= s.ci_low and s.ci_high <= s.max
    assert s.geometric_mean <= s.mean * (1 + 1e-12)  # AM >= GM
    assert ratio_summary(values, n_boot=2000, seed=seed) == s  # reproducible


@pytest.mark.parametrize("method", ["plain", "cluster"])
def test_constant_ratio_gives_a_zero_width_interval(method):
    ratios = PairedRatios(run_ids=tuple((f"s{k % 3}", k) for k in range(7)),
                          values=np.full(7, 0.1))
    s = ratio_summary(ratios, method=method)
    assert s.ci_low == s.ci_high == s.mean == s.geometric_mean == 0.1
    assert not s.degenerate and s.method == method


def test_one_run_is_degenerate_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        one = ratio_summary(PairedRatios(run_ids=(("desk", 0),), values=np.array([0.9])))
        none = ratio_summary([])
    assert one.degenerate and one.method == "none" and one.n == 1 and one.n_boot == 0
    assert one.mean == one.min == one.max == 0.9
    assert math.isnan(one.ci_low) and math.isnan(one.ci_high)
    assert none.degenerate and none.n == 0 and math.isnan(none.mean)
    d = one.to_dict()
    assert d["ci_low"] is None and d["ci_high"] is None and d["mean"] == 0.9
    json.dumps(d, allow_nan=False)


def test_bad_arguments_are_clear_errors():
    with pytest.raises(SlamError, match="unknown bootstrap method 'bca'; valid: auto, plain, "
                                        "cluster"):
        ratio_summary([1.0, 2.0], method="bca")
    with pytest.raises(SlamError, match=r"cluster bootstrap needs run ids that are "
                                        r"\(sequence, seed\) pairs"):
        ratio_summary([1.0, 2.0], method=BootstrapMethod.CLUSTER)
    with pytest.raises(SlamError, match=r"finite and positive, got \[1.0, -2.0\]"):
        ratio_summary([1.0, -2.0])
    with pytest.raises(SlamError, match="confidence must be in"):
        ratio_summary([1.0, 2.0], confidence=95)
    with pytest.raises(SlamError, match="n_boot must be >= 1"):
        ratio_summary([1.0, 2.0], n_boot=0)
