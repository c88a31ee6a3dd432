"""benchmarks/compare_schemes.py end to end: files written, resumable, ratios that follow
from the per-run results, seeds, sequence specs and one-line errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks import compare_schemes as cs
from datasets.tum import TumSequence
from slam import comparison

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "benchmarks" / "compare_schemes.py"
SCHEMES = ("uniform", "sensor")


def _cli(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args), "--no-progress"],
                          capture_output=True, text=True, cwd=REPO, timeout=600)


def _ratios_from_results(out: Path, metric: str, reference: str) -> dict[str, dict[str, float]]:
    report = json.loads((out / "compare.json").read_text())
    ratios = {s: {} for s in report["schemes"]}
    for run in report["runs"]:
        schemes = json.loads((out / run["dir"] / "results.json").read_text())["schemes"]
        for s in ratios:
            ratios[s][f"{run['sequence']}/{run['seed']}"] = (
                schemes[s][metric] / schemes[reference][metric])
    return ratios


def test_cli_writes_the_comparison_resumes_and_its_ratios_follow_the_runs(
        synthetic_small, tmp_path):
    out = tmp_path / "cmp"
    args = ("--sequences", synthetic_small, f"{synthetic_small}@10:20", "--seeds", "0,1",
            "--schemes", ",".join(SCHEMES), "--reference", "uniform", "--out", out,
            "--max-frames", 10, "--predictor", "sensor", "--n-boot", 2000)
    proc = _cli(*args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "has no seed option" in proc.stderr and "Ratio to `uniform`" in proc.stdout
    for name in ("compare.json", "compare.md", "ratios.png"):
        assert (out / name).stat().st_size > 200, name
    report = json.loads((out / "compare.json").read_text())
    assert not report["seeded"] and "one run per sequence" in report["note"]
    assert [(r["sequence"], r["seed"], r["skipped"]) for r in report["runs"]] == [
        ("seq_0-10", "none", False), ("seq_10-20", "none", False)]
    for run in report["runs"]:
        results = json.loads((out / run["dir"] / "results.json").read_text())
        assert set(results["schemes"]) == set(SCHEMES) and results["frames"] == 10
    md = (out / "compare.md").read_text()
    assert md.splitlines()[2] == "`" + " ".join(["python", "benchmarks/compare_schemes.py",
                                                 *map(str, args)]) + " --no-progress`"
    assert "### seq_10-20" in md

    for metric in comparison.METRICS:
        expected = _ratios_from_results(out, metric, "uniform")
        for scheme in SCHEMES:
            got = report["ratios"][metric][scheme]
            assert got["per_run"] == expected[scheme], (metric, scheme)
            assert got["mean"] == pytest.approx(np.mean(list(expected[scheme].values())),
                                                rel=1e-12)
            assert got["n"] == 2 and got["method"] == "cluster" and got["n_boot"] == 2000
            assert got["ci_low"] <= got["mean"] <= got["ci_high"]
    assert report["ratios"]["ate_rmse"]["uniform"]["ci_low"] == 1.0

    traj = out / "seq_0-10" / "none" / "sensor" / "trajectory.txt"
    stamp = traj.stat().st_mtime_ns
    proc = _cli(*args)  # everything done: nothing reruns, same report
    assert proc.returncode == 0, proc.stderr[-3000:]
    again = json.loads((out / "compare.json").read_text())
    assert all(r["skipped"] for r in again["runs"])
    assert traj.stat().st_mtime_ns == stamp
    assert again["ratios"] == report["ratios"]

    proc = _cli(*args, "--resolution", "160x120")  # other frames in the same --out
    assert proc.returncode == 1
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "was written by another task: resolution" in last


def _seeded_sensor(seed: int = 0):
    from uncertainty.predictors import SensorPredictor, SensorPredictorConfig

    # A seed that changes the predictions: seed 1 drops pixels at depth edges.
    return SensorPredictor(SensorPredictorConfig(edge_threshold=0.1 * seed))


def test_seeded_predictor_gives_one_run_per_seed_and_a_synthetic_spec_uses_the_cache(
        synthetic_small, tmp_path, monkeypatch, capsys):
    from uncertainty import predictors

    monkeypatch.setitem(predictors.PREDICTORS, "seeded_sensor", _seeded_sensor)
    # A cached synthetic sequence is reused, not generated (run_tum's cache layout).
    cache = tmp_path / "cache"
    shutil.copytree(synthetic_small, cache / "synthetic_seed7_40f")
    (cache / "synthetic_seed7_40f" / ".complete").write_text("ok\n")
    out = tmp_path / "seeded"
    rc = cs.main(["--sequences", "synthetic:7:40", "--seeds", "0,1", "--schemes", "sensor,uniform",
                  "--reference", "sensor", "--out", str(out), "--max-frames", "8",
                  "--predictor", "seeded_sensor", "--cache", str(cache), "--n-boot", "500",
                  "--no-progress"])
    assert rc == 0, capsys.readouterr().err[-3000:]
    report = json.loads((out / "compare.json").read_text())
    assert report["seeded"] and "note" not in report
    assert [(r["sequence"], r["seed"]) for r in report["runs"]] == [
        ("synthetic_seed7_40f_0-8", "0"), ("synthetic_seed7_40f_0-8", "1")]
    per = report["per_sequence"]["synthetic_seed7_40f_0-8"]["uniform"]["ate_rmse"]
    assert per["n"] == 2 and per["std"] is not None
    ate = report["ratios"]["ate_rmse"]["uniform"]
    assert ate["n"] == 2 and ate["n_clusters"] == 1 and ate["method"] == "cluster"
    runs = [json.loads((out / r["dir"] / "results.json").read_text()) for r in report["runs"]]
    assert [r["task"]["seed"] for r in runs] == [0, 1]
    values = [r["schemes"]["uniform"]["ate_rmse"] for r in runs]
    assert per["mean"] == pytest.approx(np.mean(values), rel=1e-12)
    assert per["std"] == pytest.approx(np.std(values, ddof=1), rel=1e-12)


# ------------------------------------------------------------------ specs and errors


def test_specs_parse_and_a_range_selects_those_frames(synthetic_small):
    assert comparison.parse_spec("synthetic:3:120") == comparison.SequenceSpec(
        "synthetic:3:120", synthetic_seed=3, synthetic_frames=120)
    spec = comparison.parse_spec("/data/kitchen@700:1000")
    assert (spec.path, spec.first, spec.stop) == (Path("/data/kitchen"), 700, 1000)
    assert comparison.parse_spec("/data/kitchen@700:").stop is None
    assert comparison.parse_spec("/odd@name/seq").path == Path("/odd@name/seq")
    assert comparison.sequence_name(spec, spec.path, max_frames=50) == "kitchen_700-750"
    assert comparison.sequence_name(comparison.parse_spec("/a/b"), Path("/a/b"), None) == "b"

    full = TumSequence(synthetic_small, resize=(320, 240))
    part = comparison.open_spec(comparison.parse_spec(f"{synthetic_small}@5:30"),
                                folder=synthetic_small, max_frames=4, resolution=(320, 240))
    assert len(part) == 4
    np.testing.assert_array_equal([f.timestamp for f in part], full.timestamps[5:9])
    np.testing.assert_array_equal(part[0].rgb, full[5].rgb)
    assert part.has_groundtruth


@pytest.mark.parametrize(
    "args, expected",
    [
        (("--sequences", "{seq}@9:3"), "empty frame range 9:3"),
        (("--sequences", "{seq}@a:3"), "expected PATH@FIRST:STOP with integers"),
        (("--sequences", "synthetic:7"), "expected synthetic:SEED:FRAMES"),
        (("--sequences", "{seq}", "{seq}"), "have the same name 'seq'"),
        (("--sequences", "{tmp}/nope"), "nope"),
        (("--sequences", "{seq}", "--reference", "conf"), "--reference 'conf' is not among"),
        (("--sequences", "{seq}", "--schemes", "uniform,bogus"), "unknown weighting scheme"),
        (("--sequences", "{seq}", "--seeds", "0,x"), "--seeds: expected comma-separated"),
        (("--sequences", "{seq}", "--predictor", "bogus"), "unknown predictor 'bogus'"),
    ],
)
def test_project_errors_are_one_line_and_exit_code_1(synthetic_small, tmp_path, capsys, args,
                                                     expected):
    argv = {"--schemes": "uniform,sensor", "--reference": "uniform", "--out": str(tmp_path / "o"),
            "--predictor": "sensor", "--cache": str(tmp_path / "cache")}
    given = [a.format(seq=synthetic_small, tmp=tmp_path) for a in args]
    flags = [a for a in given if a.startswith("--")]
    for key, value in argv.items():
        if key not in flags:
            given += [key, value]
    assert cs.main([*given, "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and expected in err[-1], err
    assert not (tmp_path / "cache").exists()  # nothing generated for a bad spec
