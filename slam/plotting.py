"""Figures of evaluation results. Functions take data and draw it; they compute no metric.

Every function takes ``out``: either a path (a figure is made, drawn and written
atomically, format from the suffix, PNG when there is none) or the Axes to draw on (the
caller owns the figure). Figures are built with ``matplotlib.figure.Figure`` and its Agg
canvas, never pyplot, so nothing depends on a display or on global pyplot state.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from slam.evaluation import COLUMNS
from slam.results_io import atomic_output

logger = logging.getLogger(__name__)

Target = str | os.PathLike | Axes | Sequence[Axes]

GT_STYLE = dict(color="0.2", linestyle="--", linewidth=1.2, label="ground truth")
DPI = 120
_AXIS = {"x": 0, "y": 1, "z": 2}


@contextmanager
def _axes_for(
    out: Target, n: int, *, panel_size: tuple[float, float] = (5.0, 4.0)
) -> Iterator[list[Axes]]:
    """Yield ``n`` Axes: the caller's, or those of a new figure saved to ``out`` on exit."""
    if not _is_path(out):
        axes = [out] if isinstance(out, Axes) else list(out)
        if len(axes) != n or not all(isinstance(a, Axes) for a in axes):
            raise ValueError(f"expected {n} Axes to draw on, got {len(axes)}")
        yield axes
        return
    path = Path(out)
    fig = Figure(figsize=(panel_size[0] * n, panel_size[1]), layout="constrained")
    yield list(fig.subplots(1, n, squeeze=False)[0])
    fmt = path.suffix.lstrip(".").lower() or "png"
    with atomic_output(path, "wb") as f:
        fig.savefig(f, format=fmt, dpi=DPI)
    logger.info("wrote figure %s", path)


def _is_path(out: Target) -> bool:
    return isinstance(out, str | os.PathLike)


def _result(out: Target, axes: list[Axes]) -> Path | list[Axes]:
    return Path(out) if _is_path(out) else axes


def _title(out: Target, axes: list[Axes], title: str) -> None:
    # A figure of our own with several panels gets one title; given Axes get it on the first.
    if _is_path(out) and len(axes) > 1:
        axes[0].get_figure().suptitle(title)
    else:
        axes[0].set_title(title)


def _xyz(name: str, xyz: np.ndarray) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.shape[0] == 0:
        raise ValueError(f"{name}: expected positions (N, 3) with N >= 1, got {xyz.shape}")
    return xyz


