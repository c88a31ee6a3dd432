"""The one error wrapper of the project's command lines (STYLE.md 6 and 14, after evo).

Every entry point (``python -m uncertainty.training``, ``uncertainty.uq_eval``,
``slam.sweep``, ``run_tum.py``, the ``benchmarks`` scripts) runs its work through
``run_cli``: the project's own errors (``Trust3RError``) become one ``error: <message>``
line on stderr and exit code 1; Ctrl-C (``KeyboardInterrupt``) becomes one line and exit
code 128 + signal number (130 for SIGINT); any other exception keeps its traceback.

It lives in ``datasets``, the lowest layer, so every room can import it without a cycle.
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable, Sequence
from typing import TextIO

from datasets.errors import Trust3RError

#: Exit code of a ``Trust3RError``.
ERROR_EXIT = 1

MainFn = Callable[[Sequence[str] | None], "int | None"]


def interrupt_exit_code(exc: KeyboardInterrupt) -> int:
    """128 + the signal number: the exception's ``signum`` attribute where it has one (an
    interrupt raised from a SIGTERM handler), else SIGINT's (130, a plain Ctrl-C)."""
    return 128 + int(getattr(exc, "signum", signal.SIGINT))


def run_cli(main_fn: MainFn, argv: Sequence[str] | None = None, *,
            interrupted: Callable[[KeyboardInterrupt], str] | None = None,
            stderr: TextIO | None = None) -> int:
    """Run ``main_fn(argv)`` and return its exit code, turning the project's errors into
    one line.

    Args:
        main_fn: the command's body; returns an exit code (None counts as 0). argparse's
            ``SystemExit`` (``--help``, bad flags) passes through untouched.
        argv: the arguments, passed on as they are (None: ``sys.argv[1:]`` for argparse).
        interrupted: builds the line printed on ``KeyboardInterrupt`` (e.g. what finished
            and where it was written); default ``"interrupted"``.
        stderr: stream of the one-line messages (default: ``sys.stderr`` at call time).

    Returns:
        ``main_fn``'s code; ``ERROR_EXIT`` (1) after a ``Trust3RError``, printed as
        ``error: <message>``; ``interrupt_exit_code`` (130 for Ctrl-C) after a
        ``KeyboardInterrupt``.

    Example::

        def main(argv=None) -> int:
            return run_cli(_main, argv)
    """
    try:
        code = main_fn(argv)
    except Trust3RError as exc:
        print(f"error: {exc}", file=stderr or sys.stderr)
        return ERROR_EXIT
    except KeyboardInterrupt as exc:
        print(interrupted(exc) if interrupted is not None else "interrupted",
              file=stderr or sys.stderr)
        return interrupt_exit_code(exc)
    return 0 if code is None else int(code)
