"""Paired comparison of weighting schemes over runs (numpy only).

A *run* is one (sequence, seed) pair: every scheme of a run tracks the same frames with
the same predictions, so schemes are compared run by run, as the ratio of a metric
(ATE RMSE, RPE RMSE; lower is better) to a reference scheme's on that run. A single run
proves little (orderings flip with tiny numerical differences); the mean of the per-run
ratios with a bootstrap interval over runs says how stable a difference is.

Run ids are any hashable; a 2-tuple ``(sequence, seed)`` *carries its sequence*, and then
the default interval is the two-stage cluster bootstrap (resample sequences, then seeds
within each drawn sequence), because seeds on one sequence share its frames and are not
independent (Davison & Hinkley, *Bootstrap Methods and their Application*, 1997, sec. 3.8;
resampling both stages is slightly conservative when seeds vary little).

Example::

    values = {"conf": {("desk", 0): 0.030, ("desk", 1): 0.032, ("room", 0): 0.080},
              "niw_epi": {("desk", 0): 0.027, ("desk", 1): 0.029, ("room", 0): 0.076}}
    ratios = paired_ratios(values, reference="conf")
    ratio_summary(ratios["niw_epi"]).mean   # ~0.92
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import asdict, dataclass
from enum import Enum

import numpy as np

from slam.errors import SlamError


class BootstrapMethod(Enum):
    """How ``ratio_summary`` resamples runs.

    AUTO: CLUSTER when every run id carries a sequence, else PLAIN.
    PLAIN: runs with replacement (Efron's nonparametric bootstrap).
    CLUSTER: sequences with replacement, then seeds with replacement within each.
    """

    AUTO = "auto"
    PLAIN = "plain"
    CLUSTER = "cluster"


@dataclass(frozen=True)
class PairedRatios:
    """Per-run ratios of one scheme's metric to the reference's.

    Attributes:
        run_ids: (n,) ids of the runs both schemes have with a finite, positive value,
            in the order of the scheme's mapping.
        values: (n,) float64 ratios scheme / reference (dimensionless), read-only.

    Behaves as the array ``values`` for numpy (``np.asarray(r)``, ``len(r)``).
    """

    run_ids: tuple
    values: np.ndarray

    def __len__(self) -> int:
        return int(self.values.shape[0])

    def __array__(self, dtype=None, copy=None):
        return np.asarray(self.values, dtype=dtype)

    def as_dict(self) -> dict:
        """run id -> ratio (Python floats)."""
        return {rid: float(v) for rid, v in zip(self.run_ids, self.values)}


@dataclass(frozen=True)
class RatioSummary:
    """Summary of per-run ratios.

    Attributes:
        mean: arithmetic mean ratio (the statistic the interval is for).
        geometric_mean: exp(mean(log ratio)), symmetric in which scheme is the reference.
        min, max: extreme per-run ratios.
        n: number of runs.
        ci_low, ci_high: bootstrap percentile interval of the mean ratio; NaN when
            ``degenerate``.
        confidence: the interval's nominal coverage, e.g. 0.95.
        method: "plain" or "cluster" (the resampling used), or "none" when degenerate.
        n_boot: bootstrap resamples drawn (0 when degenerate).
        n_clusters: distinct sequences (cluster method), else n.
        degenerate: True when no interval can be formed (n < 2); the point statistics
            are still set when n == 1.
    """

    mean: float
    geometric_mean: float
    min: float
    max: float
    n: int
    ci_low: float
    ci_high: float
    confidence: float
    method: str
    n_boot: int
    n_clusters: int
    degenerate: bool

    def to_dict(self) -> dict:
        """JSON-safe fields (non-finite floats become None)."""
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in asdict(self).items()}


@dataclass(frozen=True)
class MeanStd:
    """Mean and sample standard deviation (ddof = 1, NaN for n < 2) of n values."""

    mean: float
    std: float
    n: int

    def to_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in asdict(self).items()}


def _finite_positive(value) -> bool:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return False
    return math.isfinite(v) and v > 0.0


def paired_ratios(values: Mapping[str, Mapping[Hashable, float | None]],
                  reference: str) -> dict[str, PairedRatios]:
    """Per-run ratio of each scheme's value to the reference scheme's on the same run.

    Args:
        values: scheme -> run id -> metric value (e.g. ATE RMSE, metres); None, NaN, inf
            and values <= 0 count as missing.
        reference: the scheme in ``values`` to divide by.

    Returns:
        scheme -> ``PairedRatios`` over the runs where both the scheme and the reference
        have a finite, positive value (the reference itself maps to ratios of 1).

    Raises:
        SlamError: ``reference`` is not a key of ``values``.
    """
    if reference not in values:
        raise SlamError(f"reference scheme {reference!r} has no values; schemes: "
                        f"{', '.join(map(str, values)) or '(none)'}")
    ref = {rid: float(v) for rid, v in values[reference].items() if _finite_positive(v)}
    out = {}
    for scheme, runs in values.items():
        ids = tuple(rid for rid, v in runs.items() if rid in ref and _finite_positive(v))
        ratios = np.array([float(runs[rid]) / ref[rid] for rid in ids], dtype=np.float64)
        ratios.setflags(write=False)
        out[scheme] = PairedRatios(run_ids=ids, values=ratios)
    return out


def mean_std(values: Mapping[str, Mapping[Hashable, float | None]]) -> dict[str, MeanStd]:
    """Per scheme, mean and sample std (ddof = 1) of its finite values over runs.

    Args:
        values: scheme -> run id -> value; None and non-finite values are left out.

    Returns:
        scheme -> ``MeanStd``; with no value mean and std are NaN, with one std is NaN.
    """
    out = {}
    for scheme, runs in values.items():
        x = np.array([float(v) for v in runs.values()
                      if v is not None and math.isfinite(float(v))], dtype=np.float64)
        mean = float(x.mean()) if x.size else math.nan
        std = float(x.std(ddof=1)) if x.size > 1 else math.nan
        out[scheme] = MeanStd(mean=mean, std=std, n=int(x.size))
    return out


def _resolve_method(method: BootstrapMethod | str) -> BootstrapMethod:
    if isinstance(method, BootstrapMethod):
        return method
    try:
        return BootstrapMethod(method)
    except ValueError:
        valid = ", ".join(m.value for m in BootstrapMethod)
        raise SlamError(f"unknown bootstrap method {method!r}; valid: {valid}") from None


def _clusters(run_ids: Sequence | None) -> list[int] | None:
    """Cluster (sequence) index per run when every id is a (sequence, seed) pair."""
    if not run_ids or not all(isinstance(r, tuple) and len(r) == 2 for r in run_ids):
        return None
    names: dict = {}
    return [names.setdefault(r[0], len(names)) for r in run_ids]


def _shifted_means(x: np.ndarray, idx: np.ndarray, counts: np.ndarray | None = None):
    # Means as x0 + mean(x - x0): exact for a constant sample (zero-width interval) and
    # less cancellation for ratios near 1; clipped to [min, max], where a mean lies but
    # rounding of x0 + d can step out by an ulp.
    x0 = x[0]
    d = np.where(idx >= 0, x[np.maximum(idx, 0)] - x0, 0.0)
    n = d.shape[-1] if counts is None else counts
    return np.clip(x0 + d.sum(axis=-1) / n, x.min(), x.max())


def bootstrap_means(x: np.ndarray, *, n_boot: int, rng: np.random.Generator,
                    clusters: Sequence[int] | None = None) -> np.ndarray:
    """(n_boot,) means of bootstrap resamples of ``x`` (n,) float64.

    ``clusters``: (n,) cluster label of each value (any labels), or None.
    Plain (``clusters`` None): n runs drawn with replacement. Cluster: as many clusters
    as there are, drawn with replacement, then within each drawn cluster as many of its
    runs as it has, drawn with replacement; the statistic is the mean over all drawn runs.
    """
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[0]
    if clusters is None:
        return _shifted_means(x, rng.integers(0, n, size=(n_boot, n)))
    labels = np.unique(np.asarray(clusters), return_inverse=True)[1].reshape(-1)
    members = [np.flatnonzero(labels == c) for c in range(int(labels.max()) + 1)]
    sizes = np.array([m.size for m in members])
    table = np.full((len(members), sizes.max()), -1)  # cluster -> its run indices, padded
    for c, m in enumerate(members):
        table[c, : m.size] = m
    drawn = rng.integers(0, len(members), size=(n_boot, len(members)))
    m = sizes[drawn]  # (n_boot, S): runs to draw in each drawn cluster
    slot = np.arange(sizes.max())
    local = (rng.random((n_boot, len(members), sizes.max())) * m[..., None]).astype(np.int64)
    idx = np.where(slot < m[..., None], table[drawn[..., None], local], -1)
    return _shifted_means(x, idx.reshape(n_boot, -1), counts=m.sum(axis=1))


def ratio_summary(ratios: PairedRatios | Sequence[float] | np.ndarray, *, n_boot: int = 10000,
                  confidence: float = 0.95, seed: int = 0,
                  method: BootstrapMethod | str = BootstrapMethod.AUTO) -> RatioSummary:
    """Mean, geometric mean, range and a bootstrap percentile interval of per-run ratios.

    The interval is the (1 - confidence) / 2 and (1 + confidence) / 2 quantiles (linear
    interpolation, as ``scipy.stats.bootstrap(method="percentile")``) of the mean over
    ``n_boot`` resamples (Efron & Tibshirani, *An Introduction to the Bootstrap*, 1993,
    ch. 13).

    Args:
        ratios: (n,) positive ratios; a ``PairedRatios`` also gives the run ids.
        n_boot: number of resamples.
        confidence: nominal coverage in (0, 1).
        seed: seed of the resampling (``numpy.random.default_rng``); same seed, same interval.
        method: AUTO (cluster when run ids are (sequence, seed) pairs), PLAIN or CLUSTER.

    Returns:
        ``RatioSummary``; with n < 2 it is ``degenerate`` with a NaN interval (and with
        n == 0 NaN statistics), without warnings.

    Raises:
        SlamError: invalid ``n_boot``/``confidence``/``method``, non-finite or non-positive
            ratios, or CLUSTER without (sequence, seed) run ids.
    """
    if int(n_boot) < 1:
        raise SlamError(f"n_boot must be >= 1, got {n_boot}")
    if not 0.0 < float(confidence) < 1.0:
        raise SlamError(f"confidence must be in (0, 1), got {confidence}")
    method = _resolve_method(method)
    run_ids = ratios.run_ids if isinstance(ratios, PairedRatios) else None
    x = np.asarray(ratios, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(x) & (x > 0)):
        raise SlamError(f"ratios must be finite and positive, got {x.tolist()}")
    n = int(x.size)
    if n == 0:
        nan = math.nan
        return RatioSummary(nan, nan, nan, nan, 0, nan, nan, float(confidence), "none", 0,
                            0, True)
    clusters = _clusters(run_ids)
    if method is BootstrapMethod.CLUSTER and clusters is None:
        raise SlamError("cluster bootstrap needs run ids that are (sequence, seed) pairs")
    use = clusters if method is not BootstrapMethod.PLAIN else None
    n_clusters = len(set(use)) if use is not None else n
    mean = float(_shifted_means(x, np.arange(n)[None])[0])
    point = dict(mean=mean, geometric_mean=float(x[0] * np.exp(np.mean(np.log(x / x[0])))),
                 min=float(x.min()), max=float(x.max()), n=n, confidence=float(confidence))
    if n < 2:
        return RatioSummary(**point, ci_low=math.nan, ci_high=math.nan, method="none",
                            n_boot=0, n_clusters=n_clusters, degenerate=True)
    rng = np.random.default_rng(seed)
    means = bootstrap_means(x, n_boot=int(n_boot), rng=rng, clusters=use)
    alpha = 1.0 - float(confidence)
    lo, hi = np.quantile(means, [alpha / 2, 1 - alpha / 2])
    return RatioSummary(**point, ci_low=float(lo), ci_high=float(hi),
                        method="cluster" if use is not None else "plain", n_boot=int(n_boot),
                        n_clusters=n_clusters, degenerate=False)