def _series(name: str, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 1 or x.shape != y.shape:
        raise ValueError(f"{name}: expected x and y of equal shape (N,), got {x.shape}, {y.shape}")
    return x, y


def plot_trajectories(
    out: Target,
    gt_xyz: np.ndarray,
    estimates: Mapping[str, np.ndarray],
    *,
    title: str = "",
    planes: Sequence[str] = ("xy", "xz"),
) -> Path | list[Axes]:
    """Aligned estimates over the ground truth, one panel per plane (top and side view).

    Args:
        out: output path, or one Axes per plane.
        gt_xyz: (N, 3) float64 ground-truth positions, metres, world frame.
        estimates: name -> (M, 3) float64 positions already aligned to the gt world frame
            (e.g. ``TrajectoryMetrics.est_xyz_aligned``), metres.
        title: figure title (on the first panel when drawing on given Axes).
        planes: axis pairs to show; the TUM motion-capture frame has z up, so "xy" is the
            top view and "xz" a side view.

    Returns:
        The written path, or the Axes drawn on.
    """
    gt_xyz = _xyz("ground truth", gt_xyz)
    est = {name: _xyz(name, xyz) for name, xyz in estimates.items()}
    for plane in planes:
        if len(plane) != 2 or not set(plane) <= set(_AXIS):
            raise ValueError(f"plane {plane!r}: expected two of 'x', 'y', 'z' such as 'xy'")
    with _axes_for(out, len(planes)) as axes:
        for ax, plane in zip(axes, planes):
            h, v = _AXIS[plane[0]], _AXIS[plane[1]]
            ax.plot(gt_xyz[:, h], gt_xyz[:, v], **GT_STYLE)
            for name, xyz in est.items():
                ax.plot(xyz[:, h], xyz[:, v], linewidth=1.2, label=name)
            ax.set_xlabel(f"{plane[0]} [m]")
            ax.set_ylabel(f"{plane[1]} [m]")
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(True, alpha=0.3)
        axes[0].legend(loc="best", fontsize="small")
        if title:
            _title(out, axes, title)
    return _result(out, axes)


def plot_error_over_time(
    out: Target,
    times: Mapping[str, np.ndarray],
    errors: Mapping[str, np.ndarray],
    *,
    ylabel: str = "ATE [m]",
    title: str = "",
) -> Path | list[Axes]:
    """Per-pose error against time, one line per name, time from the earliest stamp.

    Args:
        out: output path or one Axes.
        times: name -> (N,) float64 timestamps, seconds (e.g. ``t_matched``).
        errors: name -> (N,) float64 errors in the unit of ``ylabel`` (e.g. ``ate_errors``).
    """
    if set(times) != set(errors):
        raise ValueError(
            f"times and errors name different series: {sorted(times)} vs {sorted(errors)}"
        )
    series = {name: _series(name, times[name], errors[name]) for name in times}
    t0 = min((x.min() for x, _ in series.values() if x.size), default=0.0)
    with _axes_for(out, 1, panel_size=(8.0, 3.5)) as (ax,):
        for name, (x, y) in series.items():
            ax.plot(x - t0, y, linewidth=1.0, label=name)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(ylabel)
        ax.set_ylim(bottom=0.0)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="small")
        if title:
            _title(out, [ax], title)
    return _result(out, [ax])


def plot_scheme_bars(
    out: Target,
    results: Mapping[str, Mapping[str, object]],
    metrics: Sequence[str] = ("ate_rmse", "rpe_trans_rmse"),
    *,
    title: str = "",
) -> Path | list[Axes]:
    """One bar per scheme for each metric, one panel per metric (units differ).

    Args:
        out: output path, or one Axes per metric.
        results: scheme name -> metrics dict (e.g. ``TrajectoryMetrics.to_dict()``);
            a missing or None value leaves its bar out.
        metrics: keys of the dicts; known keys get their label and unit from
            ``slam.evaluation.COLUMNS``.
    """
    names = list(results)
    with _axes_for(out, len(metrics), panel_size=(max(3.0, 0.8 * len(names) + 1.5), 3.5)) as axes:
        for ax, key in zip(axes, metrics):
            heights = []
            for name in names:
                value = results[name].get(key)
                heights.append(np.nan if value is None else float(value))
            x = np.arange(len(names))
            ax.bar(x, heights, color=[f"C{k % 10}" for k in range(len(names))])
            ax.set_xticks(x, names, rotation=30, ha="right")
            ax.set_ylabel(COLUMNS[key].header if key in COLUMNS else key)
            ax.grid(True, axis="y", alpha=0.3)
        if title:
            _title(out, axes, title)
    return _result(out, axes)


def plot_curves(
    out: Target,
    curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
    *,
    xlabel: str,
    ylabel: str,
    title: str = "",
) -> Path | list[Axes]:
    """Generic named (x, y) curves, e.g. risk-coverage or sparsification curves.

    Args:
        out: output path or one Axes.
        curves: name -> ((N,) x, (N,) y) float64 arrays, drawn as given.
        xlabel, ylabel: axis labels with units.
    """
    series = {name: _series(name, *xy) for name, xy in curves.items()}
    with _axes_for(out, 1) as (ax,):
        for name, (x, y) in series.items():
            ax.plot(x, y, linewidth=1.5, label=name)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        if series:
            ax.legend(loc="best", fontsize="small")
        if title:
            _title(out, [ax], title)
    return _result(out, [ax])


