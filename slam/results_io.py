"""Atomic writes of results (JSON, text, figures).

A reader never sees a half-written file: the content goes to a temporary file in the
same directory (same filesystem, so the rename is atomic), is flushed and fsync'ed, and
then replaces the target with ``os.replace``. On any error the temporary file is removed
and an existing target is left untouched.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np

from datasets.atomic_file import FILE_MODE

logger = logging.getLogger(__name__)


@contextmanager
def atomic_output(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """Open a temporary file next to ``path``; on clean exit it atomically becomes ``path``.

    Args:
        path: target file; its parent directory must exist.
        mode: "w" (text, UTF-8) or "wb" (binary).

    Yields:
        The open temporary file. If the body raises, the temporary file is deleted and
        ``path`` keeps its previous content (or stays absent); an ``OSError`` that names no
        file (ENOSPC while writing) is raised again naming ``path``.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"cannot write {path}: directory {path.parent} does not exist")
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.fchmod(fd, FILE_MODE)  # mkstemp makes 0600; outputs honour the umask
    try:
        encoding = None if "b" in mode else "utf-8"
        with os.fdopen(fd, mode, encoding=encoding) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp_name, path)
    except BaseException as exc:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError) and exc.filename is None and exc.errno is not None:
            # A write into the open file (a full disk) names no file: name the target, so
            # that the one-line error says which output could not be written.
            raise OSError(exc.errno, exc.strerror, str(path)) from exc
        raise
    _fsync_directory(path.parent)
    logger.debug("wrote %s", path)


def _fsync_directory(directory: Path) -> None:
    # Makes the rename itself durable on POSIX; directories cannot be opened on Windows.
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serialisable")


def write_json_atomic(path: str | os.PathLike, obj: Any, *, indent: int = 2) -> Path:
    """Write ``obj`` as strict JSON (NaN/inf rejected) atomically; returns the path.

    numpy scalars and arrays are converted to Python numbers and lists. A value that is
    not JSON-safe raises (``TypeError`` or ``ValueError``) before ``path`` is touched.
    """
    # Serialise first so that a bad value never leaves even a temporary file behind.
    text = json.dumps(obj, indent=indent, allow_nan=False, default=_json_default) + "\n"
    return write_text_atomic(path, text)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically; returns the path."""
    if not isinstance(text, str):
        raise TypeError(f"text must be str, got {type(text).__name__}")
    with atomic_output(path, "w") as f:
        f.write(text)
    return Path(path)
