"""Tests of slam.plotting: real PNG files that show the data, and drawing onto given Axes."""

from __future__ import annotations

import os

import matplotlib.image as mpimg
import numpy as np
import pytest
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure

from slam.plotting import plot_curves, plot_error_over_time, plot_scheme_bars, plot_trajectories

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def helix(n: int = 200, phase: float = 0.0) -> np.ndarray:
    s = np.linspace(0, 4 * np.pi, n)
    return np.stack([np.cos(s + phase), np.sin(s + phase), 0.1 * s], axis=1)


def read_png(path) -> np.ndarray:
    """(H, W, 3) float RGB in [0, 1] of a PNG, checking its signature first."""
    with open(path, "rb") as f:
        assert f.read(8) == PNG_MAGIC
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    return img[..., :3]


def fraction_of_colour(img: np.ndarray, colour: str, tol: float = 0.2) -> float:
    # Antialiased thin lines rarely hit the exact colour; a per-channel band catches them.
    return float(np.mean(np.all(np.abs(img - np.array(to_rgb(colour))) < tol, axis=-1)))


def only_file(directory) -> list[str]:
    return sorted(os.listdir(directory))


# ------------------------------------------------------------------ files


def test_trajectory_png_shows_both_series(tmp_path):
    path = tmp_path / "traj.png"
    out = plot_trajectories(path, helix(), {"niw_full": helix(phase=0.2)}, title="fr1_desk")
    assert out == path
    img = read_png(path)
    assert fraction_of_colour(img, "white") < 0.995  # not blank
    assert fraction_of_colour(img, "C0") > 1e-3  # the estimate's line is there
    assert only_file(tmp_path) == ["traj.png"]  # no temporary file left


def test_error_and_curve_and_bar_pngs(tmp_path):
    t = 1305031453.0 + np.arange(100) / 30
    plot_error_over_time(tmp_path / "err.png", {"a": t, "b": t}, {"a": t * 0 + 0.1, "b": t - t[0]})
    plot_curves(
        tmp_path / "risk.png",
        {"niw": (np.linspace(0, 1, 20), np.linspace(1, 0, 20) ** 2)},
        xlabel="coverage",
        ylabel="AUSE",
    )
    results = {"uniform": {"ate_rmse": 0.05, "rpe_trans_rmse": 0.02}, "niw": {"ate_rmse": 0.03}}
    plot_scheme_bars(tmp_path / "bars.png", results)
    for name in ("err.png", "risk.png", "bars.png"):
        img = read_png(tmp_path / name)
        assert fraction_of_colour(img, "C0") > 1e-3, name
    assert only_file(tmp_path) == ["bars.png", "err.png", "risk.png"]


def test_existing_figure_is_replaced_and_failed_drawing_keeps_it(tmp_path):
    path = tmp_path / "traj.png"
    plot_trajectories(path, helix(), {"a": helix(phase=0.5)})
    first = path.read_bytes()
    plot_trajectories(path, helix(), {"a": helix(phase=1.5), "b": helix(phase=2.0)})
    second = path.read_bytes()
    assert second != first and second.startswith(PNG_MAGIC)
    with pytest.raises(ValueError, match=r"bad: expected positions \(N, 3\).*\(200, 2\)"):
        plot_trajectories(path, helix(), {"bad": helix()[:, :2]})
    assert path.read_bytes() == second
    assert only_file(tmp_path) == ["traj.png"]


def test_suffix_chooses_the_format(tmp_path):
    plot_curves(tmp_path / "c.pdf", {"a": ([0, 1], [0, 1])}, xlabel="x", ylabel="y")
    assert (tmp_path / "c.pdf").read_bytes().startswith(b"%PDF")


# ------------------------------------------------------------------ Axes


def test_trajectories_draw_the_given_positions_on_the_given_axes():
    fig = Figure()
    top, side = fig.subplots(1, 2)
    gt, est = helix(), helix(phase=0.3)
    out = plot_trajectories([top, side], gt, {"conf": est}, title="t")
    assert out == [top, side]
    assert [line.get_label() for line in top.lines] == ["ground truth", "conf"]
    np.testing.assert_array_equal(top.lines[0].get_xydata(), gt[:, [0, 1]])
    np.testing.assert_array_equal(top.lines[1].get_xydata(), est[:, [0, 1]])
    np.testing.assert_array_equal(side.lines[1].get_xydata(), est[:, [0, 2]])
    assert (top.get_xlabel(), top.get_ylabel(), side.get_ylabel()) == ("x [m]", "y [m]", "z [m]")
    with pytest.raises(ValueError, match="expected 2 Axes"):
        plot_trajectories(top, gt, {"conf": est})


