"""run_comparison predicts each frame once and shares it across schemes, without changing
any scheme's result; CachedPredictor's counting, limit, checks and thread safety."""

from __future__ import annotations

import json
import threading
from collections import Counter

import numpy as np
import pytest

import slam.experiment as experiment
from datasets.frame import Frame
from datasets.tum import TumSequence
from slam.config import PipelineConfig, with_scheme
from slam.errors import SlamError
from slam.experiment import CachedPredictor, run_comparison
from slam.pipeline import run_slam
from uncertainty.prediction import Prediction
from uncertainty.predictors import make_predictor

SCHEMES = ("uniform", "sensor")
N_FRAMES = 12


class CountingPredictor:
    """The sensor predictor, recording the index of every frame it predicts."""

    name = "sensor"

    def __init__(self):
        self.inner = make_predictor("sensor")
        self.indices: list[int] = []
        self._lock = threading.Lock()

    def predict(self, frame):
        with self._lock:
            self.indices.append(frame.index)
        return self.inner.predict(frame)


@pytest.fixture(scope="module")
def sequence(synthetic_small):
    return TumSequence(synthetic_small, max_frames=N_FRAMES)


@pytest.fixture(scope="module")
def uncached(sequence):
    """scheme -> RunResult of a plain run_slam with a fresh, uncached predictor."""
    return {s: run_slam(sequence, make_predictor("sensor"), with_scheme(PipelineConfig(), s))
            for s in SCHEMES}


def _spy_runs(monkeypatch):
    runs = []
    real = experiment.run_slam

    def spy(*args, **kwargs):
        res = real(*args, **kwargs)
        runs.append(res)
        return res

    monkeypatch.setattr(experiment, "run_slam", spy)
    return runs


@pytest.mark.parametrize("cache_frames", [400, 5])
def test_each_frame_is_predicted_once_and_results_equal_uncached_runs(
        sequence, uncached, tmp_path, monkeypatch, cache_frames):
    runs = _spy_runs(monkeypatch)
    counting = CountingPredictor()
    results = run_comparison(sequence, counting, SCHEMES, tmp_path, cache_frames=cache_frames)
    calls = Counter(counting.indices)
    assert sorted(calls) == list(range(N_FRAMES))
    # Frames beyond the cache's limit are predicted by every scheme's run.
    expected = {i: 1 if i < cache_frames else len(SCHEMES) for i in range(N_FRAMES)}
    assert dict(calls) == expected
    assert len(runs) == len(SCHEMES)
    for scheme, res in zip(SCHEMES, runs):
        ref = uncached[scheme]
        np.testing.assert_array_equal(res.timestamps, ref.timestamps)
        np.testing.assert_array_equal(res.T_w_c, ref.T_w_c)
        assert res.keyframes == ref.keyframes
    on_disk = json.loads((tmp_path / "results.json").read_text())["schemes"]
    for scheme in SCHEMES:
        assert on_disk[scheme]["ate_rmse"] == results[scheme]["ate_rmse"]
        assert on_disk[scheme]["tracking_fps"] > 0
    # Only the first run (and the scheme check on frame 0) pays for prediction.
    if cache_frames >= N_FRAMES:
        assert results[SCHEMES[1]]["predict_seconds"] == 0.0


def test_metadata_lands_in_the_results_header(sequence, tmp_path):
    run_comparison(sequence, make_predictor("sensor"), ["uniform"], tmp_path,
                   config=PipelineConfig(), metadata={"task": {"seed": 3}})
    header = json.loads((tmp_path / "results.json").read_text())
    assert header["task"] == {"seed": 3} and header["predictor"] == "sensor"


# ------------------------------------------------------------------ CachedPredictor


def _frame(index: int, t: float | None = None) -> Frame:
    depth = np.full((4, 5), 1.0 + index, np.float32)
    return Frame(index=index, timestamp=100.0 + index if t is None else t,
                 rgb=np.zeros((4, 5, 3), np.uint8), depth=depth, K=np.eye(3))


class _Slow:
    name = "slow"

    def __init__(self):
        self.calls = 0
        self.started = threading.Event()

    def predict(self, frame):
        self.calls += 1
        self.started.set()
        threading.Event().wait(0.05)  # long enough for the other threads to pile up
        points = np.zeros((4, 5, 3), np.float32)
        return Prediction(points=points, valid=np.ones((4, 5), bool), source=self.name)


def test_cache_returns_the_same_object_read_only_and_counts():
    inner = _Slow()
    cache = CachedPredictor(inner, max_frames=2)
    a = cache.predict(_frame(0))
    assert cache.predict(_frame(0)) is a
    assert not a.points.flags.writeable and not a.valid.flags.writeable
    with pytest.raises(ValueError):
        a.points[0, 0, 0] = 1.0
    cache.predict(_frame(1))
    cache.predict(_frame(2))
    cache.predict(_frame(2))  # beyond the limit: predicted again, not stored
    assert (inner.calls, cache.calls, cache.hits, len(cache)) == (4, 4, 1, 2)
    assert cache.predict(_frame(2)).points.flags.writeable
    assert cache.name == "slow" and cache.predict_seconds > 0


def test_cache_rejects_another_sequence_with_the_same_index():
    cache = CachedPredictor(_Slow())
    cache.predict(_frame(3))
    with pytest.raises(SlamError, match=r"frame index 3 was cached at t=103\.000000 but "
                                        r"requested at t=7\.000000"):
        cache.predict(_frame(3, t=7.0))
    with pytest.raises(SlamError, match="max_frames must be >= 0"):
        CachedPredictor(_Slow(), max_frames=-1)


def test_concurrent_callers_predict_a_frame_once():
    inner = _Slow()
    cache = CachedPredictor(inner)
    out = []
    threads = [threading.Thread(target=lambda: out.append(cache.predict(_frame(0))))
               for _ in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert inner.calls == 1 and len(out) == 4 and all(p is out[0] for p in out)
