#!/usr/bin/env bash
# Creates .venv (if missing) and installs offripp with its test extras into it.
# Usage: bash scripts/install.sh   (idempotent; safe to re-run)
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
# PyTorch first, pinned: the CPU build torch==2.13.0 (a looser requirement would pull a
# multi-GB CUDA build); pyproject.toml's loose "torch>=2.1" is then already satisfied.
.venv/bin/pip install --quiet --disable-pip-version-check "torch==2.13.0"
.venv/bin/pip install --quiet --disable-pip-version-check -e ".[dev]"
