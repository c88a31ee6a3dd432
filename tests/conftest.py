"""Shared fixtures. Real TUM data is found through one setting, ``TRUST3R_DATA``
(default ``../shared/data`` next to the repository); tests that need it skip with the
reason when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA_ENV = "TRUST3R_DATA"


def shared_data_root() -> Path:
    return Path(os.environ.get(DATA_ENV, str(REPO.parent / "shared" / "data"))).resolve()


@pytest.fixture(scope="session")
def data_root() -> Path:
    root = shared_data_root()
    if not (root / "tum").is_dir():
        pytest.skip(f"real TUM data not found at {root} (set {DATA_ENV} to its folder)")
    return root


@pytest.fixture(scope="session")
def rpy_dir(data_root) -> Path:
    path = data_root / "tum" / "rgbd_dataset_freiburg1_rpy_first200"
    if not path.is_dir():
        pytest.skip(f"fr1_rpy subset not found at {path} (set {DATA_ENV})")
    return path


@pytest.fixture(scope="session")
def synthetic_small(tmp_path_factory) -> Path:
    """A 40-frame synthetic TUM folder at 320x240 with the Kinect noise model (seed 21)."""
    from datasets.synthetic import SyntheticConfig, generate_sequence

    out = tmp_path_factory.mktemp("synthetic") / "seq"
    generate_sequence(out, frames=40, seed=21, config=SyntheticConfig(width=320, height=240))
    return out


@pytest.fixture(scope="session")
def synthetic_clean(tmp_path_factory) -> Path:
    """A 12-frame synthetic TUM folder at 320x240 whose depth is the ground truth (seed 5)."""
    from datasets.synthetic import SyntheticConfig, generate_sequence

    out = tmp_path_factory.mktemp("synthetic_clean") / "seq"
    generate_sequence(out, frames=12, seed=5,
                      config=SyntheticConfig(width=320, height=240, sensor_noise=False))
    return out


@pytest.fixture(scope="session")
def seven_scenes_dir() -> Path:
    """The shared 7-Scenes redkitchen frames (training range 0-699, held out 700-999)."""
    path = shared_data_root() / "7scenes" / "redkitchen_first1000"
    if not path.is_dir():
        pytest.skip(f"7-Scenes redkitchen frames not found at {path} (set {DATA_ENV})")
    return path


# ------------------------------------------------------------- helpers of subprocess tests


def poses_written(path: Path) -> int:
    """Poses in a TUM trajectory file being written (0 while it does not exist yet)."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        return 0
    return sum(1 for line in text.splitlines() if line.strip() and not line.startswith("#"))


def catches_signal(pid: int, signum: int) -> bool:
    """Whether process ``pid`` has a handler for ``signum`` (Linux: /proc/PID/status SigCgt;
    False once the process is gone)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    mask = next(int(line.split()[1], 16) for line in status.splitlines()
                if line.startswith("SigCgt:"))
    return bool(mask >> (signum - 1) & 1)
