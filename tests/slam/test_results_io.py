"""Atomic writers honour the process umask (tempfile.mkstemp alone would give 0600)."""

from __future__ import annotations

import os
import stat
import subprocess
import sys


def test_written_files_get_the_umask_mode(tmp_path):
    # A fresh interpreter with a known umask: the mode is read at import.
    code = (
        "import os, sys; os.umask(0o027)\n"
        "import numpy as np\n"
        "from pathlib import Path\n"
        "from slam.results_io import write_json_atomic, write_text_atomic\n"
        "from datasets.tum import write_trajectory\n"
        "d = Path(sys.argv[1])\n"
        "write_json_atomic(d / 'r.json', {'a': 1})\n"
        "write_text_atomic(d / 'r.md', 'x')\n"
        "write_trajectory(d / 't.txt', np.zeros(1), np.eye(4)[None])\n"
    )
    subprocess.run([sys.executable, "-c", code, str(tmp_path)], check=True)
    for name in ("r.json", "r.md", "t.txt"):
        mode = stat.S_IMODE(os.stat(tmp_path / name).st_mode)
        assert mode == 0o640, (name, oct(mode))


def test_file_mode_is_666_less_the_umask():
    from datasets.atomic_file import FILE_MODE

    mask = os.umask(0o022)
    os.umask(mask)
    assert FILE_MODE == 0o666 & ~mask
