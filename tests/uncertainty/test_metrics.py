"""Tests of uncertainty.metrics against independent references: brute-force loops over the
definitions of TRUST3R.md section 8, scipy (spearmanr, Rotation, cdist), hand-computed
examples."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation
from scipy.stats import spearmanr

from uncertainty import metrics as M
from uncertainty.errors import UncertaintyError


# --------------------------------------------------------------------------- brute-force refs
def _order(keys):
    """Stable ascending order by key, ties by index (python's sort, independent of numpy)."""
    return sorted(range(len(keys)), key=lambda i: (keys[i], i))


def _ref_aurc(err, unc, n_grid):
    n = len(err)
    order = _order(list(unc))
    cs, rs = [], []
    for k in range(n_grid + 1):
        c = k / n_grid
        keep = max(math.floor(k * n / n_grid), 1)
        rs.append(sum(err[i] for i in order[:keep]) / keep)
        cs.append(c)
    return sum((cs[j + 1] - cs[j]) * (rs[j + 1] + rs[j]) / 2 for j in range(n_grid))


def _ref_ause(err, unc, n_grid):
    n = len(err)
    ou, oe = _order(list(unc)), _order(list(err))
    ss, ds = [], []
    for k in range(n_grid):
        rem = math.ceil(k * n / n_grid)
        keep = max(n - rem, 1)
        e_u = sum(err[i] for i in ou[:keep]) / keep
        e_o = sum(err[i] for i in oe[:keep]) / keep
        ss.append(k / n_grid)
        ds.append(e_u - e_o)
    return sum((ss[j + 1] - ss[j]) * (ds[j + 1] + ds[j]) / 2 for j in range(len(ss) - 1))


# --------------------------------------------------------------------------- AURC / AUSE
def test_hand_computed_four_pixels():
    err = np.array([1.0, 2.0, 3.0, 4.0])
    # oracle order: R at c = 0, .25, .5, .75, 1 keeps 1, 1, 2, 3, 4 pixels: 1, 1, 1.5, 2, 2.5
    assert M.aurc(err, err, n_grid=4) == pytest.approx(0.25 * (0.5 + 1 + 1.5 + 2 + 1.25))
    assert M.ause(err, err, n_grid=4) == 0.0
    rev = np.array([0.4, 0.3, 0.2, 0.1])
    # reversed: R = 4, 4, 3.5, 3, 2.5 -> 3.4375
    assert M.aurc(err, rev, n_grid=4) == pytest.approx(3.4375)
    # s = 0, .25, .5, .75 removes 0..3; E_unc = 2.5, 3, 3.5, 4; E_oracle = 2.5, 2, 1.5, 1
    assert M.ause(err, rev, n_grid=4) == pytest.approx(0.25 * (0 + 1 + 2 + 1.5))
    s, e_unc, e_or = M.sparsification_curve(err, rev, n_grid=4)
    np.testing.assert_allclose(s, [0, 0.25, 0.5, 0.75])
    np.testing.assert_allclose(e_unc, [2.5, 3, 3.5, 4])
    np.testing.assert_allclose(e_or, [2.5, 2, 1.5, 1])
    c, r = M.risk_coverage_curve(err, rev, n_grid=4)
    np.testing.assert_allclose(c, [0, 0.25, 0.5, 0.75, 1])
    np.testing.assert_allclose(r, [4, 4, 3.5, 3, 2.5])


def test_ties_in_unc_keep_input_order():
    err = np.array([1.0, 2.0, 3.0, 4.0])
    # ties: the lower index counts as less uncertain
    assert M.ause(err, [0.0, 0.0, 1.0, 1.0], n_grid=4) == 0.0
    # order 2, 3, 0, 1 -> errors 3, 4, 1, 2; n_grid = 2 keeps 1, 2, 4: R = 3, 3.5, 2.5
    assert M.aurc(err, [1.0, 1.0, 0.0, 0.0], n_grid=2) == pytest.approx(0.5 * (1.5 + 3.5 + 1.25))
    assert M.aurc(err, np.zeros(4), n_grid=4) == M.aurc(err, err, n_grid=4)


@pytest.mark.parametrize("n,n_grid", [(1, 10), (7, 3), (13, 20), (50, 7), (101, 100)])
def test_matches_bruteforce_definition(n, n_grid):
    rng = np.random.default_rng(n * 31 + n_grid)
    err = rng.gamma(2.0, 0.1, n)
    unc = np.round(err + rng.normal(0, 0.1, n), 1)  # rounding creates ties
    assert M.aurc(err, unc, n_grid) == pytest.approx(_ref_aurc(err, unc, n_grid), rel=1e-12)
    assert M.ause(err, unc, n_grid) == pytest.approx(
        _ref_ause(err, unc, n_grid), rel=1e-12, abs=1e-15
    )


def test_oracle_ranking():
    rng = np.random.default_rng(0)
    err = rng.exponential(0.05, 5000)
    err[::7] = err[3]  # ties in the error
    assert abs(M.ause(err, err)) < 1e-12
    assert abs(M.ause(err, 3.0 * err + 1.0)) < 1e-12  # any monotone transform is the oracle
    oracle = _ref_aurc(err, err, 100)
    assert M.aurc(err, err) == pytest.approx(oracle, rel=1e-12)
    assert M.aurc(err, np.sqrt(err)) == pytest.approx(oracle, rel=1e-12)
    # the oracle is the best ranking: any other is at least as bad
    noisy = err + rng.normal(0, 0.05, err.size)
    assert M.aurc(err, noisy) > oracle
    assert M.ause(err, noisy) > 0


def test_reverse_ranking_worse_than_random():
    rng = np.random.default_rng(1)
    err = rng.gamma(1.5, 0.1, 2000)
    rand_aurc, rand_ause = [], []
    for _ in range(8):
        u = rng.permutation(err.size).astype(float)
        rand_aurc.append(M.aurc(err, u))
        rand_ause.append(M.ause(err, u))
    assert M.aurc(err, -err) > np.mean(rand_aurc)
    assert M.ause(err, -err) > np.mean(rand_ause)
    # random ranking is flat at the mean error: AURC ~ mean error
    assert np.mean(rand_aurc) == pytest.approx(err.mean(), rel=0.05)


@pytest.mark.parametrize("value", [0.0, 0.037, 2.5])
def test_constant_error(value):
    rng = np.random.default_rng(2)
    err = np.full(1234, value)
    unc = rng.normal(size=err.size)
    assert M.aurc(err, unc, n_grid=37) == pytest.approx(value, rel=1e-14, abs=1e-15)
    assert abs(M.ause(err, unc)) < 1e-14


def test_nonfinite_pairs_ignored_and_errors():
    err = np.array([1.0, np.nan, 2.0, 3.0, 4.0, 5.0])
    unc = np.array([0.1, 0.2, np.inf, 0.3, 0.4, np.nan])
    keep = [0, 3, 4]
    assert M.aurc(err, unc, 5) == M.aurc(err[keep], unc[keep], 5)
    assert M.ause(err, unc, 5) == M.ause(err[keep], unc[keep], 5)
    with pytest.raises(UncertaintyError, match="same shape"):
        M.aurc(np.ones(3), np.ones(4))
    with pytest.raises(UncertaintyError, match="no valid"):
        M.ause(np.full(3, np.nan), np.ones(3))
    with pytest.raises(UncertaintyError, match="no valid"):
        M.spearman(np.ones(0), np.ones(0))
    with pytest.raises(UncertaintyError, match="n_grid"):
        M.aurc(np.ones(3), np.ones(3), n_grid=0)


def test_large_image_vectorised():
    rng = np.random.default_rng(3)
    n = 307_200
    err = rng.gamma(2.0, 0.02, n)
    unc = err * rng.lognormal(0, 0.5, n)
    c, r = M.risk_coverage_curve(err, unc, 100)
    assert c.shape == r.shape == (101,)
    assert r[-1] == pytest.approx(err.mean(), rel=1e-12)
    s, eu, eo = M.sparsification_curve(err, unc, 100)
    assert s.shape == eu.shape == eo.shape == (100,)
    assert np.all(eo <= eu + 1e-15)
    # spot-check one grid point directly
    k = 37
    keep = (k * n) // 100
    idx = np.argsort(unc, kind="stable")[:keep]
    assert r[k] == pytest.approx(err[idx].mean(), rel=1e-10)


# --------------------------------------------------------------------------- Spearman
@pytest.mark.parametrize("ties", [False, True])
def test_spearman_vs_scipy(ties):
    rng = np.random.default_rng(4)
    err = rng.normal(size=500)
    unc = err + rng.normal(size=500)
    if ties:
        err, unc = np.round(err, 0), np.round(unc, 1)
    assert M.spearman(err, unc) == pytest.approx(spearmanr(err, unc).statistic, abs=1e-12)
    assert M.spearman(err, -unc) == pytest.approx(-spearmanr(err, unc).statistic, abs=1e-12)
    assert M.spearman(err, err) == pytest.approx(1.0, abs=1e-12)
    assert math.isnan(M.spearman(err, np.ones_like(err)))


# --------------------------------------------------------------------------- Sim(3)
def _random_sim3(rng):
    s = float(rng.uniform(0.2, 5.0))
    R = Rotation.random(random_state=rng).as_matrix()
    t = rng.normal(0, 3, 3)
    return s, R, t


@pytest.mark.parametrize("seed", range(5))
def test_umeyama_recovers_random_sim3(seed):
    rng = np.random.default_rng(10 + seed)
    s, R, t = _random_sim3(rng)
    src = rng.normal(size=(50, 3))
    dst = s * src @ R.T + t
    s_hat, R_hat, t_hat = M.umeyama_sim3(src, dst)
    assert s_hat == pytest.approx(s, rel=1e-10)
    np.testing.assert_allclose(R_hat, R, atol=1e-10)
    np.testing.assert_allclose(t_hat, t, atol=1e-9)
    np.testing.assert_allclose(M.apply_sim3(s_hat, R_hat, t_hat, src), dst, atol=1e-9)
    np.testing.assert_allclose(M.alignment_errors(src, dst), 0.0, atol=1e-9)
    # rigid variant recovers a pure rotation + translation
    s1, R1, t1 = M.umeyama_sim3(src, src @ R.T + t, with_scale=False)
    assert s1 == 1.0
    np.testing.assert_allclose(R1, R, atol=1e-10)
    np.testing.assert_allclose(t1, t, atol=1e-9)


def test_umeyama_weighted_outliers_at_zero_weight():
    rng = np.random.default_rng(20)
    s, R, t = _random_sim3(rng)
    src = rng.normal(size=(60, 3))
    dst = s * src @ R.T + t
    bad = rng.choice(60, 15, replace=False)
    dst[bad] += rng.normal(0, 5, (15, 3))
    w = rng.uniform(0.5, 2.0, 60)
    w[bad] = 0.0
    s_hat, R_hat, t_hat = M.umeyama_sim3(src, dst, weights=w)
    assert s_hat == pytest.approx(s, rel=1e-10)
    np.testing.assert_allclose(R_hat, R, atol=1e-10)
    np.testing.assert_allclose(t_hat, t, atol=1e-9)
    e = M.alignment_errors(src, dst, weights=w)
    good = np.setdiff1d(np.arange(60), bad)
    np.testing.assert_allclose(e[good], 0.0, atol=1e-9)
    assert np.all(e[bad] > 1e-3)
    # unweighted fit is pulled off by the outliers
    assert M.umeyama_sim3(src, dst)[0] != pytest.approx(s, rel=1e-3)


def test_umeyama_noisy_vs_kabsch_reference_and_reflection():
    rng = np.random.default_rng(21)
    s, R, t = _random_sim3(rng)
    src = rng.normal(size=(40, 3))
    dst = s * src @ R.T + t + rng.normal(0, 0.1, (40, 3))
    w = rng.uniform(0.1, 1.0, 40)
    s_hat, R_hat, t_hat = M.umeyama_sim3(src, dst, weights=w)
    mu_s, mu_d = w @ src / w.sum(), w @ dst / w.sum()
    # scipy's weighted Kabsch on centred points gives the same rotation
    R_ref = Rotation.align_vectors(dst - mu_d, src - mu_s, weights=w)[0].as_matrix()
    np.testing.assert_allclose(R_hat, R_ref, atol=1e-8)
    # closed-form optimal scale for fixed R, and optimal t for fixed s, R
    a, b = src - mu_s, dst - mu_d
    s_ref = np.sum(w * np.einsum("ij,ij->i", b, a @ R_ref.T)) / np.sum(w * np.sum(a * a, 1))
    assert s_hat == pytest.approx(s_ref, rel=1e-8)
    np.testing.assert_allclose(t_hat, mu_d - s_hat * R_ref @ mu_s, atol=1e-8)
    # a mirrored target: the answer must still be a proper rotation
    mirrored = src * np.array([1.0, 1.0, -1.0])
    _, R_m, _ = M.umeyama_sim3(src, mirrored)
    assert np.linalg.det(R_m) == pytest.approx(1.0)
    np.testing.assert_allclose(R_m @ R_m.T, np.eye(3), atol=1e-12)


def test_alignment_errors_nan_rows_and_shapes():
    rng = np.random.default_rng(22)
    s, R, t = _random_sim3(rng)
    src = rng.normal(size=(30, 3))
    dst = s * src @ R.T + t
    src[4] = np.nan
    dst[9, 1] = np.inf
    e = M.alignment_errors(src, dst)
    assert np.isnan(e[4]) and np.isnan(e[9])
    np.testing.assert_allclose(np.delete(e, [4, 9]), 0.0, atol=1e-9)
    with pytest.raises(UncertaintyError):
        M.umeyama_sim3(np.zeros((5, 3)), np.ones((5, 3)))
    with pytest.raises(UncertaintyError):
        M.umeyama_sim3(np.zeros((5, 2)), np.ones((5, 2)))
    with pytest.raises(UncertaintyError):
        M.umeyama_sim3(src[:3], dst[:4])


def test_mae_rmse():
    e = np.array([3.0, -4.0, np.nan, 0.0])
    assert M.mae(e) == pytest.approx(7.0 / 3.0)
    assert M.rmse(e) == pytest.approx(math.sqrt(25.0 / 3.0))
    with pytest.raises(UncertaintyError):
        M.mae([np.nan])


# --------------------------------------------------------------------------- NLL
def test_nll_raw():
    lp = np.array([[-1.0, -2.0], [-3.0, np.nan]])
    mask = np.array([[True, True], [True, False]])
    assert M.nll_raw(lp, mask) == pytest.approx(2.0)
    assert M.nll_raw(np.array([-1.0, -np.inf]), None) == np.inf
    with pytest.raises(UncertaintyError, match="NaN"):
        M.nll_raw(lp)
    with pytest.raises(UncertaintyError, match="no valid"):
        M.nll_raw(lp, np.zeros((2, 2), bool))
    with pytest.raises(UncertaintyError):
        M.nll_raw(lp, mask[:1])


# --------------------------------------------------------------------------- point clouds
def test_pointcloud_vs_bruteforce():
    rng = np.random.default_rng(30)
    gt = rng.uniform(0, 1, (80, 3))
    pred = gt[:60] + rng.normal(0, 0.04, (60, 3))
    out = M.pointcloud_metrics(pred, gt, threshold=0.05)
    d = cdist(pred, gt)
    acc, comp = d.min(1).mean(), d.min(0).mean()
    p, r = (d.min(1) < 0.05).mean(), (d.min(0) < 0.05).mean()
    assert out["accuracy"] == pytest.approx(acc, rel=1e-12)
    assert out["completeness"] == pytest.approx(comp, rel=1e-12)
    assert out["chamfer"] == pytest.approx((acc + comp) / 2, rel=1e-12)
    assert out["precision"] == pytest.approx(p)
    assert out["recall"] == pytest.approx(r)
    assert out["f1"] == pytest.approx(2 * p * r / (p + r))
    assert 0 < p < 1 and 0 < r < 1  # the threshold actually splits the points


def test_pointcloud_hand_example():
    gt = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    pred = np.array([[0.0, 0, 0.01]])
    out = M.pointcloud_metrics(pred, gt, threshold=0.05)
    assert out["accuracy"] == pytest.approx(0.01)
    assert out["completeness"] == pytest.approx((0.01 + math.hypot(1.0, 0.01)) / 2)
    assert out["precision"] == 1.0 and out["recall"] == 0.5
    assert out["f1"] == pytest.approx(2 / 3)
    far = M.pointcloud_metrics(pred + 10, gt)
    assert far["f1"] == 0.0
    # the threshold is strict: a point at exactly 0.05 m does not count
    edge = M.pointcloud_metrics(np.array([[0.0, 0, 0.05]]), gt[:1], threshold=0.05)
    assert edge["precision"] == 0.0 and edge["recall"] == 0.0


# --------------------------------------------------------------------------- ring / AUROC
FOOTPRINT_R3 = np.array(
    [
        [0, 0, 0, 1, 0, 0, 0],
        [0, 1, 1, 1, 1, 1, 0],
        [1, 1, 1, 1, 1, 1, 1],
        [1, 1, 1, 1, 1, 1, 1],
        [1, 1, 1, 1, 1, 1, 1],
        [0, 1, 1, 1, 1, 1, 0],
        [0, 0, 0, 1, 0, 0, 0],
    ],
    bool,
)

# 7x7 square at rows/cols 4..10 of a 15x15 image, footprint above: dilation is the square
# grown by the footprint (13x13 with clipped corners), erosion leaves only the centre (7, 7).
RING_SQUARE = """
...............
....#######....
..###########..
.#############.
.#############.
.#############.
.#############.
.######.######.
.#############.
.#############.
.#############.
.#############.
..###########..
....#######....
...............
"""


def test_footprint_is_documented_disk():
    np.testing.assert_array_equal(M.disk_footprint(3), FOOTPRINT_R3)


def test_ring_mask_square_hand_computed():
    mask = np.zeros((15, 15), bool)
    mask[4:11, 4:11] = True
    expected = np.array([[ch == "#" for ch in row] for row in RING_SQUARE.split()])
    np.testing.assert_array_equal(M.ring_mask(mask, 3), expected)


def _ref_ring(mask, fp):
    """Direct set definition; outside pixels neither dilate nor erode."""
    H, W = mask.shape
    r = fp.shape[0] // 2
    offs = [
        (dy - r, dx - r) for dy in range(fp.shape[0]) for dx in range(fp.shape[1]) if fp[dy, dx]
    ]
    out = np.zeros_like(mask)
    for y in range(H):
        for x in range(W):
            inside = [(y + dy, x + dx) for dy, dx in offs if 0 <= y + dy < H and 0 <= x + dx < W]
            dil = any(mask[p] for p in inside)
            ero = all(mask[p] for p in inside)
            out[y, x] = dil and not ero
    return out


def test_ring_mask_vs_bruteforce_with_border():
    rng = np.random.default_rng(40)
    mask = np.zeros((20, 24), bool)
    mask[0:9, 0:10] = True  # touches the border
    mask[12:18, 14:22] = True
    mask |= rng.random(mask.shape) < 0.03
    np.testing.assert_array_equal(M.ring_mask(mask), _ref_ring(mask, FOOTPRINT_R3))
    # along the border edge of the first block there is no ring
    assert not M.ring_mask(mask)[0, 2]


def _ref_auroc(s, y):
    pos, neg = s[y], s[~y]
    wins = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return wins / (pos.size * neg.size)


@pytest.mark.parametrize("seed", range(3))
def test_auroc_vs_pairwise(seed):
    rng = np.random.default_rng(50 + seed)
    y = rng.random(400) < 0.3
    s = np.round(rng.normal(size=400) + y, 1)  # ties
    assert M.auroc(s, y) == pytest.approx(_ref_auroc(s, y), abs=1e-12)
    assert M.auroc(-s, y) == pytest.approx(1 - _ref_auroc(s, y), abs=1e-12)
    assert M.auroc(np.zeros(400), y) == 0.5
    with pytest.raises(UncertaintyError, match="both classes"):
        M.auroc(s, np.zeros(400, bool))


def _ref_fpr_at_tpr(s, y, tpr):
    best = np.inf
    for tau in np.unique(s):
        pred = s >= tau
        if pred[y].mean() >= tpr:
            best = min(best, pred[~y].mean())
    return best


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("tpr", [0.95, 0.5, 1.0])
def test_fpr_at_tpr_vs_threshold_scan(seed, tpr):
    rng = np.random.default_rng(60 + seed)
    y = rng.random(300) < 0.4
    s = np.round(rng.normal(size=300) + 1.5 * y, 1)
    assert M.fpr_at_tpr(s, y, tpr) == pytest.approx(_ref_fpr_at_tpr(s, y, tpr), abs=1e-15)


def test_fpr_at_tpr_hand_example():
    s = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    y = np.array([True, False, True, False, False])
    # TPR reaches 1 at tau = 0.7, where 1 of 3 negatives is above
    assert M.fpr_at_tpr(s, y, 0.95) == pytest.approx(1 / 3)
    assert M.fpr_at_tpr(s, y, 0.5) == 0.0


# --------------------------------------------------------------------------- reports
def test_per_image_report_and_average():
    rng = np.random.default_rng(70)
    reports = []
    for _ in range(3):
        err = rng.gamma(2, 0.05, 300)
        unc = err + rng.normal(0, 0.05, 300)
        rep = M.per_image_report(err, unc)
        assert set(rep) == set(M.REPORT_KEYS)
        assert rep["aurc"] == M.aurc(err, unc)
        assert rep["rmse"] == pytest.approx(np.sqrt(np.mean(err**2)))
        reports.append(rep)
    avg = M.average_reports(reports)
    for key in M.REPORT_KEYS:
        assert avg[key] == pytest.approx(np.mean([r[key] for r in reports]))
    # per image, then averaged: not the pooled metric
    e1, e2 = np.ones(10), np.full(1000, 3.0)
    u1, u2 = rng.random(10), rng.random(1000)
    avg = M.average_reports([M.per_image_report(e1, u1), M.per_image_report(e2, u2)])
    assert avg["mae"] == pytest.approx(2.0)
    nan_rep = dict(reports[0], spearman=float("nan"))
    assert math.isnan(M.average_reports([nan_rep, reports[1]])["spearman"])
    assert (
        M.average_reports([nan_rep, reports[1]], skip_nan=True)["spearman"]
        == (reports[1]["spearman"])
    )
    with pytest.raises(UncertaintyError):
        M.average_reports([])
    with pytest.raises(UncertaintyError, match="keys"):
        M.average_reports([reports[0], {"aurc": 1.0}])
