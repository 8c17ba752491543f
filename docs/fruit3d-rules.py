"""The fruit3d rule variants side by side: greedy planning (first-slot and random ties), random
moves and the shipped fruit3d expert under each step-cost rule x turn-picture rule, on the
standard fruit3d protocol (50 instances, budgets 6 / 8 / 10).

Usage: .venv/bin/python docs/fruit3d-rules.py [--episodes 50] [--workers 2] [--out runs/fruit3d-rules]

Greedy planning and random moves run on lattice 50 (the reference's high-information
lattice); the network on lattice 15, whose trajectories it does not change (docs/fruit3d.md).
Every evaluation folder is reused when it is complete, so the script resumes after a stop.
Writes OUT/table.md (detection rate in % of the reference's N, mean over the instances).
"""

from __future__ import annotations

import argparse
import csv
import itertools
from pathlib import Path

from offripp.config import FRUIT3D_STEP_COSTS, eval_preset
from offripp.eval.runner import evaluate

NETWORK = "catnipp:path=models/fruit3d/ppo-ep001440.pt,mode=sample"
LATTICE_METHODS = {50: ["greedy", "greedy:tie_break=random", "random"], 15: [NETWORK]}
BUDGETS = [6.0, 8.0, 10.0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/fruit3d-rules"))
    args = parser.parse_args()
    rows: dict[tuple[str, bool, str], list[float]] = {}
    for step_cost, turn_measures in itertools.product(FRUIT3D_STEP_COSTS, (True, False)):
        for lattice, methods in LATTICE_METHODS.items():
            base = eval_preset("paper", task="fruit3d")
            config = base.replace(methods=methods, budgets=BUDGETS, episodes=args.episodes, workers=args.workers,
                                  pictures=False,
                                  fruit3d=base.fruit3d.replace(lattice_size=lattice, step_cost=step_cost,
                                                               turn_measures=turn_measures))
            out = args.out / f"{step_cost}-{'turn-picture' if turn_measures else 'no-turn-picture'}-L{lattice}"
            if not (out / "results.csv").exists():
                evaluate(config, out_dir=out, progress=True)
            with (out / "results.csv").open() as handle:
                for row in csv.DictReader(handle):
                    key = (step_cost, turn_measures, row["method"])
                    rows.setdefault(key, {}).setdefault(float(row["budget"]), []).append(
                        100 * float(row["detection_rate_reference"]))
    lines = ["| step cost | turn takes a picture | method | B6 | B8 | B10 |", "|---|---|---|---|---|---|"]
    for (step_cost, turn_measures, method), by_budget in rows.items():
        cells = [f"{sum(v) / len(v):.1f}" for _, v in sorted(by_budget.items())]
        lines.append(f"| {step_cost} | {'yes' if turn_measures else 'no'} | {method} | " + " | ".join(cells) + " |")
    (args.out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
