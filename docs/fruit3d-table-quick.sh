#!/usr/bin/env bash
# The quick-scale fruit3d table of the README (section "The 3D fruit-identification task"):
# greedy-planning, "medium" (PPO after 384 episodes, arg-max) and "expert" (PPO after 1,440
# episodes, sampling) data, 300 episodes each on lattice 15;
# OffRIPP and BC with their quick presets, offline PPO with the fruit3d recipe; evaluation on the standard lattice 50, 20 instances
# per budget. About 50 minutes on one core.   bash docs/fruit3d-table-quick.sh [OUT=runs/fruit3d-q]
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/fruit3d-q}
OFFRIPP=${OFFRIPP:-.venv/bin/offripp}
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
MEDIUM=catnipp:models/fruit3d/ppo-ep000384.pt
EXPERT="catnipp:path=models/fruit3d/ppo-ep001440.pt,mode=sample"
"$OFFRIPP" collect --task fruit3d --preset quick --episodes 300 --behaviour greedy --workers 1 --out "$OUT/data-greedy"
"$OFFRIPP" collect --task fruit3d --preset quick --episodes 300 --behaviour "$MEDIUM" --workers 1 --out "$OUT/data-medium"
"$OFFRIPP" collect --task fruit3d --preset quick --episodes 300 --behaviour "$EXPERT" --workers 1 --out "$OUT/data-expert"
for d in greedy medium expert; do
  "$OFFRIPP" train --algo offripp --preset quick --dataset "$OUT/data-$d" --out "$OUT/$d-offripp"
  "$OFFRIPP" train --algo bc --preset quick --dataset "$OUT/data-$d" --out "$OUT/$d-bc"
  "$OFFRIPP" train --algo ppo-offline --dataset "$OUT/data-$d" --out "$OUT/$d-ppo-offline"
done
"$OFFRIPP" evaluate --task fruit3d --preset paper --episodes 20 --workers 1 --no-pictures \
  --methods greedy "$MEDIUM" "offripp:$OUT/greedy-offripp" "bc:$OUT/greedy-bc" \
  "offripp:$OUT/medium-offripp" "bc:$OUT/medium-bc" random --out "$OUT/eval"
"$OFFRIPP" evaluate --task fruit3d --preset paper --episodes 20 --workers 1 --no-pictures \
  --methods "$EXPERT" catnipp:models/fruit3d/ppo-ep001440.pt "offripp:$OUT/expert-offripp" "bc:$OUT/expert-bc" \
  --out "$OUT/eval-expert"
"$OFFRIPP" evaluate --task fruit3d --preset paper --episodes 20 --workers 1 --no-pictures \
  --methods "catnipp:$OUT/greedy-ppo-offline/model.pt" "catnipp:$OUT/medium-ppo-offline/model.pt" \
  "catnipp:$OUT/expert-ppo-offline/model.pt" --out "$OUT/eval-ppo-offline"
