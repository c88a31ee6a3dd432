"""benchmarks/pool_selection.py: each sequence weighs once (seeds averaged inside it), the
geometric mean is over sequences, and broken inputs are one error line."""

from __future__ import annotations

import json
import math

from benchmarks import pool_selection


def _run(folder, seq, seed, ate):
    path = folder / seq / str(seed) / "results.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"schemes": {
        name: {"ate_rmse": a, "rpe_trans_rmse": a / 2, "rpe_trans_rmse_per_s": a / 3}
        for name, a in ate.items()}}))


def test_sequences_weigh_once_and_the_geometric_mean_is_over_sequences(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    _run(a, "s1", 0, {"sensor": 1.0, "x": 0.5})
    _run(a, "s1", 1, {"sensor": 1.0, "x": 1.5})  # s1: mean ratio 1.0
    _run(a, "s1", 2, {"sensor": 2.0, "x": 2.0})  # (0.5 + 1.5 + 1.0) / 3 = 1.0
    _run(b, "s2", 0, {"sensor": 1.0, "x": 4.0})
    ratios = pool_selection.per_sequence_ratios([a, b], "sensor")
    assert ratios["s1"]["x"] == [1.0, 1.0, 1.0]
    assert ratios["s2"]["x"] == [4.0, 4.0, 4.0]
    text = pool_selection.table(ratios, "sensor")
    assert f"**{math.sqrt(1.0 * 4.0):.3f}**" in text  # geometric mean over the 2 sequences
    assert text.strip().endswith("Lowest geometric-mean ATE: `sensor`.")
    out = tmp_path / "t.md"
    assert pool_selection.main([str(a), str(b), "--out", str(out)]) == 0
    assert out.read_text() == capsys.readouterr().out


def test_a_folder_without_runs_or_without_the_reference_is_one_error(tmp_path, capsys):
    assert pool_selection.main([str(tmp_path)]) == 1
    assert capsys.readouterr().err.startswith(f"error: {tmp_path}: no <sequence>/<seed>")
    _run(tmp_path, "s1", 0, {"x": 1.0})
    assert pool_selection.main([str(tmp_path)]) == 1
    assert "no run of the reference scheme 'sensor'" in capsys.readouterr().err