def test_error_over_time_starts_at_the_earliest_stamp():
    ax = Figure().subplots()
    t_a = 100.0 + np.arange(5)
    t_b = 98.0 + np.arange(3)
    plot_error_over_time(ax, {"a": t_a, "b": t_b}, {"a": np.ones(5), "b": np.zeros(3)})
    np.testing.assert_array_equal(ax.lines[0].get_xdata(), t_a - 98.0)
    np.testing.assert_array_equal(ax.lines[1].get_xdata(), t_b - 98.0)
    with pytest.raises(ValueError, match="different series"):
        plot_error_over_time(ax, {"a": t_a}, {"b": t_a})


def test_scheme_bars_heights_and_units():
    fig = Figure()
    axes = fig.subplots(1, 2)
    results = {"uniform": {"ate_rmse": 0.05, "rpe_rot_rmse": 1.2}, "niw": {"ate_rmse": 0.03}}
    plot_scheme_bars(list(axes), results, metrics=("ate_rmse", "rpe_rot_rmse"))
    assert [p.get_height() for p in axes[0].patches] == [0.05, 0.03]
    heights = [p.get_height() for p in axes[1].patches]
    assert heights[0] == 1.2 and np.isnan(heights[1])  # missing value: no bar
    assert [t.get_text() for t in axes[0].get_xticklabels()] == ["uniform", "niw"]
    assert axes[0].get_ylabel() == "ATE RMSE (m)"
    assert axes[1].get_ylabel() == "RPE rot RMSE per frame (deg)"


def test_curves_are_drawn_as_given():
    ax = Figure().subplots()
    x, y = np.linspace(0, 1, 11), np.linspace(0, 1, 11) ** 2
    plot_curves(ax, {"oracle": (x, y), "niw": (x, y[::-1])}, xlabel="coverage", ylabel="RMSE [m]")
    np.testing.assert_array_equal(ax.lines[1].get_ydata(), y[::-1])
    assert [line.get_label() for line in ax.lines] == ["oracle", "niw"]
    assert ax.get_ylabel() == "RMSE [m]"
    with pytest.raises(ValueError, match=r"oracle: expected x and y of equal shape"):
        plot_curves(ax, {"oracle": (x, y[:-1])}, xlabel="c", ylabel="r")


def test_ratio_intervals_draw_means_and_bars_per_metric(tmp_path):
    from slam.plotting import plot_ratio_intervals

    ratios = {
        "ate_rmse": {"conf": (1.0, 1.0, 1.0), "niw_epi": (0.8, 0.7, 0.95),
                     "uniform": (1.3, None, None)},
        "rpe_trans_rmse": {"niw_epi": (0.9, 0.85, 1.1), "uniform": (float("nan"), 1.0, 2.0)},
    }
    fig = Figure()
    axes = list(fig.subplots(1, 2))
    plot_ratio_intervals(axes, ratios, reference="conf")
    ate, rpe = axes
    means = {c.get_label(): c.lines[0].get_xydata().tolist() for c in ate.containers}
    assert means == {"conf": [[0.0, 1.0]], "niw_epi": [[1.0, 0.8]], "uniform": [[2.0, 1.3]]}
    bars = {c.get_label(): c.lines[2] for c in ate.containers}
    np.testing.assert_allclose(bars["niw_epi"][0].get_segments()[0], [[1.0, 0.7], [1.0, 0.95]])
    assert bars["uniform"] == ()  # no interval: the point alone
    assert [t.get_text() for t in rpe.get_xticklabels()] == ["conf", "niw_epi", "uniform"]
    assert [c.get_label() for c in rpe.containers] == ["niw_epi"]  # NaN mean left out
    assert list(ate.lines[0].get_ydata()) == [1.0, 1.0]  # the reference line
    assert ate.get_ylabel() == "ATE RMSE ratio"
    path = plot_ratio_intervals(tmp_path / "ratios.png", ratios, reference="conf", title="t")
    assert fraction_of_colour(read_png(path), "C1") > 1e-4
