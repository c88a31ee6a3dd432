"""benchmarks/bench_speed.py runs end to end on a few frames and times every component it
names (a renamed hot-path function shows up here, not as a silent n/a in the table)."""

from __future__ import annotations

import json

from benchmarks import bench_speed


def test_the_sensor_part_times_every_component(synthetic_small, tmp_path, capsys):
    assert bench_speed.main([str(synthetic_small), "--max-frames", "4", "--parts", "sensor",
                             "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "bench_speed.json").read_text())
    peer, ours = report["rows"]
    assert ours["baseline"] == peer["label"] and ours["frames"] == 4
    assert ours["missing"] == []  # every timed function still exists
    labels = [label for label, _, _ in bench_speed.COMPONENTS]
    ms = ours["components_ms"]
    assert set(ms) <= set(labels)
    assert ms["Session.step"] >= ms["dense alignment (Tracker.align)"] >= ms["- _weigh"] > 0
    assert "| (B) sensor path" in capsys.readouterr().out


def test_the_standard_part_runs_the_standard_set_against_the_default_scheme(synthetic_small,
                                                                           tmp_path):
    assert bench_speed.main([str(synthetic_small), "--max-frames", "3", "--parts", "standard",
                             "--workers", "1", "--out", str(tmp_path)]) == 0
    one, standard = json.loads((tmp_path / "bench_speed.json").read_text())["rows"]
    assert one["label"].startswith("default path (trust3r, niw_anchored_unscaled)")
    assert standard["label"].startswith("standard set (7 schemes) in lockstep")
    assert standard["baseline"] == one["label"] and standard["frames"] == 3
