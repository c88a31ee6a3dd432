"""``run_tum.py`` against hostile and careless input (issue 21): every case ends with exactly
one ``error:`` line and exit code 1 (130 / 143 for signals), and a case found by a cheap
check leaves no output folder (no ``DIR/.lock``) behind."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.conftest import catches_signal, poses_written

REPO = Path(__file__).resolve().parents[1]
FAST = ("--predictor", "sensor", "--max-frames", "5", "--no-progress")


def _main(argv) -> int:
    import run_tum

    try:
        return run_tum.main([str(a) for a in argv])
    except SystemExit as exc:  # argparse: the project's parser exits 1 after one line
        return exc.code


def _one_error_line(err: str, expected: str) -> str:
    assert "Traceback" not in err, err[-3000:]
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, err[-3000:]
    assert err.strip().splitlines()[-1] == errors[0], err[-3000:]
    assert expected in errors[0], errors[0]
    return errors[0]


CONFIGS = {  # config file text -> the rule named
    "dup.yaml": ("frontend:\n  tangent_sigma: 0.1\n  tangent_sigma: 99\n",
                 "dup.yaml line 3: duplicate key 'tangent_sigma' (first on line 2)"),
    "dup.json": ('{"loops": {"enabled": true, "enabled": false}}',
                 "dup.json line 1: duplicate key 'enabled'"),
    "list.yaml": ("[]\n", "list.yaml: expected a mapping of keys to values at the top level"),
    "zero.yaml": ("0\n", "zero.yaml: expected a mapping of keys to values at the top level"),
    "false.yaml": ("false\n", "false.yaml: expected a mapping of keys to values"),
    "digits.yaml": ("prefetch: " + "1" * 5000 + "\n",
                    "digits.yaml line 1: integer with 5000 characters is out of range"),
    "deep.yaml": ("frontend: " + "[" * 10**4 + "]" * 10**4 + "\n",
                  "deep.yaml line 1: nested more than 32 levels deep"),
    "keys.yaml": ("frontend:\n  scheme_options: {1: 0.1, sigma0: 0.1}\n",
                  "keys.yaml line 2: keys must be names (strings), got 1 (int)"),
    "parse.yaml": ("frontend:\n  levels: [1, 2\nloops: {}\n",
                   "parse.yaml line 3 column 6: cannot parse as YAML"),
    "option.yaml": ("frontend:\n  scheme_options: {sigma_flor: 0.1}\n",
                    "option.yaml: FrontendConfig.scheme_options: unknown option 'sigma_flor'"),
}
ABSURD_INTRINSICS = "fx: 50\nfy: 50\ncx: -1000000000.0\ncy: 119.5\nwidth: 320\nheight: 240\n"


@pytest.mark.parametrize("args, expected", [
    (("--predictor", "npz"), "--predictor npz needs --npz-dir"),
    (("--npz-dir", "{tmp}"), "--npz-dir needs --predictor npz (the predictor is 'sensor')"),
    (("--map", "--map-voxel", "1e300"), "--map-voxel must be in [0.001, 1] m"),
    (("--map", "--map-voxel", "1e-300"), "--map-voxel must be in [0.001, 1] m"),
    (("--map-voxel", "0.05"), "--map-voxel needs --map"),
    (("--max-frames", "x"), "argument --max-frames: invalid int value: 'x'; see "),
    (("--stride", "1" * 5000), "argument --stride: invalid int value"),
    (("--bogus",), "unrecognized arguments: --bogus"),
    (("--predictor", "bogus"), "unknown predictor 'bogus'; valid: "),
    (("--intrinsics", "{tmp}/cam.yaml"), "cx must lie in the image, [-0.5, width - 0.5]"),
    *[(("--config", f"{{tmp}}/{name}"), rule) for name, (_, rule) in CONFIGS.items()],
], ids=lambda v: v if isinstance(v, str) else " ".join(v)[:40])
def test_cheap_checks_fail_in_one_line_and_leave_no_output_folder(synthetic_small, tmp_path,
                                                                  capsys, args, expected):
    for name, (text, _) in CONFIGS.items():
        (tmp_path / name).write_text(text)
    (tmp_path / "cam.yaml").write_text(ABSURD_INTRINSICS)
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    fast = [a for a in FAST if a not in ("--predictor", "sensor")] if "--predictor" in args \
        else list(FAST)
    out = tmp_path / "out"
    assert _main([synthetic_small, "--out", out, *fast, *args]) == 1
    _one_error_line(capsys.readouterr().err, expected)
    assert not out.exists()  # neither DIR nor DIR/.lock


def test_a_huge_default_sequence_is_refused_before_generating(tmp_path, capsys):
    cache = tmp_path / "cache"
    assert _main(["--cache", cache, "--synthetic-frames", "1" * 30, "--out", tmp_path / "o",
                  *FAST]) == 1
    _one_error_line(capsys.readouterr().err, "--synthetic-frames must be in [1, 100000], got 111")
    assert not cache.exists() and not (tmp_path / "o").exists()


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_all_zero_depth_says_no_frame_had_valid_points(synthetic_small, tmp_path, capsys):
    seq = _copy(synthetic_small, tmp_path / "zero")
    for png in (seq / "depth").glob("*.png"):
        cv2.imwrite(str(png), np.zeros_like(cv2.imread(str(png), cv2.IMREAD_UNCHANGED)))
    assert _main([seq, "--out", tmp_path / "out", *FAST]) == 1
    _one_error_line(capsys.readouterr().err,
                    "error: zero: no frame had valid points to track on (each of the 5 frames "
                    "gave fewer than 150 valid points: empty or all-zero depth")


def test_a_full_disk_while_plotting_is_one_line_and_leaves_no_old_plots(synthetic_small,
                                                                        tmp_path, capsys,
                                                                        monkeypatch):
    from matplotlib.figure import Figure

    out = tmp_path / "out"
    out.mkdir()
    for old in ("schemes.png", "trajectories.png", "results.md"):  # a previous run's
        (out / old).write_text("old")

    def full(self, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Figure, "savefig", full)
    # --force: the previous run is removed first (without it the folder is refused).
    assert _main([synthetic_small, "--out", out, "--schemes", "sensor", "--force", *FAST]) == 1
    line = _one_error_line(capsys.readouterr().err, "No space left on device (ENOSPC)")
    assert line.startswith(f"error: cannot write {out}/trajectories.png: ")
    results = json.loads((out / "results.json").read_text())
    assert "ate_rmse" in results["schemes"]["sensor"]  # the new results ...
    assert not any(p.suffix == ".png" for p in out.iterdir())  # ... beside no old plot
    assert not any(p.name.endswith(".tmp") for p in out.iterdir())  # nor a temporary file


def test_scheme_options_apply_to_the_schemes_that_have_them_in_one_run(synthetic_small,
                                                                       tmp_path, capsys):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("frontend:\n  scheme_options: {sigma0: 0.02}\n")  # uniform's, not sensor's
    out = tmp_path / "out"
    assert _main([synthetic_small, "--out", out, "--schemes", "uniform,sensor", "--config", cfg,
                  *FAST]) == 0, capsys.readouterr().err[-3000:]
    results = json.loads((out / "results.json").read_text())
    assert set(results["schemes"]) == {"uniform", "sensor"}
    assert results["config"]["frontend"]["scheme_options"] == {"sigma0": 0.02}


def test_dot_inside_a_sequence_folder_names_the_output_after_the_folder(synthetic_small,
                                                                        tmp_path, capsys,
                                                                        monkeypatch):
    import run_tum

    seq = _copy(synthetic_small, tmp_path / "my_sequence")
    monkeypatch.setattr(run_tum, "REPO", tmp_path / "repo")
    monkeypatch.chdir(seq)
    assert _main([".", "--schemes", "sensor", *FAST]) == 0, capsys.readouterr().err[-3000:]
    # Named after the folder, the frames cut (--max-frames 5) and the predictor (sensor).
    results = json.loads((tmp_path / "repo" / "outputs" / "my_sequence_f0-5_sensor"
                          / "results.json").read_text())
    assert results["sequence"] == "my_sequence"


# ------------------------------------------------------------------ signals (subprocesses)


def _cmd(*args):
    return [sys.executable, str(REPO / "run_tum.py"), *map(str, args)]


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="needs Linux /proc")
def test_an_interrupt_while_python_is_importing_is_one_line_and_exit_130(synthetic_small,
                                                                         tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen(_cmd(synthetic_small, "--out", out, *FAST), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        # SIGTERM is caught from run_tum.py's first lines on (Python itself only catches
        # SIGINT): from then on an interrupt is ours, and the imports are still running.
        deadline = time.monotonic() + 60
        while not catches_signal(proc.pid, signal.SIGTERM) and time.monotonic() < deadline:
            time.sleep(0.001)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err[-3000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("interrupted"), err[-3000:]
    assert not (out / "results.json").exists()


@pytest.mark.parametrize("first, then, code", [(signal.SIGINT, signal.SIGTERM, 130),
                                               (signal.SIGTERM, signal.SIGINT, 143)])
def test_a_second_signal_is_ignored_until_the_run_has_exited(synthetic_small, tmp_path, first,
                                                            then, code):
    out = tmp_path / "out"
    proc = subprocess.Popen(
        _cmd(synthetic_small, "--predictor", "sensor", "--schemes", "uniform,sensor",
             "--resolution", "640x480", "--out", out, "--no-progress"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
        env=dict(os.environ, OMP_NUM_THREADS="1"))
    try:
        deadline = time.monotonic() + 120
        while (poses_written(out / "uniform" / "trajectory.txt") < 3
               and proc.poll() is None and time.monotonic() < deadline):
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be interrupted"
        proc.send_signal(first)
        # Shortly after (once the first one is handled: pending signals run in number
        # order), more signals while it unwinds, until it has exited.
        time.sleep(0.02)
        t_end, sent = time.monotonic() + 5, 0
        while proc.poll() is None and time.monotonic() < t_end:
            try:
                os.kill(proc.pid, then)
                os.kill(proc.pid, first)
            except ProcessLookupError:
                break
            sent += 1
            time.sleep(0.002)
        assert sent >= 1, "the run exited before a second signal could be sent"
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    # Not killed by any of the later signals: the exit code of the first one handled (the
    # first sent, unless the main thread sat in one C call until the second came too).
    assert proc.returncode in (code, 128 + then), (proc.returncode, err[-3000:])
    assert "Traceback" not in err, err[-3000:]
    lines = [line for line in err.splitlines() if line.startswith("interrupted")]
    assert len(lines) == 1 and lines[0].startswith("interrupted after "), err[-3000:]
