#!/usr/bin/env bash
# The test command: installs offripp with its test extras into .venv and ROS 1 (apt), checks the installed
# wheel, runs the whole suite, then the numerics-sensitive tests (marker "numerics": the
# networks, OffRIPP losses, GP, PPO resume, dataset rebuilds) again under PyTorch's portable
# and AVX2 CPU kernels, so a machine with AVX-512 also sees what the others compute.
# Usage: bash scripts/test.sh [extra pytest arguments for the full run]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
# ROS 1 for tests/test_ros.py (apt, idempotent; about 26 s when nothing is installed yet). Under CI
# a failed install fails the run; elsewhere (no apt, no root) the ROS tests skip with the reason.
if ! bash scripts/install_ros.sh; then
  if [ -n "${CI:-}" ]; then exit 1; fi
  echo "== ROS 1 not installed: tests/test_ros.py will skip"
fi
bash scripts/check_wheel.sh
.venv/bin/python -m pytest "$@"
# Only the files that hold numerics tests are collected (tests/conftest.py lists them).
NUMERICS_FILES=$(cd tests && ../.venv/bin/python -c "from conftest import NUMERICS_TESTS; print(' '.join('tests/' + f for f in NUMERICS_TESTS))")
for capability in default avx2; do
  echo "== numerics-sensitive tests under ATEN_CPU_CAPABILITY=$capability"
  # shellcheck disable=SC2086
  ATEN_CPU_CAPABILITY=$capability .venv/bin/python -m pytest -m numerics -q -p no:cacheprovider $NUMERICS_FILES
done
