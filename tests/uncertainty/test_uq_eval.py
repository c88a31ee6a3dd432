"""The uncertainty-evaluation CLI (``python -m uncertainty.uq_eval``) end to end, on the
shipped checkpoints and a few generated held-out frames (and on the real subset when the
data is there)."""

from __future__ import annotations

import json
import math

from uncertainty import uq_eval


def _finite_rows(rows: dict, names: list[str]) -> None:
    for name in names:
        assert name in rows, f"{name} missing; rows: {sorted(rows)}"
        for key in ("aurc", "ause", "spearman", "mae"):
            assert math.isfinite(rows[name][key]), (name, key)
        # AURC is a mean of errors over coverage and AUSE its excess over the oracle.
        assert rows[name]["aurc"] >= rows[name]["ause"] >= 0.0


def test_cli_writes_results_plot_and_latency(tmp_path, capsys):
    out = tmp_path / "uq"
    rc = uq_eval.main(["--data-dir", str(tmp_path / "data"), "--out", str(out),
                       "--methods", "backbone,trust3r,trust3r_x0,hetero", "--test-frames", "2",
                       "--latency-repeats", "1"])
    assert rc == 0
    result = json.loads((out / "results.json").read_text())
    assert result["n_frames"] == 4 and result["data"]["frames_per_seq"] == 2
    _finite_rows(result["rows"], ["backbone/neg_log_conf", "trust3r/epistemic",
                                  "trust3r/total", "trust3r/aleatoric",
                                  "trust3r_x0/epistemic", "hetero/total"])
    # NLL exists for the probabilistic heads only; the confidence has no density.
    assert math.isfinite(result["rows"]["trust3r/epistemic"]["nll"])
    assert (out / "risk_coverage.png").stat().st_size > 1000
    latency = result["latency_ms"]
    for key in ("backbone_fp32", "backbone_bf16", "head_trust3r", "head_hetero"):
        assert latency[key] > 0, key
    table = capsys.readouterr().out
    assert "| trust3r/epistemic |" in table and "| backbone/neg_log_conf |" in table


def test_cli_rejects_an_unknown_method(tmp_path, capsys):
    rc = uq_eval.main(["--data-dir", str(tmp_path), "--out", str(tmp_path / "uq"),
                       "--methods", "backbone,nope"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "unknown method 'nope'" in err and "trust3r" in err
    assert not (tmp_path / "uq").exists()


def test_cli_real_subset_against_pseudo_ground_truth(rpy_dir, tmp_path):
    out = tmp_path / "uq"
    rc = uq_eval.main(["--real", "--real-dir", str(rpy_dir), "--max-frames", "20",
                       "--real-stride", "10", "--methods", "backbone,trust3r", "--out",
                       str(out)])
    assert rc == 0
    result = json.loads((out / "results_real.json").read_text())
    assert result["n_frames"] == 2
    _finite_rows(result["rows"], ["backbone/neg_log_conf", "trust3r/epistemic"])
    data = result["data"]
    assert 0.5 < data["pseudo_gt_valid_fraction"] <= 1.0
    # Pseudo ground truth fused from the sensor agrees with the sensor to a few cm.
    assert data["median_abs_sensor_minus_pseudo_gt_m"] < 0.05
