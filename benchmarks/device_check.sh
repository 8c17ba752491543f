#!/usr/bin/env bash
# The GPU checks and timings in one run, for a session that the `device` tool lends a GPU
# (a session gets about 15 minutes of device time in all; this script is sized for ~8).
#
#   here, once per checkout:   bash benchmarks/fetch_device_wheels.sh
#   then, with the device tool: run(command="bash benchmarks/device_check.sh", carry=[".whl"], timeout_s=560)
#
# What comes back in $OUT (at most 8 files, the tool's limit):
#   machine.txt          nvidia-smi, torch version, CPU count
#   tests.log            tests/test_cuda.py (GPU vs CPU, torchrun on NCCL, PPO on the GPU), nets, DDP
#   bench-train-*.json   `offripp bench train` on the GPU and, as the baseline in the same run, the CPU
#   bench-policy-*.json  `offripp bench policy` on the GPU and on the CPU
#   ppo-log.csv, ppo-last.pt
#                        the shipped expert's training state (models/light/ppo-fast) continued on the
#                        GPU for PPO_SECONDS (default 150) with 8 rollout workers: episodes per hour there
#
# Without a GPU it still runs (the CUDA tests skip, the cuda benchmarks fail clearly): use
# PYTHON=.venv/bin/python OUT=/tmp/x PPO_SECONDS=20 bash benchmarks/device_check.sh to try it here.
set -uo pipefail
PYTHON=${PYTHON:-python3}  # the GPU image's python3 has torch; here: PYTHON=.venv/bin/python
out=${OUT:-benchmarks/results/device-$(date +%F)}
mkdir -p "$out"
if compgen -G ".whl/*.whl" > /dev/null; then
    "$PYTHON" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl/*.whl \
        || { echo "installing the carried wheels failed" >&2; exit 1; }
    export PYTHONPATH="/tmp/site:$PWD"
else
    export PYTHONPATH="$PWD"
fi
export PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1
offripp() { "$PYTHON" -m offripp.cli "$@"; }
step() { echo "== $(date +%T) $*"; }

step machine
{ nvidia-smi; "$PYTHON" -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available(),
torch.cuda.get_device_name() if torch.cuda.is_available() else '')"; echo "cpus $(nproc --all)"; } > "$out/machine.txt" 2>&1
cat "$out/machine.txt"

step tests
"$PYTHON" -m pytest -q -p no:cacheprovider tests/test_cuda.py tests/test_nets.py tests/test_ddp.py > "$out/tests.log" 2>&1
tail -3 "$out/tests.log"

step bench train
offripp bench train --device cuda --nodes 400 --episodes 12 --batch-transitions 256 --repeats 2 --json \
    > "$out/bench-train-cuda.json" || echo "bench train on cuda failed"
# The CPU baseline on fewer episodes (its rates do not depend on the count; it is ~100x slower).
offripp bench train --device cpu --nodes 400 --episodes 3 --batch-transitions 256 --json \
    > "$out/bench-train-cpu.json" || echo "bench train on cpu failed"

step bench policy
offripp bench policy --device cuda --threads 1 --json > "$out/bench-policy-cuda.json" || echo "bench policy on cuda failed"
offripp bench policy --device cpu --threads 1 --json > "$out/bench-policy-cpu.json" || echo "bench policy on cpu failed"

step "ppo on the gpu for ${PPO_SECONDS:=150} s"
run=/tmp/ppo-gpu
rm -rf "$run" && cp -r models/light/ppo-fast "$run"
"$PYTHON" -c "
import json, sys
path = sys.argv[1] + '/config.json'
config = json.load(open(path))
config['device'] = 'cuda'
json.dump(config, open(path, 'w'), indent=2)" "$run"
timeout -s INT "$PPO_SECONDS" "$PYTHON" -m offripp.cli train --algo ppo --resume "$run" --workers 8 --quiet \
    || echo "ppo stopped (timeout is expected: status $?)"
cp "$run/log.csv" "$out/ppo-log.csv"; cp "$run/last.pt" "$out/ppo-last.pt"
tail -2 "$out/ppo-log.csv"
step done
