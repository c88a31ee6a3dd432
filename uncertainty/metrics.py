"""Uncertainty-quantification and geometry metrics of the evaluation protocol
(docs/TRUST3R.md section 8): per image, then averaged over the dataset.

numpy / scipy / OpenCV only. Every function takes arrays and returns new arrays or floats.

Conventions shared by the ranking metrics (``aurc``, ``ause``, ``spearman``,
``risk_coverage_curve``, ``sparsification_curve``, ``per_image_report``):

- ``err`` and ``unc`` are the per-pixel error e_i = ||x_hat_i - x*_i|| (metres) and a scalar
  uncertainty u_i (any unit; only its order matters) of ONE image, same shape, flattened.
- A pair (e_i, u_i) is valid iff both are finite; invalid pairs are ignored. No valid pair,
  or a shape mismatch, raises ``UncertaintyError``.
- Ordering: pixels are ranked by ascending u with a *stable* sort, so ties in u keep their
  input order (a lower index counts as less uncertain). "Keep the k least uncertain" keeps
  the first k of that order, "remove the k most uncertain" drops the last k. The oracle
  ranks by ascending e the same way. The result is deterministic for a given input order.
- Grids are uniform with ``n_grid`` intervals; pixel counts are computed in exact integer
  arithmetic (floor(k N / n_grid), ceil(k N / n_grid)) so that no float rounding moves a
  grid point across a pixel.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import cv2
import numpy as np
from scipy.spatial import cKDTree
from scipy.stats import rankdata

from uncertainty.errors import UncertaintyError

#: Default number of grid intervals of the risk-coverage and sparsification curves.
DEFAULT_N_GRID = 100

#: Keys of ``per_image_report``.
REPORT_KEYS = ("aurc", "ause", "spearman", "mae", "rmse")


# --------------------------------------------------------------------------- helpers


def _valid_pairs(err, unc, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Flatten ``err``/``unc`` to float64 and drop pairs where either is non-finite."""
    e = np.asarray(err, dtype=np.float64)
    u = np.asarray(unc, dtype=np.float64)
    if e.shape != u.shape:
        raise UncertaintyError(
            f"{name}: err and unc must have the same shape, got {e.shape} and {u.shape}"
        )
    e, u = e.ravel(), u.ravel()
    ok = np.isfinite(e) & np.isfinite(u)
    if not ok.any():
        raise UncertaintyError(f"{name}: no valid (finite err and unc) entries among {e.size}")
    return e[ok], u[ok]


def _check_n_grid(n_grid, name: str) -> int:
    if isinstance(n_grid, bool) or not isinstance(n_grid, (int, np.integer)) or n_grid < 1:
        raise UncertaintyError(f"{name}: n_grid must be an integer >= 1, got {n_grid!r}")
    return int(n_grid)


def _prefix_means(values_sorted: np.ndarray) -> np.ndarray:
    """(N + 1,) array whose entry k is the mean of the first k values (entry 0 is NaN).

    The global mean is subtracted before the cumulative sum to limit round-off: a constant
    input gives exactly that constant for every k.
    """
    n = values_sorted.size
    ref = float(np.mean(values_sorted))
    csum = np.concatenate(([0.0], np.cumsum(values_sorted - ref)))
    out = np.full(n + 1, np.nan)
    k = np.arange(1, n + 1, dtype=np.float64)
    out[1:] = ref + csum[1:] / k
    return out


# --------------------------------------------------------------------------- risk-coverage


