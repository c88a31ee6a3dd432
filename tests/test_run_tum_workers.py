"""``run_tum.py`` with the schemes stepped in worker processes (``PipelineConfig.workers``,
``slam.parallel``): SIGINT / SIGTERM stop the run and its workers cleanly, every partial
trajectory stays on disk with the reported frame count, and no worker process or shared
memory is left behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from datasets.tum import read_trajectory
from tests.conftest import poses_written

REPO = Path(__file__).resolve().parents[1]
MARKER = "TRUST3R_WORKERS_TEST"


def _processes_with(marker: str, command: str = "") -> list[int]:
    """Pids of live processes whose environment holds ``MARKER=marker`` (and whose command
    line contains ``command``)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            env = (entry / "environ").read_bytes()
        except OSError:
            continue
        if f"{MARKER}={marker}".encode() not in env.split(b"\0"):
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if command.encode() in cmdline:
            found.append(int(entry.name))
    return found


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to find the workers")
@pytest.mark.parametrize("signum, code, group", [
    (signal.SIGINT, 130, False), (signal.SIGTERM, 143, False),
    (signal.SIGINT, 130, True),  # Ctrl-C in a terminal: the whole process group gets it
])
def test_an_interrupt_stops_the_workers_and_keeps_every_partial_trajectory(
        synthetic_small, tmp_path, signum, code, group):
    out = tmp_path / "out"
    config = tmp_path / "workers.yaml"
    config.write_text("workers: 2\n")
    marker = uuid.uuid4().hex
    proc = subprocess.Popen(
        [sys.executable, str(REPO / "run_tum.py"), str(synthetic_small), "--predictor",
         "sensor", "--schemes", "uniform,sensor", "--resolution", "640x480", "--out", str(out),
         "--config", str(config), "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
        env=dict(os.environ, OMP_NUM_THREADS="1", **{MARKER: marker}), start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while (poses_written(out / "uniform" / "trajectory.txt") < 3
               and proc.poll() is None and time.monotonic() < deadline):
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be interrupted"
        assert len(_processes_with(marker, "spawn_main")) == 2  # the two workers
        if group:
            os.killpg(proc.pid, signum)
        else:
            proc.send_signal(signum)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == code, stderr[-3000:]
    assert "Traceback" not in stderr, stderr[-3000:]
    assert "leaked" not in stderr, stderr[-3000:]  # the resource tracker's shared-memory warning
    lines = [line for line in stderr.splitlines() if line.startswith("interrupted after")]
    assert len(lines) == 1, stderr[-3000:]
    assert f"partial trajectories in {out}/<scheme>/trajectory.txt for uniform,sensor" in lines[0]
    frames = int(lines[0].split("interrupted after ")[1].split()[0])
    assert frames >= 2
    for scheme in ("uniform", "sensor"):
        t, T = read_trajectory(out / scheme / "trajectory.txt")
        assert abs(len(t) - frames) <= 1  # strict lockstep: no worker runs ahead
        assert T.shape == (len(t), 4, 4)
    assert "ATE" not in stdout
    deadline = time.monotonic() + 10
    while _processes_with(marker) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _processes_with(marker), "worker processes outlived the run"  # or the tracker
