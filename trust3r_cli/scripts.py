"""The console scripts' entry points (``pyproject.toml``): light functions that import their
command's module only once an interrupt can no longer end in a traceback.

``trust3r-train`` and ``trust3r-uq`` import torch at module level (2-4 s); an entry point
naming ``trust3r_cli.main_train:script`` would import it before any of the project's code
runs, so a Ctrl-C in that window printed a ``KeyboardInterrupt`` traceback. Here SIGINT /
SIGTERM end the process with one line and exit code 128 + signal until the command's module
is imported; then SIGINT is Python's ``KeyboardInterrupt`` again (each command's ``run_cli``
turns it into one line, and what runs before ``run_cli`` is caught here) and SIGTERM is
restored to what it was. ``trust3r-slam`` keeps its own handlers (``main_slam.script``: a
second signal is ignored until the run has exited).

This module imports nothing from the project at import time.
"""

from __future__ import annotations

import importlib
import os
import signal
import sys

#: Exit code after a Ctrl-C outside ``run_cli`` (128 + SIGINT, the shell's convention).
INTERRUPT_EXIT = 128 + signal.SIGINT
#: Each entry point's command module in this package (``<module>.main(argv=None) -> int``).
COMMANDS = {"slam": "main_slam", "sweep": "main_sweep", "compare": "main_compare",
            "train": "main_train", "uq": "main_uq", "fetch": "main_fetch",
            "synthetic": "main_synthetic"}


def _exit_interrupted(signum, frame):  # pragma: no cover - runs in a subprocess
    """SIGINT / SIGTERM before the command's own handlers are in place (Python still
    importing numpy, torch, ...): one line and exit 128 + signal, never a
    ``KeyboardInterrupt`` traceback; nothing has been written yet."""
    os.write(2, b"interrupted before the run started\n")
    os._exit(128 + signum)


def install_early_handlers() -> None:
    """SIGINT / SIGTERM end the process with one line until the command's own handlers are
    in place (called first, before the heavy imports)."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, _exit_interrupted)


def run_command(module: str) -> None:
    """Import ``trust3r_cli.<module>`` under the early handlers, then run its ``main()`` and
    exit with its code; a ``KeyboardInterrupt`` that reaches here is one line and 130."""
    previous_term = signal.getsignal(signal.SIGTERM)
    install_early_handlers()
    main = importlib.import_module(f"trust3r_cli.{module}").main
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, previous_term)
    try:
        code = main()
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        code = INTERRUPT_EXIT
    sys.exit(code)


def slam() -> None:
    """``trust3r-slam`` (``python run_tum.py``)."""
    install_early_handlers()
    importlib.import_module(f"trust3r_cli.{COMMANDS['slam']}").script()


def sweep() -> None:
    """``trust3r-sweep`` (``python -m slam.sweep``)."""
    run_command(COMMANDS["sweep"])


def compare() -> None:
    """``trust3r-compare`` (``python benchmarks/compare_schemes.py``)."""
    run_command(COMMANDS["compare"])


def train() -> None:
    """``trust3r-train`` (``python -m uncertainty.training``)."""
    run_command(COMMANDS["train"])


def uq() -> None:
    """``trust3r-uq`` (``python -m uncertainty.uq_eval``)."""
    run_command(COMMANDS["uq"])


def fetch() -> None:
    """``trust3r-fetch`` (``python -m datasets.fetch``)."""
    run_command(COMMANDS["fetch"])


def synthetic() -> None:
    """``trust3r-synthetic`` (``python -m datasets.synthetic``)."""
    run_command(COMMANDS["synthetic"])
