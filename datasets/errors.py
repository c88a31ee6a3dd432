"""Exceptions of the project and of the ``datasets`` room.

``Trust3RError`` is the one base exception of the whole project (it lives here because
``datasets`` is the lowest layer and every room may import it without cycles). Each room
has one subclass: ``DatasetError`` here, ``UncertaintyError`` in ``uncertainty.errors``,
``SlamError`` in ``slam.errors``. The CLIs catch ``Trust3RError``, print one line and
exit 1 (``datasets.cli.run_cli``); any other exception keeps its traceback.
"""

from __future__ import annotations


class Trust3RError(Exception):
    """Base class of every error the project raises on purpose."""


class DatasetError(Trust3RError):
    """Bad or missing dataset input. Messages name the file, line or field and the rule."""


class DatasetFileNotFoundError(DatasetError, FileNotFoundError):
    """A required file or folder of a sequence does not exist."""


class ParseError(DatasetError):
    """A line of a list or trajectory file does not follow its format."""

    def __init__(self, path, line_no: int | None, message: str):
        self.path = str(path)
        self.line_no = line_no
        where = f"{self.path} line {line_no}" if line_no is not None else self.path
        super().__init__(f"{where}: {message}")


class TimestampError(DatasetError):
    """Timestamps are unsorted, duplicated or non-finite."""


class AssociationError(DatasetError):
    """No rgb/depth (or estimate/ground-truth) pairs fall within the tolerance."""


class ImageError(DatasetError):
    """An image is unreadable, corrupt, of the wrong size, channels or dtype."""


class CalibrationError(DatasetError):
    """Camera intrinsics or an override file are invalid."""


class TrainingDataError(DatasetError):
    """Training frames are unusable: a folder that is not a synthetic sequence, a frame
    without ground truth, a bad real-range spec, a crop larger than the frame."""
