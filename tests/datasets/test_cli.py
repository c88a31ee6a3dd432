"""Tests of datasets/cli.py: the one error wrapper of the command lines."""

from __future__ import annotations

import io
import signal

import pytest

from datasets.cli import ERROR_EXIT, interrupt_exit_code, run_cli
from datasets.errors import ParseError, Trust3RError


class _Signalled(KeyboardInterrupt):
    """Like run_tum's ``Interrupted``: a KeyboardInterrupt carrying its signal number."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise(exc: BaseException):
    def main(argv):
        raise exc

    return main


def test_the_main_functions_code_and_argv_pass_through():
    seen = []

    def main(argv):
        seen.append(argv)
        return 3

    assert run_cli(main, ["--x", "1"]) == 3 and seen == [["--x", "1"]]
    assert run_cli(lambda argv: None, []) == 0


def test_a_project_error_becomes_one_line_and_exit_1():
    err = io.StringIO()
    code = run_cli(_raise(ParseError("rgb.txt", 17, "expected 'timestamp filename'")), [],
                   stderr=err)
    assert code == ERROR_EXIT == 1
    assert err.getvalue() == "error: rgb.txt line 17: expected 'timestamp filename'\n"


def test_the_default_stream_is_stderr(capsys):
    assert run_cli(_raise(Trust3RError("bad")), None) == 1
    captured = capsys.readouterr()
    assert captured.err == "error: bad\n" and captured.out == ""


def test_interrupts_exit_128_plus_the_signal():
    err = io.StringIO()
    assert run_cli(_raise(KeyboardInterrupt()), [], stderr=err) == 130
    assert err.getvalue() == "interrupted\n"
    err = io.StringIO()
    code = run_cli(_raise(_Signalled(signal.SIGTERM)), [], stderr=err,
                   interrupted=lambda exc: f"stopped by {exc}; partial output in DIR")
    assert code == 128 + signal.SIGTERM == interrupt_exit_code(_Signalled(signal.SIGTERM))
    assert err.getvalue() == "stopped by SIGTERM; partial output in DIR\n"


def test_other_exceptions_and_argparse_exits_keep_their_behaviour():
    with pytest.raises(ZeroDivisionError):
        run_cli(lambda argv: 1 / 0, [])
    with pytest.raises(SystemExit) as info:
        run_cli(_raise(SystemExit(2)), ["--bad"])
    assert info.value.code == 2
