#!/usr/bin/env bash
# Download, here, the wheels that the GPU image lacks (it has torch, numpy, scipy, matplotlib,
# pillow, tqdm, threadpoolctl and pytest, but not gymnasium), for its Python 3.12, into .whl/
# (ignored by git), for `benchmarks/device_check.sh` with carry [".whl"].
set -euo pipefail
cd "$(dirname "$0")/.."
rm -rf .whl && mkdir .whl
python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    -d .whl "gymnasium==1.4.0" "farama-notifications==0.0.6" "cloudpickle==3.1.3"
ls -l .whl
