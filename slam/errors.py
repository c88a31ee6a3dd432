"""Errors of the ``slam`` room."""

from __future__ import annotations

from datasets.errors import Trust3RError


class SlamError(Trust3RError):
    """Tracking, backend or evaluation failure the user can act on."""


class EvaluationError(SlamError):
    """Trajectories cannot be evaluated (no overlap in time, too few poses, ...)."""
