"""Errors of the ``uncertainty`` room (numpy only)."""

from __future__ import annotations

from datasets.errors import Trust3RError


class UncertaintyError(Trust3RError, ValueError):
    """Invalid uncertainty input: a violated constraint, a bad shape, an unknown name.

    Subclasses ``ValueError`` so numpy-style callers can catch it generically.
    """


class UnknownNameError(UncertaintyError, KeyError):
    """An unknown scheme/predictor/readout name; the message lists the valid names."""

    def __init__(self, kind: str, name: str, valid):
        self.kind, self.name, self.valid = kind, name, sorted(valid)
        msg = f"unknown {kind} {name!r}; valid: {', '.join(self.valid)}"
        super().__init__(msg)
        self.args = (msg,)

    def __str__(self) -> str:  # KeyError would otherwise repr() the message
        return self.args[0]