def plot_ratio_intervals(
    out: Target,
    ratios: Mapping[str, Mapping[str, tuple[float, float, float]]],
    *,
    reference: str = "",
    title: str = "",
) -> Path | list[Axes]:
    """Per-scheme mean ratio to a reference with its interval, one panel per metric.

    Args:
        out: output path, or one Axes per metric.
        ratios: metric key -> scheme -> (mean, low, high) ratios (dimensionless, e.g.
            ``slam.statistics.RatioSummary``'s mean, ci_low, ci_high). A NaN or None
            low/high draws the point without a bar; a NaN mean leaves the scheme out.
            Known metric keys get their label from ``slam.evaluation.COLUMNS``.
        reference: name of the reference scheme, drawn as the line at ratio 1.
        title: figure title.
    """
    metrics = list(ratios)
    names = list(dict.fromkeys(name for per in ratios.values() for name in per))
    width = max(3.0, 0.7 * len(names) + 1.5)
    with _axes_for(out, max(1, len(metrics)), panel_size=(width, 3.5)) as axes:
        for ax, key in zip(axes, metrics):
            ax.axhline(1.0, color="0.3", linestyle="--", linewidth=1.0,
                       label=f"reference {reference}" if reference else "reference")
            for k, name in enumerate(names):
                if name not in ratios[key]:
                    continue
                mean, low, high = (np.nan if v is None else float(v) for v in ratios[key][name])
                if not np.isfinite(mean):
                    continue
                yerr = None
                if np.isfinite(low) and np.isfinite(high):
                    yerr = [[mean - low], [high - mean]]
                ax.errorbar([k], [mean], yerr=yerr, fmt="o", capsize=4,
                            color=f"C{k % 10}", label=name)
            ax.set_xticks(np.arange(len(names)), names, rotation=30, ha="right")
            ax.set_xlim(-0.5, len(names) - 0.5)
            # A ratio has no unit: "ATE RMSE (m)" -> "ATE RMSE ratio".
            header = COLUMNS[key].header.split(" (")[0] if key in COLUMNS else key
            ax.set_ylabel(f"{header} ratio")
            ax.grid(True, axis="y", alpha=0.3)
        if title:
            _title(out, axes, title)
    return _result(out, axes)


def plot_nees_over_time(
    out: Target,
    series: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]],
    *,
    dof: int = 6,
    title: str = "",
) -> Path | list[Axes]:
    """NEES / dof of relative pose errors against time, one panel per interval.

    Args:
        out: output path or one Axes per interval.
        series: name (e.g. scheme) -> interval ("frame", "1s") -> ((n,) end times in
            seconds, (n,) NEES, not divided by ``dof``).
        dof: degrees of freedom; the dashed line is the 95 % chi-square bound / dof and
            the dotted one 1 (calibrated mean).
    """
    from scipy.stats import chi2

    intervals = sorted({i for per in series.values() for i in per})
    if not intervals:
        raise ValueError("plot_nees_over_time: no series")
    t0 = min((float(np.min(t)) for per in series.values() for t, _ in per.values()
              if len(t)), default=0.0)
    bound = float(chi2.ppf(0.95, dof)) / dof
    with _axes_for(out, len(intervals), panel_size=(6.0, 3.5)) as axes:
        for ax, interval in zip(axes, intervals):
            for name, per in series.items():
                if interval in per:
                    t, v = _series(name, *per[interval])
                    ax.plot(t - t0, np.maximum(v / dof, 1e-6), linewidth=0.8, label=name)
            ax.axhline(bound, color="k", linestyle="--", linewidth=0.8,
                       label="95 % chi-square bound")
            ax.axhline(1.0, color="k", linestyle=":", linewidth=0.8)
            ax.set_yscale("log")
            ax.set_xlabel("time [s]")
            ax.set_ylabel("NEES / dof")
            ax.set_title(f"interval: {interval}", fontsize="medium")
            ax.grid(True, alpha=0.3)
        axes[0].legend(loc="best", fontsize="small")
        if title:
            _title(out, axes, title)
    return _result(out, axes)
