"""Prediction sources: sensor model and .npz files (the GPU hand-off format)."""

from __future__ import annotations

import numpy as np
import pytest

from datasets.tum import TumSequence
from uncertainty.errors import UnknownNameError
from uncertainty.predictors import PredictorError, make_predictor
from uncertainty.weights import sensor_covariance


def test_sensor_predictor_unprojects_measured_depth(synthetic_small):
    frame = TumSequence(synthetic_small)[0]
    pred = make_predictor("sensor", covariance=True).predict(frame)
    # Pinhole back-projection written out: X = (u - cx) z / fx, Y = (v - cy) z / fy, Z = z.
    H, W = frame.depth.shape
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    z = frame.depth.astype(np.float64)
    K = frame.K
    expected = np.stack([(uu - K[0, 2]) * z / K[0, 0], (vv - K[1, 2]) * z / K[1, 1], z], -1)
    np.testing.assert_allclose(pred.points[pred.valid], expected[pred.valid], rtol=1e-6)
    assert pred.valid.sum() > 0.5 * pred.valid.size
    assert not pred.valid[frame.depth == 0].any()
    v, u = np.nonzero(pred.valid)
    np.testing.assert_allclose(
        pred.cov[v[:50], u[:50]],
        sensor_covariance(pred.points[v[:50], u[:50]].astype(np.float64), f=frame.K[0, 0]),
        rtol=1e-5)
    assert make_predictor("sensor").predict(frame).cov is None  # off unless asked


def write_npz(folder, seq, n, with_niw=True, extra=None):
    folder.mkdir()
    sensor = make_predictor("sensor")
    for i in range(n):
        f = seq[i]
        p = sensor.predict(f)
        arrays = {"points": p.points, "valid": p.valid,
                  "conf": np.full(p.valid.shape, 3.0, np.float32)}
        if with_niw:
            H, W = p.valid.shape
            L = np.zeros((H, W, 3, 3), np.float32)
            L[..., 0, 0] = L[..., 1, 1] = L[..., 2, 2] = 0.01
            arrays.update(kappa=np.full((H, W), 2.0, np.float32),
                          nu=np.full((H, W), 6.0, np.float32), L=L)
        arrays.update(extra or {})
        name = f"{f.timestamp:.6f}.npz" if i % 2 == 0 else f"frame_{i:06d}.npz"
        np.savez_compressed(folder / name, **arrays)


def test_npz_errors_name_the_file_and_the_rule(synthetic_small, tmp_path):
    seq = TumSequence(synthetic_small, max_frames=2)
    write_npz(tmp_path / "bad", seq, 2, extra={"kapa": np.zeros((240, 320), np.float32)})
    with pytest.raises(PredictorError, match=r"unknown keys \['kapa'\]"):
        make_predictor("npz", folder=tmp_path / "bad").predict(seq[0])
    with pytest.raises(PredictorError, match="no file for frame 4 .*frame_000004.npz"):
        make_predictor("npz", folder=tmp_path / "bad").predict(
            TumSequence(synthetic_small, max_frames=5)[4])
    with pytest.raises(PredictorError, match="does not exist"):
        make_predictor("npz", folder=tmp_path / "missing")


def test_unknown_predictor_lists_valid_names():
    with pytest.raises(UnknownNameError, match="valid: .*npz.*sensor"):
        make_predictor("mast3r")