def risk_coverage_curve(err, unc, n_grid: int = DEFAULT_N_GRID) -> tuple[np.ndarray, np.ndarray]:
    """Risk-coverage curve R(c) (Geifman & El-Yaniv 2017; TRUST3R.md section 8).

    Grid: c_k = k / n_grid, k = 0..n_grid (both ends included). At coverage c the
    floor(c N) least-uncertain valid pixels are kept and R(c) is their mean error. Where
    floor(c N) = 0 (always at c = 0, and for c < 1/N) one pixel, the least uncertain, is
    kept instead, i.e. R takes its right limit; this keeps R finite and makes a constant
    error give a constant curve.

    Args:
        err: (N,) or any shape, float, per-pixel error (metres).
        unc: same shape as ``err``, float, scalar uncertainty (higher = less trusted).
        n_grid: number of uniform grid intervals (>= 1).

    Returns:
        coverage: (n_grid + 1,) float64 in [0, 1].
        risk: (n_grid + 1,) float64, units of ``err``.
    """
    n_grid = _check_n_grid(n_grid, "risk_coverage_curve")
    e, u = _valid_pairs(err, unc, "risk_coverage_curve")
    n = e.size
    means = _prefix_means(e[np.argsort(u, kind="stable")])
    k = np.arange(n_grid + 1)
    n_keep = np.maximum((k * n) // n_grid, 1)
    return k / n_grid, means[n_keep]


def aurc(err, unc, n_grid: int = DEFAULT_N_GRID) -> float:
    """Area under the risk-coverage curve (TRUST3R.md section 8), lower is better.

    Trapezoid rule over the grid of ``risk_coverage_curve`` (c in [0, 1], n_grid uniform
    intervals). The oracle value is ``aurc(err, err)``; a constant error e gives e.

    Returns:
        float, units of ``err``.
    """
    coverage, risk = risk_coverage_curve(err, unc, n_grid)
    return float(np.trapezoid(risk, coverage))


# --------------------------------------------------------------------------- sparsification


def sparsification_curve(
    err, unc, n_grid: int = DEFAULT_N_GRID
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sparsification curves (Ilg et al. 2018, "Uncertainty estimates and multi-hypotheses
    networks for optical flow"; TRUST3R.md section 8).

    Grid: s_k = k / n_grid, k = 0..n_grid - 1; the point s = 1, where every pixel would be
    removed, is excluded. At fraction s the ceil(s N) most-uncertain valid pixels are
    removed and E_unc(s) is the mean error of the rest; E_oracle(s) removes the ceil(s N)
    largest errors instead. If the grid is finer than the pixels (n_grid > N) and
    ceil(s N) reaches N before s = 1, N - 1 pixels are removed (one is always kept).

    Args:
        err: (N,) or any shape, float, per-pixel error (metres).
        unc: same shape as ``err``, float, scalar uncertainty.
        n_grid: number of uniform grid intervals on [0, 1] (>= 1).

    Returns:
        fraction_removed: (n_grid,) float64 in [0, 1).
        error_unc: (n_grid,) float64, E_unc(s), units of ``err``.
        error_oracle: (n_grid,) float64, E_oracle(s) <= E_unc(s).
    """
    n_grid = _check_n_grid(n_grid, "sparsification_curve")
    e, u = _valid_pairs(err, unc, "sparsification_curve")
    n = e.size
    means_unc = _prefix_means(e[np.argsort(u, kind="stable")])
    means_oracle = _prefix_means(e[np.argsort(e, kind="stable")])
    k = np.arange(n_grid)
    n_removed = -((-k * n) // n_grid)  # ceil(k N / n_grid), exact
    n_keep = np.maximum(n - n_removed, 1)
    return k / n_grid, means_unc[n_keep], means_oracle[n_keep]


def ause(err, unc, n_grid: int = DEFAULT_N_GRID) -> float:
    """Area under the sparsification error, AUSE = int (E_unc(s) - E_oracle(s)) ds
    (Ilg et al. 2018; TRUST3R.md section 8), lower is better, 0 for the oracle ranking.

    Trapezoid rule over the grid of ``sparsification_curve``: s in [0, 1 - 1/n_grid] with
    n_grid uniform intervals on [0, 1], the s = 1 point excluded (so with n_grid = 1 the
    area is 0).

    Returns:
        float, units of ``err``.
    """
    s, e_unc, e_oracle = sparsification_curve(err, unc, n_grid)
    if s.size < 2:
        return 0.0
    return float(np.trapezoid(e_unc - e_oracle, s))


# --------------------------------------------------------------------------- rank correlation


def spearman(err, unc) -> float:
    """Spearman rank correlation rho between u and e (TRUST3R.md section 8): the Pearson
    correlation of their average ranks (ties get the mean rank), as ``scipy.stats.spearmanr``.

    Returns:
        float in [-1, 1]; NaN if err or unc is constant over the valid pixels (rho is
        undefined there).
    """
    e, u = _valid_pairs(err, unc, "spearman")
    re = rankdata(e) - 0.5 * (e.size + 1)
    ru = rankdata(u) - 0.5 * (u.size + 1)
    denom = np.sqrt(np.dot(re, re) * np.dot(ru, ru))
    if denom == 0.0:
        return float("nan")
    return float(np.clip(np.dot(re, ru) / denom, -1.0, 1.0))


# --------------------------------------------------------------------------- Sim(3) alignment


def _points(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise UncertaintyError(f"{name}: expected (N, 3) points, got shape {a.shape}")
    return a


def _weights(weights, n: int, name: str) -> np.ndarray:
    if weights is None:
        return np.ones(n)
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (n,):
        raise UncertaintyError(f"{name}: weights must have shape ({n},), got {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise UncertaintyError(f"{name}: weights must be finite and >= 0")
    if w.sum() <= 0:
        raise UncertaintyError(f"{name}: weights sum to {w.sum()}, need > 0")
    return w


def umeyama_sim3(
    src, dst, weights=None, with_scale: bool = True
) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity dst ~= s R src + t (Umeyama 1991, "Least-squares estimation
    of transformation parameters between two point patterns", eqs. 34-43), weighted.

    Minimises sum_i w_i ||dst_i - (s R src_i + t)||^2 over s > 0, R in SO(3), t. With
    weighted centroids mu_src, mu_dst, cross-covariance
    C = sum_i w_i (dst_i - mu_dst)(src_i - mu_src)^T / W = U D V^T and
    S = diag(1, 1, sign(det U det V)) (so R is a rotation, never a reflection):
    R = U S V^T, s = tr(D S) / var_src, t = mu_dst - s R mu_src, with
    var_src = sum_i w_i ||src_i - mu_src||^2 / W.

    Args:
        src: (N, 3) float, points to transform (any length unit).
        dst: (N, 3) float, target points, same unit.
        weights: (N,) float >= 0 with positive sum, or None for uniform; a zero weight
            removes the point from the fit.
        with_scale: if False, s = 1 (rigid SE(3) fit, Kabsch).

    Returns:
        s: float > 0 (1.0 if ``with_scale`` is False).
        R: (3, 3) float64 rotation, det = +1.
        t: (3,) float64, unit of ``dst``.

    Raises:
        UncertaintyError: bad shapes, non-finite points among weighted ones, bad weights, or
            src collapsed to one point (scale undefined).
    """
    a = _points(src, "umeyama_sim3 src")
    b = _points(dst, "umeyama_sim3 dst")
    if a.shape != b.shape:
        raise UncertaintyError(f"umeyama_sim3: src {a.shape} and dst {b.shape} differ")
    w = _weights(weights, a.shape[0], "umeyama_sim3")
    used = w > 0
    if not (np.all(np.isfinite(a[used])) and np.all(np.isfinite(b[used]))):
        raise UncertaintyError("umeyama_sim3: non-finite points with positive weight")
    a, b, w = a[used], b[used], w[used] / w[used].sum()
    mu_a = w @ a
    mu_b = w @ b
    ac = a - mu_a
    bc = b - mu_b
    cov = (bc * w[:, None]).T @ ac
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    if with_scale:
        var_a = float(w @ np.einsum("ij,ij->i", ac, ac))
        if var_a <= 0.0:
            raise UncertaintyError("umeyama_sim3: src points coincide, scale is undefined")
        s = float(D @ S) / var_a
    else:
        s = 1.0
    t = mu_b - s * (R @ mu_a)
    return s, R, t


def apply_sim3(s: float, R, t, x) -> np.ndarray:
    """Apply y = s R x + t to points.

    Args:
        s: float scale; R: (3, 3) rotation; t: (3,) translation.
        x: (*, 3) float points.

    Returns:
        (*, 3) float64, new array.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.shape[-1:] != (3,):
        raise UncertaintyError(f"apply_sim3: expected (*, 3) points, got shape {x.shape}")
    return s * (x @ np.asarray(R, dtype=np.float64).T) + np.asarray(t, dtype=np.float64)


def alignment_errors(pred, gt, weights=None) -> np.ndarray:
    """Per-point errors e_i = ||s R pred_i + t - gt_i|| after the (weighted) Umeyama Sim(3)
    alignment of ``pred`` onto ``gt`` (TRUST3R.md section 8: per-image alignment before
    geometric errors).

    Rows where ``pred`` or ``gt`` is non-finite take no part in the fit and get NaN error
    (which the ranking metrics then ignore).

    Args:
        pred: (N, 3) float, predicted points (any scale; the fit absorbs it).
        gt: (N, 3) float, ground-truth points, metres.
        weights: (N,) float >= 0 or None (uniform) for the fit.

    Returns:
        (N,) float64 errors, metres (NaN where invalid).
    """
    p = _points(pred, "alignment_errors pred")
    g = _points(gt, "alignment_errors gt")
    if p.shape != g.shape:
        raise UncertaintyError(f"alignment_errors: pred {p.shape} and gt {g.shape} differ")
    w = _weights(weights, p.shape[0], "alignment_errors")
    ok = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(g), axis=1)
    w = np.where(ok, w, 0.0)
    if w.sum() <= 0:
        raise UncertaintyError("alignment_errors: no finite point with positive weight")
    s, R, t = umeyama_sim3(np.where(ok[:, None], p, 0.0), np.where(ok[:, None], g, 0.0), w)
    out = np.full(p.shape[0], np.nan)
    out[ok] = np.linalg.norm(apply_sim3(s, R, t, p[ok]) - g[ok], axis=1)
    return out


def _finite_errors(err, name: str) -> np.ndarray:
    e = np.asarray(err, dtype=np.float64).ravel()
    e = e[np.isfinite(e)]
    if e.size == 0:
        raise UncertaintyError(f"{name}: no finite errors")
    return e


def mae(err) -> float:
    """Mean absolute error, mean of the finite entries of ``err`` (any shape, metres)."""
    return float(np.mean(np.abs(_finite_errors(err, "mae"))))


def rmse(err) -> float:
    """Root-mean-square error, sqrt(mean e^2) over the finite entries of ``err`` (metres)."""
    e = _finite_errors(err, "rmse")
    return float(np.sqrt(np.mean(e * e)))


# --------------------------------------------------------------------------- NLL


def nll_raw(logpdf, mask=None) -> float:
    """Mean negative log-likelihood, -(1/|V|) sum_{i in V} log p(x*_i | theta_i), in the raw
    (unaligned) frame (TRUST3R.md section 8): ``logpdf`` must be evaluated at the ground
    truth as given, without any Sim(3) alignment, e.g. the Student-t log-density of
    section 2 in nats.

    Args:
        logpdf: (H, W) or any shape, float, per-pixel log-density (nats; for a density over
            metres^3 it depends on the unit).
        mask: bool array of the same shape, the validity set V; None means every pixel.

    Returns:
        float, nats per pixel; +inf if some valid pixel has log-density -inf.

    Raises:
        UncertaintyError: shape mismatch, empty V, or NaN / +inf log-density inside V.
    """
    lp = np.asarray(logpdf, dtype=np.float64)
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != lp.shape:
            raise UncertaintyError(f"nll_raw: mask {m.shape} and logpdf {lp.shape} differ")
        if m.dtype != np.bool_:
            raise UncertaintyError(f"nll_raw: mask must be bool, got {m.dtype}")
        lp = lp[m]
    lp = lp.ravel()
    if lp.size == 0:
        raise UncertaintyError("nll_raw: no valid pixels")
    if np.any(np.isnan(lp)) or np.any(lp == np.inf):
        raise UncertaintyError("nll_raw: NaN or +inf log-density among valid pixels")
    return float(-np.mean(lp))


# --------------------------------------------------------------------------- point clouds


def pointcloud_metrics(pred, gt, threshold: float = 0.05) -> dict[str, float]:
    """Point-cloud reconstruction metrics on aligned points (TRUST3R.md section 8; as in
    DUSt3R/MASt3R evaluation and Knapitsch et al. 2017 for F-score).

    With d(p, Q) the Euclidean distance from p to its nearest neighbour in Q
    (``scipy.spatial.cKDTree``):
    accuracy = mean_{p in pred} d(p, gt); completeness = mean_{q in gt} d(q, pred);
    chamfer = (accuracy + completeness) / 2; precision = fraction of pred with
    d(p, gt) < threshold; recall = fraction of gt with d(q, pred) < threshold (strict);
    f1 = 2 P R / (P + R), 0 when P + R = 0.

    Args:
        pred: (N, 3) float, predicted points (already aligned to gt), metres.
        gt: (M, 3) float, ground-truth points, metres.
        threshold: float > 0, metres.

    Returns:
        dict with keys accuracy, completeness, chamfer (metres), precision, recall, f1.
    """
    p = _points(pred, "pointcloud_metrics pred")
    g = _points(gt, "pointcloud_metrics gt")
    if p.shape[0] == 0 or g.shape[0] == 0:
        raise UncertaintyError(
            f"pointcloud_metrics: empty cloud (pred {p.shape[0]}, gt {g.shape[0]} points)"
        )
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(g))):
        raise UncertaintyError("pointcloud_metrics: non-finite points")
    if not (np.isfinite(threshold) and threshold > 0):
        raise UncertaintyError(f"pointcloud_metrics: threshold must be > 0, got {threshold}")
    d_pred, _ = cKDTree(g).query(p, k=1)
    d_gt, _ = cKDTree(p).query(g, k=1)
    acc = float(np.mean(d_pred))
    comp = float(np.mean(d_gt))
    prec = float(np.mean(d_pred < threshold))
    rec = float(np.mean(d_gt < threshold))
    f1 = 0.0 if prec + rec == 0 else 2.0 * prec * rec / (prec + rec)
    return {
        "accuracy": acc,
        "completeness": comp,
        "chamfer": 0.5 * (acc + comp),
        "precision": prec,
        "recall": rec,
        "f1": f1,
    }


# --------------------------------------------------------------------------- transparent objects


def disk_footprint(radius: int = 3) -> np.ndarray:
    """Structuring element of ``ring_mask``: ``cv2.getStructuringElement(MORPH_ELLIPSE,
    (2r + 1, 2r + 1))``, (2r + 1, 2r + 1) bool. For r = 3 its rows have half-widths
    0, 2, 3, 3, 3, 2, 0 (OpenCV's ellipse raster, not exactly {x^2 + y^2 <= 9})."""
    if isinstance(radius, bool) or not isinstance(radius, (int, np.integer)) or radius < 0:
        raise UncertaintyError(f"disk_footprint: radius must be an integer >= 0, got {radius!r}")
    size = 2 * int(radius) + 1
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)).astype(bool)


def ring_mask(mask, radius: int = 3) -> np.ndarray:
    """Boundary ring of an object mask, dilate(mask, r) AND NOT erode(mask, r)
    (TRUST3R.md section 8, transparent-object reliability), with the ``disk_footprint``
    structuring element (OpenCV 7x7 ellipse for r = 3).

    Image borders follow OpenCV's defaults: outside pixels neither dilate nor erode, so a
    mask touching the border gets no ring along it.

    Args:
        mask: (H, W) bool object mask.
        radius: int >= 0, pixels.

    Returns:
        (H, W) bool ring (positives for ``auroc`` / ``fpr_at_tpr``).
    """
    m = np.asarray(mask)
    if m.ndim != 2 or m.dtype != np.bool_:
        raise UncertaintyError(f"ring_mask: expected (H, W) bool mask, got {m.shape} {m.dtype}")
    kernel = disk_footprint(radius).astype(np.uint8)
    m8 = m.astype(np.uint8)
    dil = cv2.dilate(m8, kernel) > 0
    ero = cv2.erode(m8, kernel) > 0
    return dil & ~ero


def _scores_labels(scores, positives, name: str) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(scores, dtype=np.float64)
    y = np.asarray(positives)
    if s.shape != y.shape:
        raise UncertaintyError(f"{name}: scores {s.shape} and positives {y.shape} differ")
    if y.dtype != np.bool_:
        raise UncertaintyError(f"{name}: positives must be bool, got {y.dtype}")
    s, y = s.ravel(), y.ravel()
    ok = np.isfinite(s)
    s, y = s[ok], y[ok]
    n_pos = int(y.sum())
    if n_pos == 0 or n_pos == y.size:
        raise UncertaintyError(
            f"{name}: need both classes among finite scores, got "
            f"{n_pos} positives and {y.size - n_pos} negatives"
        )
    return s, y


def auroc(scores, positives) -> float:
    """Area under the ROC curve of ``scores`` separating ``positives`` (higher score =
    predicted positive), via the Mann-Whitney U statistic: P(s_pos > s_neg) + P(s_pos =
    s_neg) / 2, computed from average ranks (``scipy.stats.rankdata``) in O(N log N).

    Args:
        scores: any shape, float, e.g. per-pixel uncertainty; non-finite ones are ignored.
        positives: bool, same shape, e.g. ``ring_mask``.

    Returns:
        float in [0, 1].
    """
    s, y = _scores_labels(scores, positives, "auroc")
    n_pos = int(y.sum())
    n_neg = y.size - n_pos
    ranks = rankdata(s)
    u_stat = ranks[y].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u_stat / (n_pos * n_neg))


def fpr_at_tpr(scores, positives, tpr: float = 0.95) -> float:
    """False-positive rate at the first operating point reaching a true-positive rate.

    A pixel is predicted positive iff score >= tau. Over the thresholds tau in the set of
    finite scores, take the largest one with TPR(tau) = TP/P >= ``tpr`` and return its
    FPR = FP/N (the smallest FPR among thresholds that reach the TPR).

    Args:
        scores: any shape, float; non-finite ones are ignored.
        positives: bool, same shape.
        tpr: target true-positive rate in (0, 1].

    Returns:
        float in [0, 1].
    """
    if not (0.0 < tpr <= 1.0):
        raise UncertaintyError(f"fpr_at_tpr: tpr must be in (0, 1], got {tpr}")
    s, y = _scores_labels(scores, positives, "fpr_at_tpr")
    n_pos = int(y.sum())
    n_neg = y.size - n_pos
    order = np.argsort(-s, kind="stable")
    s_desc, y_desc = s[order], y[order]
    tp = np.cumsum(y_desc)
    fp = np.cumsum(~y_desc)
    # operating points only at the last element of each run of equal scores
    last = np.r_[s_desc[1:] != s_desc[:-1], True]
    tp, fp = tp[last], fp[last]
    reach = np.flatnonzero(tp / n_pos >= tpr)
    return float(fp[reach[0]] / n_neg)


# --------------------------------------------------------------------------- reports


def per_image_report(err, unc, n_grid: int = DEFAULT_N_GRID) -> dict[str, float]:
    """All per-image scalar metrics of one image (TRUST3R.md section 8).

    Every metric uses the same pixels, those where both ``err`` and ``unc`` are finite.

    Args:
        err: per-pixel error after Sim(3) alignment (e.g. ``alignment_errors``), metres.
        unc: same shape, scalar uncertainty.
        n_grid: grid intervals of AURC / AUSE.

    Returns:
        dict with keys ``REPORT_KEYS``: aurc, ause (metres), spearman, mae, rmse (metres).
    """
    e, u = _valid_pairs(err, unc, "per_image_report")
    return {
        "aurc": aurc(e, u, n_grid),
        "ause": ause(e, u, n_grid),
        "spearman": spearman(e, u),
        "mae": mae(e),
        "rmse": rmse(e),
    }


def average_reports(
    reports: Sequence[Mapping[str, float]], skip_nan: bool = False
) -> dict[str, float]:
    """Dataset average of per-image reports: for each key the mean over images
    (per image, then averaged; TRUST3R.md section 8), not a pooled per-pixel metric.

    Args:
        reports: non-empty sequence of dicts with identical keys.
        skip_nan: if True, a NaN value (e.g. Spearman of a constant uncertainty) is left out
            of that key's mean; otherwise it propagates.

    Returns:
        dict, same keys, float values (NaN if every value of a key is NaN and skip_nan).
    """
    if len(reports) == 0:
        raise UncertaintyError("average_reports: no reports")
    keys = list(reports[0].keys())
    for i, r in enumerate(reports):
        if set(r.keys()) != set(keys):
            raise UncertaintyError(
                f"average_reports: report {i} has keys {sorted(r)}, expected {sorted(keys)}"
            )
    out = {}
    for key in keys:
        v = np.array([float(r[key]) for r in reports])
        if skip_nan:
            v = v[~np.isnan(v)]
            out[key] = float(np.mean(v)) if v.size else float("nan")
        else:
            out[key] = float(np.mean(v))
    return out
