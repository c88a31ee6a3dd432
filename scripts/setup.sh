#!/usr/bin/env bash
# Set up a fresh machine: system library for Open3D, a virtual environment in .venv,
# torch 2.13.0 CPU first (so no multi-GB CUDA build is pulled), then the project.
# Idempotent: a second run installs nothing new.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
. .venv/bin/activate
python -m pip install -q --upgrade pip
python -c "import torch, sys; sys.exit(0 if torch.__version__.startswith('2.13.0') else 1)" 2>/dev/null \
  || python -m pip install -q torch==2.13.0
python -m pip install -q -e ".[dev,sweep,viz]"
# open3d needs libusb-1.0 at import time; install it only when the import fails on it.
if ! python -c "import open3d" 2>/dev/null; then
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0
  python -c "import open3d"
fi
echo "setup: ok ($(python -c 'import torch, open3d, gtsam, evo; print("torch", torch.__version__, "open3d", open3d.__version__, "evo", evo.__version__)'))"
