#!/usr/bin/env bash
# Run every offripp benchmark (each one times ours and its baseline side by side in one run)
# and keep the JSON results together with the machine they came from:
#   bash benchmarks/run_all.sh [OUT_DIR]      (default benchmarks/results/<date>-<host>)
# Pin to one thread per process so ratios do not depend on BLAS oversubscription; run on an
# otherwise idle machine, or say in the report what else ran. Takes ~11 min on 2 CPU cores.
set -euo pipefail
cd "$(dirname "$0")/.."
OFFRIPP=${OFFRIPP:-.venv/bin/offripp}
OUT=${1:-benchmarks/results/$(date +%Y%m%d-%H%M)-$(hostname)}
mkdir -p "$OUT"
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
{
  echo "date: $(date -Is)"
  echo "host: $(hostname)"
  echo "cpus: $(nproc --all)"
  python3 -c 'import platform; print("python:", platform.python_version())'
  "$OFFRIPP" --version 2>/dev/null || true
  git rev-parse HEAD 2>/dev/null | sed 's/^/commit: /' || true
  uptime
} > "$OUT/machine.txt"
run() {
  local name=$1; shift
  echo "== offripp bench $name $*"
  "$OFFRIPP" bench "$name" "$@" --json > "$OUT/$name.json"
  echo "   -> $OUT/$name.json"
}
run env
run policy --threads 1
run collect --episodes 100 --network-episodes 32 --workers 2
run train --threads 1
run fruit3d --steps 0 --repeats 1
run fruit3d-data --episodes 8
echo "all results in $OUT"
