"""``run_tum.py``'s command line as a user meets it (subprocesses): bad options and output
folders are one line ``error: ...`` and exit code 1 before any work, a folder in use by
another run is refused, and SIGINT / SIGTERM stop a run cleanly with its partial trajectory."""

from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from datasets.tum import read_trajectory
from tests.conftest import poses_written

REPO = Path(__file__).resolve().parents[1]
FAST = ("--predictor", "sensor", "--max-frames", 5, "--no-progress")


def _cmd(*args):
    return [sys.executable, str(REPO / "run_tum.py"), *map(str, args)]


def _run(*args):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run(_cmd(*args), capture_output=True, text=True, cwd=REPO, timeout=300,
                          env=env)


def _one_error_line(proc, expected: str) -> str:
    assert proc.returncode == 1, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, proc.stderr[-2000:]
    assert proc.stderr.strip().splitlines()[-1] == errors[0]
    assert expected in errors[0], errors[0]
    return errors[0]


def _no_work_done(proc, out: Path):
    assert "frames at" not in proc.stderr  # the run's "N frames at WxH" line: no tracking
    assert not (out / "results.json").exists()
    assert not (out / "config.yaml").exists()


@pytest.mark.parametrize(
    "args, expected",
    [
        (("--max-frames", 0), "--max-frames must be >= 1, got 0"),
        (("--max-frames", -3), "--max-frames must be >= 1, got -3"),
        (("--stride", 0), "--stride must be >= 1, got 0"),
        (("--first-frame", -1), "--first-frame must be >= 0, got -1"),
        (("--schemes", ","), "--schemes: no scheme named in ','; valid: "),
        (("--schemes", ""), "--schemes: no scheme named"),
        (("--schemes", "sensor,uniform,sensor"), "scheme 'sensor' is named twice"),
        (("--schemes", "uniform,bogus"), "unknown weighting scheme 'bogus'; valid: "),
        (("--resolution", "320by240"), "--resolution: expected WxH"),
        (("--resolution", "320x240x3"), "--resolution: expected WxH"),
        (("--resolution", "320.5x240"), "--resolution: expected WxH"),
        (("--resolution", "0x240"), "width and height must be positive"),
        (("--resolution=-320x240",), "width and height must be positive"),
        (("--resolution", "320x-240"), "width and height must be positive"),
        (("--resolution", "320x16"), "320x16 is too small to track; each side must be at "
                                     "least 32 px"),
        (("--resolution", "8000x240"), "8000x240 is too large; each side must be at most "
                                       "4096 px"),
    ],
)
def test_bad_options_are_one_error_line_before_any_work(synthetic_small, tmp_path, args,
                                                        expected):
    out = tmp_path / "o"
    proc = _run(synthetic_small, "--out", out, *FAST, *args)
    _one_error_line(proc, expected)
    _no_work_done(proc, out)
    assert not out.exists()  # options are checked before the output folder is created


def test_bad_options_fail_before_the_default_sequence_is_generated(tmp_path):
    cache = tmp_path / "cache"
    proc = _run("--cache", cache, "--synthetic-frames", 12, "--out", tmp_path / "o",
                "--schemes", "uniform,nope", *FAST)
    _one_error_line(proc, "unknown weighting scheme 'nope'")
    assert not cache.exists()


def test_out_that_is_a_file_is_an_error_before_work(synthetic_small, tmp_path):
    out = tmp_path / "results.txt"
    out.write_text("keep me\n")
    proc = _run(synthetic_small, "--out", out, *FAST)
    _one_error_line(proc, f"--out {out}: exists and is not a folder")
    assert out.read_text() == "keep me\n"
    assert "frames at" not in proc.stderr


def test_out_that_cannot_be_created_is_an_error_before_work(synthetic_small, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    out = blocker / "sub"
    proc = _run(synthetic_small, "--out", out, *FAST)
    _one_error_line(proc, f"--out {out}: cannot write there")
    assert "frames at" not in proc.stderr


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_out_is_an_error_before_work(synthetic_small, tmp_path):
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o555)
    try:
        proc = _run(synthetic_small, "--out", out, *FAST)
    finally:
        out.chmod(0o755)
    _one_error_line(proc, "cannot write there")
    _no_work_done(proc, out)


def test_a_folder_in_use_by_another_run_is_refused(synthetic_small, tmp_path):
    out = tmp_path / "busy"
    out.mkdir()
    with open(out / ".lock", "a+", encoding="utf-8") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        lock.seek(0)
        lock.truncate()
        lock.write(f"{os.getpid()}\n")
        lock.flush()
        proc = _run(synthetic_small, "--out", out, *FAST)
        _one_error_line(proc, f"error: {out} is in use by another run (pid {os.getpid()})")
        _no_work_done(proc, out)
    # Released: the same folder now runs, and its own lock is released at exit.
    proc = _run(synthetic_small, "--out", out, *FAST, "--schemes", "sensor")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (out / "results.json").is_file()
    with open(out / ".lock", "a+", encoding="utf-8") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)  # free again


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_an_interrupt_stops_cleanly_with_the_partial_trajectory(synthetic_small, tmp_path,
                                                                signum, code):
    out = tmp_path / "out"
    # 640x480 tracking of 40 frames per scheme: several seconds, time to interrupt.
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
        proc.send_signal(signum)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == code, stderr[-3000:]
    assert "Traceback" not in stderr, stderr[-3000:]
    lines = [line for line in stderr.splitlines() if line.startswith("interrupted after")]
    assert len(lines) == 1, stderr[-3000:]
    line = lines[0]
    # The schemes run in lockstep: every scheme's partial trajectory has the frames counted.
    assert " frames of schemes uniform,sensor " in line, line
    assert f"partial trajectories in {out}/<scheme>/trajectory.txt for uniform,sensor" in line
    frames = int(line.split("interrupted after ")[1].split()[0])
    assert frames >= 2  # 3 poses were in uniform's file; the count follows every scheme's step
    for scheme in ("uniform", "sensor"):
        t, T = read_trajectory(out / scheme / "trajectory.txt")
        assert abs(len(t) - frames) <= 1  # the signal may fall between a pose and its count
        assert T.shape == (len(t), 4, 4)
    assert "ATE" not in stdout  # no table: the run did not finish
    # The lock went with the process: the folder is free for the next run.
    with open(out / ".lock", "a+", encoding="utf-8") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)


def test_two_processes_generating_the_default_sequence_share_it(tmp_path):
    """The second generator waits for the first and reuses its sequence."""
    code = ("import sys; sys.path.insert(0, sys.argv[2]); import run_tum; "
            "print(run_tum.default_sequence(__import__('pathlib').Path(sys.argv[1]), 4, False))")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path), str(REPO)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-2000:]
    folders = {out.strip().splitlines()[-1] for out, _ in outs}
    assert len(folders) == 1
    folder = Path(folders.pop())
    assert (folder / ".complete").is_file()
    assert len((folder / "rgb.txt").read_text().split("\n")) >= 4
