"""``trust3r-slam`` (``trust3r_cli.main_slam``; ``python run_tum.py``) in-process: the default
scheme set and ``--schemes all``, the output-folder policy (refused without ``--force``,
``--force`` replaces exactly the previous run, default folders named after what was run, a
stale lock taken over), a quiet console, and what ``--help`` documents. (The command line
as a subprocess: tests/test_run_tum*.py.)"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from trust3r_cli import main_slam

REPO = Path(__file__).resolve().parents[2]
FAST = ("--predictor", "sensor", "--max-frames", "5", "--no-progress")


def _main(argv) -> int:
    try:
        return main_slam.main([str(a) for a in argv])
    except SystemExit as exc:  # argparse: the project's parser exits 1 after one line
        return exc.code


def _schemes(out: Path) -> list[str]:
    return list(json.loads((out / "results.json").read_text())["schemes"])


def test_run_tum_is_this_module():
    import run_tum

    assert run_tum is main_slam and run_tum.main is main_slam.main


def test_the_default_is_the_standard_set_and_all_is_every_supported_scheme(synthetic_small,
                                                                          tmp_path, capsys):
    from uncertainty import weights

    assert _main([synthetic_small, "--out", tmp_path / "std", *FAST]) == 0
    # The sensor predictor: its default (sensor_adaptive), then the standard ones it supports.
    assert _schemes(tmp_path / "std") == ["sensor_adaptive", "sensor", "uniform"]
    out = capsys.readouterr().out
    assert "Best by ATE in this run: `" in out
    assert _main([synthetic_small, "--out", tmp_path / "all", "--schemes", "all", *FAST]) == 0
    assert _schemes(tmp_path / "all") == ["uniform", "sensor", "sensor_adaptive"]
    assert weights.STANDARD_SCHEMES == ("sensor", "sensor_adaptive", "niw_anchored", "conf",
                                        "uniform", "niw_epi")


def test_a_folder_with_another_run_is_refused_and_force_replaces_that_run(synthetic_small,
                                                                        tmp_path, capsys):
    out = tmp_path / "out"
    assert _main([synthetic_small, "--out", out, "--schemes", "uniform,sensor", *FAST]) == 0
    (out / "notes.txt").write_text("mine\n")
    capsys.readouterr()
    assert _main([synthetic_small, "--out", out, "--schemes", "sensor", *FAST]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: --out {out} holds another run's "
                                               "results (config.yaml, results.json"), err
    assert "pass --force to replace that run" in err[0]
    assert (out / "uniform" / "trajectory.txt").is_file()  # untouched
    assert _main([synthetic_small, "--out", out, "--schemes", "sensor", "--force", *FAST]) == 0
    assert _schemes(out) == ["sensor"]
    assert not (out / "uniform").exists()  # the previous run's other scheme is gone
    assert (out / "notes.txt").read_text() == "mine\n"  # files that are not a run's stay
    assert not (out / ".lock").exists()  # released at the end of the run


def test_default_output_folders_are_named_after_what_was_run(synthetic_small, tmp_path,
                                                             monkeypatch):
    name = main_slam.default_out_name
    assert name("seq") == "seq"
    assert name("rgbd_dataset_freiburg1_rpy_first200", max_frames=60, predictor="sensor") \
        == "rgbd_dataset_freiburg1_rpy_first200_f0-60_sensor"
    assert name("kitchen", first_frame=700) == "kitchen_f700-end"
    assert name("kitchen", first_frame=700, max_frames=100, stride=2) == "kitchen_f700-900_s2"
    assert name("seq", predictor="trust3r") == "seq"
    monkeypatch.setattr(main_slam, "REPO", tmp_path / "repo")
    assert _main([synthetic_small, "--first-frame", 3, *FAST]) == 0
    assert _schemes(tmp_path / "repo" / "outputs" / "seq_f3-8_sensor") == [
        "sensor_adaptive", "sensor", "uniform"]
    monkeypatch.setattr(main_slam, "REPO", None)  # installed: ./outputs
    monkeypatch.chdir(tmp_path)
    assert main_slam.output_root() == Path("outputs")


def test_a_stale_lock_is_taken_over_with_one_line(synthetic_small, tmp_path, capsys, caplog):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    out = tmp_path / "out"
    out.mkdir()
    (out / ".lock").write_text(f"{dead.pid} {socket.gethostname()}\n")
    with caplog.at_level("INFO"):
        assert _main([synthetic_small, "--out", out, "--schemes", "sensor", *FAST]) == 0
    taken = [r.getMessage() for r in caplog.records if "stale lock" in r.getMessage()]
    assert taken == [f"{out}: took over the stale lock of pid {dead.pid} (a run that ended "
                     "without releasing it)"]
    assert not (out / ".lock").exists()


def test_the_console_is_quiet_and_ends_with_the_verdict_and_what_was_written(
        synthetic_small, tmp_path, capsys, caplog):
    out = tmp_path / "out"
    rrd = tmp_path / "run.rrd"
    with caplog.at_level("INFO"):
        assert _main([synthetic_small, "--out", out, "--predictor", "sensor", "--max-frames",
                      12, "--no-progress"]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    logged = [r for r in caplog.records if r.levelno >= 20]  # INFO and above
    # No per-frame event, per-scheme dict or figure line reaches the console.
    assert not [r.getMessage() for r in logged if r.name in ("slam.pipeline", "slam.backend",
                                                              "slam.plotting")]
    assert not [r for r in logged if "prediction cache" in r.getMessage()]
    assert len(logged) <= 4, [r.getMessage() for r in logged]
    assert len(printed) <= 20, printed
    assert printed[-2].startswith("Best by ATE in this run: `")
    assert printed[-1].startswith(f"written: {out}/: <scheme>/trajectory.txt, ")
    assert "**0**" not in "\n".join(printed)  # 0 lost frames for every scheme: not bold
    line = main_slam.written_line(out, {"sensor": {"map_points": 5}}, plots=False,
                                  rerun=str(rrd))
    assert "<scheme>/map.ply (open with Open3D, MeshLab or CloudCompare)" in line
    assert line.endswith(f"; {rrd} (view with: rerun {rrd})")


def test_help_documents_the_scheme_sets_the_folder_policy_the_map_and_intrinsics():
    proc = subprocess.run([sys.executable, str(REPO / "run_tum.py"), "--help"],
                          capture_output=True, text=True, cwd=REPO, timeout=300,
                          env=dict(os.environ, COLUMNS="100"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    text = proc.stdout
    assert text.startswith("usage: run_tum.py ")
    for needle in ("standard (the default)", "all: every scheme the prediction supports",
                   "--force", "is refused", "stale lock", "open map.ply with Open3D",
                   "MeshLab or CloudCompare", "fx, fy, cx, cy, width, height",
                   "depth_scale", "slam.evaluation.evaluate"):
        assert needle in text, needle


@pytest.mark.parametrize("schemes", ["standard", "all"])
def test_scheme_set_names_pass_the_option_check(schemes):
    args = main_slam.parse_args(["--schemes", schemes])
    assert main_slam.check_options(args)[1] == schemes


def test_predictor_options_reach_the_predictor_typed_and_are_recorded(synthetic_small,
                                                                      tmp_path):
    out = tmp_path / "seed1"
    assert _main([synthetic_small, "--out", out, "--predictor", "trust3r", "--schemes",
                  "sensor_adaptive", "--predictor-option", "seed=1", "--max-frames", "3",
                  "--no-progress", "--no-plots"]) == 0
    header = json.loads((out / "results.json").read_text())
    assert header["predictor_options"] == {"conf_source": "none", "seed": 1}


@pytest.mark.parametrize("option, expected", [
    ("seed", "expected KEY=VALUE"),
    ("=3", "expected KEY=VALUE"),
    ("no such=1", "KEY must be an option name"),
    ("bogus=1", "unexpected keyword argument 'bogus'"),
    ("seed=x", "seed: must be an int >= 0"),
    ("seed=99", "no model 'trust3r_anchored_seed99'"),
])
def test_a_bad_predictor_option_is_one_error_line_and_no_output_folder(synthetic_small,
                                                                       tmp_path, capsys,
                                                                       option, expected):
    out = tmp_path / "out"
    assert _main([synthetic_small, "--out", out, "--predictor", "trust3r",
                  "--predictor-option", option, "--max-frames", "3", "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and expected in err[0], err
    assert not out.exists()


def test_an_npz_folder_given_twice_is_refused(synthetic_small, tmp_path, capsys):
    assert _main([synthetic_small, "--out", tmp_path / "o", "--predictor", "npz", "--npz-dir",
                  tmp_path, "--predictor-option", f"folder={tmp_path}", "--no-progress"]) == 1
    assert "folder is already set (by --npz-dir)" in capsys.readouterr().err
