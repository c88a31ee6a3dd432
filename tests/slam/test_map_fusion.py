"""A run's map: per-scheme observation variances, keyframe fusion and the sensor reference
(``run_tum.py --map`` end to end: tests/test_run_tum_map.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slam.map_fusion import observation_variance, pose_alignment
from uncertainty.weights import sensor_covariance

REPO = Path(__file__).resolve().parents[2]


def _points(n=50, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(0.5, 4, n)], 1)


def test_pose_alignment_recovers_a_known_rigid_transform():
    import gtsam

    rng = np.random.default_rng(2)
    S = gtsam.Pose3.Expmap(np.array([0.3, -0.2, 1.0, 0.5, -1.0, 2.0])).matrix()
    t = np.arange(10) * 0.1
    est = np.stack([gtsam.Pose3.Expmap(rng.normal(scale=0.3, size=6)).matrix()
                    for _ in t])
    got = pose_alignment(t, est, t, S @ est)
    np.testing.assert_allclose(got, S, atol=1e-9)


def test_sensor_scheme_variance_is_the_noise_models_isotropic_variance():
    pts = _points()
    var, ok = observation_variance("sensor", {"points": pts})
    assert ok.all()
    want = np.trace(sensor_covariance(pts), axis1=-2, axis2=-1) / 3
    np.testing.assert_allclose(var, want, rtol=1e-6)
    # Far points are less certain than near ones (axial noise ~ z^2).
    order = np.argsort(pts[:, 2])
    assert var[order[-1]] > 4 * var[order[0]]


def test_conf_and_uniform_variances_follow_the_schemes_weights():
    pts = _points()
    conf = np.linspace(2.0, 20.0, len(pts))
    var, ok = observation_variance("conf", {"points": pts, "conf": conf})
    assert ok.all()
    np.testing.assert_allclose(var, 0.01**2 / (2 * conf), rtol=1e-9)
    low, ok = observation_variance("conf", {"points": pts, "conf": np.full(len(pts), 1.2)})
    assert not ok.any() and np.isnan(low).all()  # below conf_min: not fused
    uni, ok = observation_variance("uniform", {"points": pts})
    np.testing.assert_allclose(uni, 0.01**2 / 2)


def test_fuse_keyframes_and_reference_agree_on_a_synthetic_run(synthetic_small):
    from datasets.tum import TumSequence
    from slam.config import PipelineConfig
    from slam.evaluation import evaluate
    from slam.map_fusion import fuse_keyframes, pose_alignment, reference_map
    from slam.mapping import MapConfig, map_metrics
    from slam.pipeline import run_slam
    from uncertainty.predictors import make_predictor

    seq = TumSequence(synthetic_small, max_frames=20)
    res = run_slam(seq, make_predictor("sensor"), PipelineConfig())
    cfg = MapConfig(voxel_size=0.02)
    build = fuse_keyframes(res.keyframe_data, res.keyframe_poses, "sensor", cfg)
    assert build.keyframes == res.keyframes and build.observations > 1000
    assert len(build.points) > 1000 and np.all(build.points.variance > 0)
    ref = reference_map(seq, *seq.groundtruth, cfg, every=5).points
    S = pose_alignment(res.timestamps, res.T_w_c, *seq.groundtruth)
    est = build.points.points @ S[:3, :3].T + S[:3, 3]
    m = map_metrics(est, ref)
    assert m["map_accuracy"] < 0.02 and m["map_fscore_5cm"] > 0.9, m
    # The ATE's position-only Umeyama fit is ill-posed on this short, straight path: the
    # map placed with it is worse than with the full-pose alignment.
    A = evaluate(res.timestamps, res.T_w_c, *seq.groundtruth).alignment
    ate_placed = map_metrics(build.points.points @ A[:3, :3].T + A[:3, 3], ref)
    assert ate_placed["map_accuracy"] > m["map_accuracy"]
