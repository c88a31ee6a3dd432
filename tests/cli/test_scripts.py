"""The console scripts' entry points (``trust3r_cli.scripts``): a Ctrl-C while a command is
still importing torch is one line and exit code 130, never a ``KeyboardInterrupt``
traceback; after the imports the command runs as its ``main`` does."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import catches_signal
from trust3r_cli import scripts

REPO = Path(__file__).resolve().parents[2]


def _entry(function: str, *argv: str) -> list[str]:
    """The command line of a console script as the installed wrapper runs it."""
    code = (f"import sys; sys.argv = {[f'trust3r-{function}', *argv]!r}; "
            f"from trust3r_cli.scripts import {function}; {function}()")
    return [sys.executable, "-c", code]


def test_every_entry_point_names_an_existing_command_module():
    for function, module in scripts.COMMANDS.items():
        assert callable(getattr(scripts, function)), function
        assert (REPO / "trust3r_cli" / f"{module}.py").is_file(), module


def test_the_entry_module_imports_nothing_of_the_project():
    code = ("import sys; import trust3r_cli.scripts; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "{'datasets', 'slam', 'uncertainty', 'torch', 'numpy'}))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="needs Linux /proc")
@pytest.mark.parametrize("function", ["train", "uq"])
def test_an_interrupt_while_torch_is_importing_is_one_line_and_exit_130(function):
    proc = subprocess.Popen(_entry(function, "--help"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        # SIGTERM is caught once the early handlers are in place (Python itself only
        # catches SIGINT); torch's import (seconds) is still running then.
        deadline = time.monotonic() + 60
        while (proc.poll() is None and not catches_signal(proc.pid, signal.SIGTERM)
               and time.monotonic() < deadline):
            time.sleep(0.001)
        assert proc.poll() is None, "the command ended before it could be interrupted"
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    if proc.returncode == 0:  # the signal came after the imports and --help had finished
        assert out.startswith(f"usage: trust3r-{function} ")
        return
    assert proc.returncode == 130, err[-3000:]
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("interrupted"), err[-3000:]


@pytest.mark.parametrize("function", sorted(scripts.COMMANDS))
def test_each_entry_point_runs_its_command(function):
    proc = subprocess.run(_entry(function, "--help"), cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith(f"usage: trust3r-{function} ")
    proc = subprocess.run(_entry(function, "--no-such-flag"), cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
