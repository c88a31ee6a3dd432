"""A non-editable install has working console scripts: the wheel built from a copy of the
sources (offline, ``pip wheel --no-deps --no-build-isolation``, a few seconds) declares
every ``[project.scripts]`` entry, each resolves to a callable here, and the wheel holds
every module of the packages plus the shipped checkpoints (and no tests or benchmarks).
(A clean virtual environment with ``pip install .`` is checked by hand: it needs the
dependencies from an index.)"""

from __future__ import annotations

import configparser
import importlib
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from trust3r_cli.scripts import COMMANDS

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    tomllib = pytest.importorskip("tomli")

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("datasets", "uncertainty", "slam", "trust3r_cli")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> zipfile.ZipFile:
    pytest.importorskip("setuptools", minversion="77")
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    for package in PACKAGES:
        shutil.copytree(REPO / package, src / package,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                           "--no-build-isolation", "--no-index", "-q", "-w", str(root / "dist"),
                           str(src)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (path,) = (root / "dist").glob("trust3r_slam-*.whl")
    with zipfile.ZipFile(path) as z:
        yield z


def _scripts() -> dict[str, str]:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


def test_every_console_script_is_in_the_wheel_and_resolves(wheel):
    (entry,) = [n for n in wheel.namelist() if n.endswith(".dist-info/entry_points.txt")]
    parser = configparser.ConfigParser()
    parser.read_string(wheel.read(entry).decode())
    declared = dict(parser["console_scripts"])
    assert declared == _scripts()
    assert {"trust3r-slam", "trust3r-sweep", "trust3r-compare", "trust3r-train", "trust3r-uq",
            "trust3r-fetch"} <= set(declared)
    for name, target in declared.items():
        module, _, function = target.partition(":")
        assert f"{module.replace('.', '/')}.py" in wheel.namelist(), name
        assert callable(getattr(importlib.import_module(module), function)), name


def test_the_wheel_holds_every_module_and_the_checkpoints_and_nothing_else(wheel):
    names = set(wheel.namelist())
    for package in PACKAGES:
        for path in (REPO / package).rglob("*.py"):
            if "__pycache__" not in path.parts:
                assert path.relative_to(REPO).as_posix() in names, path
    assert "uncertainty/checkpoints/manifest.json" in names
    assert any(n.startswith("uncertainty/checkpoints/") and n.endswith(".pt") for n in names)
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == set(PACKAGES)  # no tests, benchmarks, run_tum.py or cache


@pytest.mark.parametrize("name", sorted(_scripts()))
def test_each_console_script_shows_its_help_in_process(name, capsys):
    module, _, function = _scripts()[name].partition(":")
    assert module == "trust3r_cli.scripts"
    main = importlib.import_module(f"trust3r_cli.{COMMANDS[function]}").main
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: {name} ")
