#!/usr/bin/env bash
# The OffRIPP variant study of the README ("OffRIPP variants"): four TD-target / gradient
# settings and BC, 3 training seeds each, on the quick preset's datasets; then every model on
# held-out instances (base seed 50, which Table I does not use; 20 per budget). Resumable.
# About 90 min on 2 CPU cores.   bash docs/offripp-variants/run.sh [OFFRIPP]
set -euo pipefail
cd "$(dirname "$0")/../.."
OFFRIPP=${1:-.venv/bin/offripp}
VARIANTS="eq6-trunk double-q-trunk eq6-no-trunk double-q-no-trunk"
for v in $VARIANTS; do
  "$OFFRIPP" reproduce table1 --config docs/offripp-variants/$v.json --out runs/variants/$v --quiet
done
"$OFFRIPP" reproduce table1 --preset quick --behaviours greedy medium --algos bc --seeds 0 1 2 \
  --out runs/variants/bc --quiet
for ds in greedy medium; do
  methods=()
  for s in "" _seed1 _seed2; do
    methods+=("bc:runs/variants/bc/runs/$ds/bc$s")
    for v in $VARIANTS; do methods+=("offripp:runs/variants/$v/runs/$ds/offripp$s"); done
  done
  "$OFFRIPP" evaluate --methods "${methods[@]}" --seed 50 --episodes 20 --nodes 100 --no-pictures --quiet \
    --out runs/variants/validation/$ds > /dev/null
done
.venv/bin/python - <<'PY'
import re
from collections import defaultdict

from offripp.eval.results import read_results_csv
from offripp.eval.tables import pool_seeds

print("| dataset | model | B = 6 | B = 8 | B = 10 |\n|---|---|---|---|---|")
for ds in ("greedy", "medium"):
    per = defaultdict(lambda: defaultdict(list))  # (variant, budget) -> seed -> Tr(P) per instance
    for row in read_results_csv(f"runs/variants/validation/{ds}/results.csv"):
        variant = re.search(r"runs/variants/([\w-]+)/", row.method).group(1)
        seed = int(re.search(r"(?:_seed(\d+))?$", row.method).group(1) or 0)
        per[(variant, row.budget)][seed].append(row.cov_trace)
    for variant in sorted({v for v, _ in per}):
        cells = [pool_seeds(per[(variant, budget)]).markdown() for budget in (6.0, 8.0, 10.0)]
        print(f"| {ds} | {variant} | " + " | ".join(cells) + " |")
PY
