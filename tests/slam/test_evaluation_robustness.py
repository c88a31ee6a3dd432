"""A failed evaluation of one scheme never aborts a comparison; a one-pose ground truth is a
clear error naming the file; lost frames are counted per frame from the tracking events."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from evo.core.geometry import GeometryException

import slam.evaluation as evaluation
from datasets.errors import DatasetError
from datasets.tum import TumSequence, read_trajectory, write_trajectory
from slam.errors import EvaluationError
from slam.experiment import lost_spans, run_comparison
from slam.pipeline import TrackingEvent
from uncertainty.predictors import make_predictor

N_FRAMES = 8


@pytest.fixture(scope="module")
def sequence(synthetic_small):
    return TumSequence(synthetic_small, max_frames=N_FRAMES)


def _failing_for(monkeypatch, n_calls_ok: int, exc: Exception):
    """Make ``evaluate`` succeed ``n_calls_ok`` times, then raise ``exc`` once, then succeed."""
    real = evaluation.evaluate
    calls = []

    def fake(*args, **kwargs):
        calls.append(1)
        if len(calls) == n_calls_ok + 1:
            raise exc
        return real(*args, **kwargs)

    monkeypatch.setattr(evaluation, "evaluate", fake)


@pytest.mark.parametrize("exc", [
    EvaluationError("only 1 poses matched within 0.02 s (need 3)"),
    GeometryException("Degenerate covariance rank,\nUmeyama alignment is not possible"),
])
def test_failed_evaluation_of_one_scheme_keeps_the_others(sequence, tmp_path, monkeypatch, exc):
    _failing_for(monkeypatch, 1, exc)  # the second scheme's evaluation raises
    schemes = ["uniform", "sensor"]
    results = run_comparison(sequence, make_predictor("sensor"), schemes, tmp_path)
    saved = json.loads((tmp_path / "results.json").read_text())["schemes"]
    assert list(saved) == schemes
    bad = saved["sensor"]
    assert bad["evaluation_error"] and "\n" not in bad["evaluation_error"]
    assert bad.get("ate_rmse") is None
    assert bad["frames"] == N_FRAMES and "lost_frames" in bad and "lost_spans" in bad
    good = saved["uniform"]
    assert good["ate_rmse"] is not None and "evaluation_error" not in good
    assert results["sensor"]["evaluation_error"] == bad["evaluation_error"]
    md = (tmp_path / "results.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| sensor |"))
    assert row.split("|")[2].strip() == "-"  # the ATE column
    assert "`sensor`: evaluation failed" in md
    assert (tmp_path / "trajectories.png").is_file()


def test_every_scheme_failing_still_writes_results(sequence, tmp_path, monkeypatch):
    def fail(*args, **kwargs):
        raise EvaluationError("no overlap in time")

    monkeypatch.setattr(evaluation, "evaluate", fail)
    run_comparison(sequence, make_predictor("sensor"), ["uniform"], tmp_path)
    saved = json.loads((tmp_path / "results.json").read_text())["schemes"]
    assert saved["uniform"]["evaluation_error"] == "no overlap in time"
    assert (tmp_path / "results.md").is_file()
    assert not (tmp_path / "trajectories.png").exists()


def test_motionless_ground_truth_is_an_evaluation_error():
    t = 100.0 + 0.1 * np.arange(10)
    T = np.tile(np.eye(4), (10, 1, 1))
    with pytest.raises(EvaluationError, match="alignment over 10 matched poses failed"):
        evaluation.evaluate(t, T, t, T)


def test_one_pose_ground_truth_names_the_file(synthetic_small, tmp_path, caplog):
    seq_dir = tmp_path / "seq"
    shutil.copytree(synthetic_small, seq_dir)
    gt_t, gt_T = read_trajectory(seq_dir / "groundtruth.txt")
    write_trajectory(seq_dir / "groundtruth.txt", gt_t[:1], gt_T[:1])
    t, T = read_trajectory(seq_dir / "groundtruth.txt", duplicates="keep_last")
    assert t.shape == (1,) and T.shape == (1, 4, 4)  # reading alone is fine
    with caplog.at_level("WARNING", logger="datasets.tum"):
        seq = TumSequence(seq_dir, max_frames=2)  # tracking still runs, without ground truth
    assert not seq.has_groundtruth
    assert "groundtruth.txt: 1 pose; at least 2 are needed to evaluate" in caplog.text
    assert "duplicates" not in caplog.text


def test_bad_duplicates_option_still_rejected(tmp_path):
    path = tmp_path / "gt.txt"
    path.write_text("")
    with pytest.raises(DatasetError, match="duplicates must be"):
        read_trajectory(path, duplicates="first")


def _ev(index: int, kind: str) -> TrackingEvent:
    return TrackingEvent(index, float(index), kind, "")


def test_lost_spans_count_frames_not_episodes():
    events = [_ev(0, "sparse_init"), _ev(3, "lost"), _ev(4, "lost"), _ev(6, "recovered"),
              _ev(7, "loop"), _ev(10, "recovered"), _ev(12, "lost")]
    assert lost_spans(events, 15) == [[3, 5], [12, 14]]
    assert sum(b - a + 1 for a, b in lost_spans(events, 15)) == 6
    assert lost_spans([], 5) == []
    assert lost_spans([_ev(4, "lost")], 5) == [[4, 4]]
    assert lost_spans([_ev(2, "lost"), _ev(2, "recovered")], 5) == []
