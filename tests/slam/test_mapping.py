"""Tests of slam.mapping: Gaussian voxel fusion, extraction, PLY/PNG output, map metrics."""

from __future__ import annotations

import logging
import math

import numpy as np
import open3d as o3d
import pytest

from slam.errors import ConfigError, SlamError
from slam.mapping import (
    MapConfig,
    MapPoints,
    UncertaintyMap,
    isotropic_variance,
    map_metrics,
    map_risk_coverage,
    render_png,
    write_ply,
)

VOXEL = 0.02


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _plane(spacing: float = 0.01, size: float = 1.0) -> np.ndarray:
    """Grid on z = 0, (K, 3) metres."""
    g = np.arange(0.0, size + 1e-9, spacing)
    x, y = np.meshgrid(g, g, indexing="ij")
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])


# ---------------------------------------------------------------------- fusion
def test_same_point_twice_halves_the_variance():
    m = UncertaintyMap(MapConfig(voxel_size=VOXEL))
    p = np.array([[0.105, 0.213, 1.507]])
    v = 4e-6
    m.integrate(np.eye(4), p, np.array([v]))
    m.integrate(np.eye(4), p, np.array([v]))
    out = m.extract()
    assert m.num_voxels == 1 and len(out) == 1
    np.testing.assert_allclose(out.points[0], p[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.variance, [v / 2], rtol=1e-12)
    np.testing.assert_allclose(out.std, [math.sqrt(v / 2)], rtol=1e-12)
    assert out.count.tolist() == [2]
    assert out.spread[0] == pytest.approx(0.0, abs=1e-18)
    assert out.colors is None


def test_two_variances_give_the_precision_weighted_mean():
    m = UncertaintyMap(MapConfig(voxel_size=VOXEL))
    x1, x2 = np.array([0.101, 0.102, 0.103]), np.array([0.115, 0.110, 0.105])
    v1, v2 = 1e-6, 4e-6
    m.integrate(np.eye(4), np.stack([x1, x2]), np.array([v1, v2]))
    out = m.extract()
    # By hand: w = (1e6, 2.5e5); mean = (4 x1 + x2) / 5; var = 1 / 1.25e6 = 8e-7.
    mean = (4 * x1 + x2) / 5
    np.testing.assert_allclose(out.points[0], mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.variance, [8e-7], rtol=1e-12)
    # Per-axis weighted spread: (0.8 |x1 - mean|^2 + 0.2 |x2 - mean|^2) / 3.
    spread = (0.8 * np.sum((x1 - mean) ** 2) + 0.2 * np.sum((x2 - mean) ** 2)) / 3
    np.testing.assert_allclose(out.spread, [spread], rtol=1e-9)
    assert out.count.tolist() == [2]


def test_fusion_matches_a_groupby_reference_across_calls_and_rehashes():
    # Many voxels over several calls: the map must rehash past its initial capacity and
    # keep every sum; the reference groups the concatenated observations independently.
    rng = np.random.default_rng(3)
    m = UncertaintyMap(MapConfig(voxel_size=0.05))
    chunks = []
    for _ in range(4):
        p = rng.uniform(-1.0, 1.0, size=(6000, 3))
        v = rng.uniform(1e-6, 1e-4, size=6000)
        c = rng.integers(0, 256, size=(6000, 3)).astype(np.uint8)
        m.integrate(np.eye(4), p, v, colors=c)
        chunks.append((p, v, c))
    p = np.concatenate([c[0] for c in chunks])
    v = np.concatenate([c[1] for c in chunks])
    c = np.concatenate([c[2] for c in chunks]).astype(np.float64)
    keys, inv = np.unique(np.floor(p / 0.05).astype(np.int64), axis=0, return_inverse=True)
    inv = inv.ravel()
    w = 1 / v
    W = np.bincount(inv, weights=w)
    mean = np.stack([np.bincount(inv, weights=w * p[:, k]) for k in range(3)], axis=1) / W[:, None]
    resid = np.sum((p - mean[inv]) ** 2, axis=1)  # two-pass, unlike the map's one-pass sums
    spread = np.bincount(inv, weights=w * resid) / W / 3
    count = np.bincount(inv)
    spread[count == 1] = 0.0
    rgb = np.stack([np.bincount(inv, weights=c[:, k]) for k in range(3)], axis=1) / count[:, None]

    out = m.extract()
    assert m.num_voxels == keys.shape[0] > 4096
    np.testing.assert_array_equal(np.floor(out.points / 0.05).astype(np.int64), keys)
    np.testing.assert_allclose(out.points, mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.variance, 1 / W, rtol=1e-10)
    np.testing.assert_array_equal(out.count, count)
    np.testing.assert_allclose(out.spread, spread, rtol=1e-6, atol=1e-15)
    np.testing.assert_array_equal(out.colors, np.rint(rgb).astype(np.uint8))


def test_points_in_different_voxels_stay_separate():
    m = UncertaintyMap(MapConfig(voxel_size=VOXEL))
    p = np.array([[0.001, 0.001, 0.001], [0.019, 0.019, 0.019], [0.021, 0.001, 0.001],
                  [-0.001, 0.001, 0.001]])
    m.integrate(np.eye(4), p, np.full(4, 1e-6))
    out = m.extract()
    assert m.num_voxels == 3
    assert out.count.tolist() == [1, 2, 1]  # sorted by key: (-1,0,0), (0,0,0), (1,0,0)
    np.testing.assert_allclose(out.points[0], p[3], atol=1e-12)
    np.testing.assert_allclose(out.points[1], (p[0] + p[1]) / 2, atol=1e-12)
    np.testing.assert_allclose(out.points[2], p[2], atol=1e-12)


def test_the_pose_is_applied():
    T_w_c = _pose(_rot_z(math.pi / 2), [1.0, 2.0, 3.0])
    p_c = np.array([[0.1, 0.0, 0.0], [0.0, 0.0, 0.5]])
    m = UncertaintyMap(MapConfig(voxel_size=VOXEL))
    m.integrate(T_w_c, p_c, np.array([1e-6, 1e-6]))
    out = m.extract()
    expected = np.array([[1.0, 2.1, 3.0], [1.0, 2.0, 3.5]])  # R_z(90) x -> y
    order = np.lexsort((expected[:, 2], expected[:, 1], expected[:, 0]))
    np.testing.assert_allclose(out.points, expected[order], atol=1e-12)


def test_spread_keeps_its_precision_far_from_the_origin():
    # At 1e6 m, sum w |x|^2 - W |mean|^2 cancels all 16 digits; offsets from the voxel
    # corner keep the 1 mm spread exact to rounding.
    base = np.array([1e6 + 0.0101, -2e5 + 0.0105, 3e5 + 0.0103])
    d = np.array([0.001, 0.0, 0.0])
    m = UncertaintyMap(MapConfig(voxel_size=VOXEL))
    m.integrate(_pose(np.eye(3), [0.0, 0.0, 0.0]), np.stack([base - d, base + d]),
                np.array([1e-6, 1e-6]))
    out = m.extract()
    np.testing.assert_allclose(out.points[0], base, rtol=0, atol=1e-9)
    np.testing.assert_allclose(out.spread, [1e-6 / 3], rtol=1e-5)


def test_extract_honours_max_std_and_min_observations():
    p = np.array([[0.01, 0.01, 0.01], [0.05, 0.05, 0.05], [0.09, 0.09, 0.09]])
    var = np.array([1e-6, 1e-4, 1e-6])  # std 1 mm, 10 mm, 1 mm
    m = UncertaintyMap(MapConfig(voxel_size=VOXEL, max_std=0.005, min_observations=2))
    m.integrate(np.eye(4), p, var)
    m.integrate(np.eye(4), p[:2], var[:2])  # the third voxel is seen once
    out = m.extract()
    # voxel 0: 2 obs, std 0.71 mm -> kept; voxel 1: std 7.1 mm -> dropped; voxel 2: 1 obs.
    assert m.num_voxels == 3
    np.testing.assert_allclose(out.points, p[:1], atol=1e-12)
    assert out.count.tolist() == [2]

    loose = UncertaintyMap(MapConfig(voxel_size=VOXEL, max_std=0.008))
    loose.integrate(np.eye(4), p, var)
    loose.integrate(np.eye(4), p[:2], var[:2])
    assert len(loose.extract()) == 3
    assert UncertaintyMap(MapConfig(voxel_size=VOXEL)).extract().points.shape == (0, 3)


@pytest.mark.parametrize("field, value", [
    ("voxel_size", 0.0), ("voxel_size", -0.01), ("voxel_size", float("nan")),
    ("voxel_size", float("inf")), ("voxel_size", "2cm"), ("max_std", 0.0),
    ("max_std", float("nan")), ("min_observations", 0), ("min_observations", -1),
    ("min_observations", 1.5), ("min_observations", True),
])
def test_map_config_rejects_invalid_values_naming_the_field(field, value):
    with pytest.raises(ConfigError, match=rf"MapConfig\.{field}: .*must be"):
        MapConfig(**{field: value})


def test_map_config_accepts_valid_values():
    cfg = MapConfig(voxel_size=0.01, max_std=None, min_observations=3)
    assert (cfg.voxel_size, cfg.max_std, cfg.min_observations) == (0.01, None, 3)


def test_integrate_rejects_bad_poses_and_shapes():
    m = UncertaintyMap()
    p, v = np.zeros((2, 3)) + 0.5, np.full(2, 1e-6)
    bad_nan = np.eye(4)
    bad_nan[0, 3] = np.nan
    with pytest.raises(SlamError, match="non-finite"):
        m.integrate(bad_nan, p, v)
    with pytest.raises(SlamError, match=r"\(4, 4\)"):
        m.integrate(np.eye(3), p, v)
    scaled = np.eye(4)
    scaled[:3, :3] *= 2.0
    with pytest.raises(SlamError, match="not a rigid transform"):
        m.integrate(scaled, p, v)
    with pytest.raises(SlamError, match="variance shape"):
        m.integrate(np.eye(4), p, np.full(3, 1e-6))
    with pytest.raises(SlamError, match=r"points_c \(N, 3\)"):
        m.integrate(np.eye(4), np.zeros((2, 2)), v)
    with pytest.raises(SlamError, match="colors"):
        m.integrate(np.eye(4), p, v, colors=np.full((2, 3), 2.0))
    assert m.num_voxels == 0


def test_integrate_drops_invalid_points_and_logs_the_count(caplog):
    p = np.array([[0.01, 0.01, 0.01], [np.nan, 0, 0], [0.05, 0.05, 0.05], [0.09, 0, 0],
                  [0.13, 0, 0]])
    v = np.array([1e-6, 1e-6, np.inf, 0.0, 1e-6])
    m = UncertaintyMap(MapConfig(voxel_size=VOXEL))
    with caplog.at_level(logging.DEBUG, logger="slam.mapping"):
        m.integrate(np.eye(4), p, v)
    assert m.num_voxels == 2
    np.testing.assert_allclose(m.extract().points, p[[0, 4]], atol=1e-12)
    assert "dropped 3 of 5 points (2 non-finite, 1 with variance <= 0" in caplog.text


def test_num_voxels_and_nbytes_grow():
    m = UncertaintyMap(MapConfig(voxel_size=0.01))
    before = m.nbytes
    assert m.num_voxels == 0 and before > 0
    p = np.random.default_rng(0).uniform(0, 1, size=(20000, 3))
    m.integrate(np.eye(4), p, np.full(len(p), 1e-6))
    assert m.num_voxels == len(np.unique(np.floor(p / 0.01).astype(np.int64), axis=0))
    assert m.nbytes > before
    assert m.nbytes >= m.num_voxels * (3 * 4 + 8 * 10)  # key + value bytes per voxel


def test_isotropic_variance_is_a_third_of_the_trace():
    R = _rot_z(0.7)
    cov = R @ np.diag([1e-6, 4e-6, 1e-5]) @ R.T
    np.testing.assert_allclose(isotropic_variance(np.stack([cov, 2 * cov])),
                               [5e-6, 1e-5], rtol=1e-12)
    with pytest.raises(SlamError, match=r"\(\*, 3, 3\)"):
        isotropic_variance(np.zeros((4, 3)))


# ---------------------------------------------------------------------- output
def _sample_points(colors: bool) -> MapPoints:
    m = UncertaintyMap(MapConfig(voxel_size=VOXEL))
    rng = np.random.default_rng(1)
    p = rng.uniform(-0.5, 0.5, size=(400, 3)) + np.array([10.0, -3.0, 1.0])
    v = rng.uniform(1e-6, 1e-4, size=400)
    c = rng.integers(0, 256, size=(400, 3)).astype(np.uint8) if colors else None
    m.integrate(np.eye(4), p, v, colors=c)
    m.integrate(np.eye(4), p[:100] + 0.001, v[:100], colors=None if c is None else c[:100])
    return m.extract()


@pytest.mark.parametrize("colors", [True, False])
def test_write_ply_round_trips_through_open3d(tmp_path, colors):
    pts = _sample_points(colors)
    path = write_ply(tmp_path / "map.ply", pts)
    assert path == tmp_path / "map.ply"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.ply"]  # no temp file left
    cloud = o3d.t.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(cloud.point.positions.numpy(), pts.points)
    np.testing.assert_array_equal(cloud.point["variance"].numpy().ravel(), pts.variance)
    np.testing.assert_array_equal(cloud.point["std"].numpy().ravel(), pts.std)
    np.testing.assert_array_equal(cloud.point["spread"].numpy().ravel(), pts.spread)
    np.testing.assert_array_equal(cloud.point["count"].numpy().ravel(), pts.count)
    assert "colors" in cloud.point if colors else "colors" not in cloud.point
    if colors:
        np.testing.assert_array_equal(cloud.point.colors.numpy(), pts.colors)
    assert set(np.unique(pts.count)) == {1, 2}


def test_render_png_writes_a_png(tmp_path):
    pts = _sample_points(True)
    path = render_png(tmp_path / "map.png", pts, title="test map")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    small = render_png(tmp_path / "sub.png", pts, max_points=50)  # subsampling path
    assert small.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    empty = UncertaintyMap().extract()
    assert render_png(tmp_path / "empty.png", empty).stat().st_size > 0


# ---------------------------------------------------------------------- metrics
def test_map_metrics_of_a_reference_against_itself():
    ref = _plane()
    out = map_metrics(ref, ref)
    assert out["map_accuracy"] == 0 and out["map_completeness"] == 0 and out["map_chamfer"] == 0
    for t in ("2cm", "5cm"):
        assert out[f"map_fscore_{t}"] == 1.0
        assert out[f"map_precision_{t}"] == 1.0 and out[f"map_recall_{t}"] == 1.0
    assert set(out) == {"map_accuracy", "map_completeness", "map_chamfer", "map_fscore_2cm",
                        "map_fscore_5cm", "map_precision_2cm", "map_recall_2cm",
                        "map_precision_5cm", "map_recall_5cm"}


def test_map_metrics_grow_with_a_3cm_offset():
    ref = _plane()
    est = ref + np.array([0.0, 0.0, 0.03])  # shifted along the plane's normal
    out = map_metrics(est, ref)
    assert out["map_accuracy"] == pytest.approx(0.03, abs=1e-9)
    assert out["map_completeness"] == pytest.approx(0.03, abs=1e-9)
    assert out["map_chamfer"] == pytest.approx(0.03, abs=1e-9)
    assert out["map_fscore_2cm"] < 0.5
    assert out["map_fscore_5cm"] == 1.0
    # Half the estimate missing: precision stays, recall (and so completeness) suffers.
    half = map_metrics(ref[ref[:, 0] < 0.5], ref, thresholds=(0.02,))
    assert half["map_precision_2cm"] == 1.0 and half["map_recall_2cm"] < 0.6
    assert half["map_completeness"] > 0.1 and half["map_accuracy"] == 0


def test_map_metrics_reject_empty_and_bad_inputs():
    ref = _plane(spacing=0.1)
    with pytest.raises(SlamError, match="estimate: no points"):
        map_metrics(np.zeros((0, 3)), ref)
    with pytest.raises(SlamError, match="reference: no points"):
        map_metrics(ref, np.zeros((0, 3)))
    with pytest.raises(SlamError, match="non-finite"):
        map_metrics(np.array([[np.nan, 0, 0]]), ref)
    with pytest.raises(SlamError, match="thresholds"):
        map_metrics(ref, ref, thresholds=(0.0,))


def test_risk_coverage_with_the_true_error_as_uncertainty_beats_a_random_order():
    rng = np.random.default_rng(5)
    ref = _plane()
    pts = ref[rng.choice(len(ref), 3000, replace=False)].copy()
    err = rng.uniform(0.0, 0.05, size=len(pts))
    pts[:, 2] += err  # the nearest reference point is straight below: distance = err
    oracle = map_risk_coverage(pts, err, ref)
    acc = np.array(oracle["accuracy"])
    np.testing.assert_allclose(oracle["fractions"], np.linspace(0.1, 1.0, 10))
    assert np.all(np.diff(acc) > 0)
    assert acc[-1] == pytest.approx(err.mean(), rel=1e-9)
    # Kept 10 %: the 300 smallest errors.
    assert acc[0] == pytest.approx(np.sort(err)[:300].mean(), rel=1e-9)
    shuffled = map_risk_coverage(pts, rng.permutation(err), ref)
    assert oracle["aurc"] < shuffled["aurc"]
    expected = np.sum(0.5 * (acc[1:] + acc[:-1]) * 0.1)
    assert oracle["aurc"] == pytest.approx(expected, rel=1e-9)
    with pytest.raises(SlamError, match="fractions"):
        map_risk_coverage(pts, err, ref, fractions=[0.5, 0.2])
    with pytest.raises(SlamError, match="uncertainty shape"):
        map_risk_coverage(pts, err[:-1], ref)
