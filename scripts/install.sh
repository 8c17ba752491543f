#!/usr/bin/env bash
# Creates .venv (if missing) and installs offripp with its test extras into it.
# Usage: bash scripts/install.sh   (idempotent; safe to re-run)
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
# PyTorch (needed from the network/offline-RL milestones on) must be the pinned CPU build:
# a looser requirement would pull a multi-GB CUDA build. Install it first when it is used.
if grep -q '"torch' pyproject.toml; then
  .venv/bin/pip install --quiet --disable-pip-version-check "torch==2.13.0"
fi
.venv/bin/pip install --quiet --disable-pip-version-check -e ".[dev]"
