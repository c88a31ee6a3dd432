"""The pipeline on predictions from ``.npz`` files (the GPU hand-off format), every NIW
scheme: the integration of ``uncertainty.predictors`` with ``slam`` (kept here, in the higher
package's tests)."""

from __future__ import annotations

from datasets.tum import TumSequence
from slam.config import PipelineConfig, with_scheme
from slam.evaluation import evaluate
from slam.pipeline import run_slam
from tests.uncertainty.test_predictors import write_npz
from uncertainty.predictors import make_predictor


def test_npz_predictions_drive_the_pipeline_with_niw_schemes(synthetic_small, tmp_path):
    seq = TumSequence(synthetic_small, max_frames=12)
    write_npz(tmp_path / "pred", seq, 12)
    pred = make_predictor("npz", folder=tmp_path / "pred")
    first = pred.predict(seq[0])
    assert first.has_niw and first.conf is not None and first.source == "npz"
    for scheme in ("niw_full", "niw_epi", "student_t", "conf"):
        res = run_slam(seq, pred, with_scheme(PipelineConfig(), scheme))
        m = evaluate(res.timestamps, res.T_w_c, *seq.groundtruth)
        assert m.ate_rmse < 0.03, (scheme, m.ate_rmse)
