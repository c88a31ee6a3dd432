"""Atomic text files: a file the project writes appears complete or not at all.

``atomic_write_text(path, text)`` writes to a temporary file in the target's folder, fsyncs
it and ``os.replace``s the target; on any error the temporary file is removed and an
``OSError`` names the target. Standard library only, so light command lines (``trust3r-fetch``)
can use it without importing numpy or OpenCV.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _process_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: Mode of the files the project writes: ``0o666`` less the process umask (read at import),
#: as ``open()`` would give them. ``tempfile.mkstemp`` creates 0600 files, so atomic writers
#: set this mode on their temporary file before it replaces the target.
FILE_MODE = 0o666 & ~_process_umask()


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8, ``\\n`` line ends) to ``path`` atomically; parent folders are
    created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.fchmod(fd, FILE_MODE)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.filename is None and exc.errno is not None:
            raise OSError(exc.errno, exc.strerror, str(path)) from exc  # name the target
        raise
