"""What the paper-scale Table II campaign (scripts/table2_campaign.sh) costs, in CPU seconds
(user + sys of this process, ``resource.getrusage``; not wall time, which another job on the
machine stretches): per episode of each behaviour collected at the paper preset (lattice 50),
per episode of its state cache, and per update of OffRIPP, BC and offline PPO on cached
fruit3d data (one torch thread, as the campaign). A warm-up episode of a planner and of a
network behaviour comes first, so imports and one-off compilation are not counted.

    nice -n 10 .venv/bin/python benchmarks/table2_cost.py --out runs/table2-cost --episodes 3 --train-episodes 40
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
from pathlib import Path

import torch

from offripp.algos import offline_config, train_offline
from offripp.algos.trainer import FitOptions
from offripp.collect import collect
from offripp.config import collect_preset
from offripp.data.codecs import build_cache
from offripp.data.reader import OfflineDataset

BEHAVIOURS = ("expert", "medium", "greedy")


def cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def collected(behaviour: str, episodes: int, out: Path, seed: int = 0) -> tuple[float, OfflineDataset]:
    """CPU seconds of collecting ``episodes`` episodes in this process, and the dataset."""
    config = collect_preset("paper", "fruit3d").replace(behaviour=behaviour, episodes=episodes,
                                                         episodes_per_shard=episodes, workers=1, seed=seed)
    shutil.rmtree(out, ignore_errors=True)
    start = cpu_s()
    collect(config, out, progress=False)
    return cpu_s() - start, OfflineDataset(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="scratch folder")
    parser.add_argument("--episodes", type=int, default=3, help="episodes per behaviour (default 3)")
    parser.add_argument("--train-episodes", type=int, default=40, help="expert episodes to train on (default 40)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    results: dict[str, dict] = {}
    collected("greedy", 1, args.out / "warm-up-greedy", seed=99)
    collected("expert", 1, args.out / "warm-up-expert", seed=99)
    for behaviour in BEHAVIOURS:
        seconds, data = collected(behaviour, args.episodes, args.out / behaviour)
        start = cpu_s()
        build_cache(data, workers=1, progress=False)
        results[behaviour] = {"episodes": args.episodes, "steps_per_episode": data.num_transitions / args.episodes,
                              "collect_cpu_s_per_episode": seconds / args.episodes,
                              "cache_cpu_s_per_episode": (cpu_s() - start) / args.episodes}
        print(behaviour, json.dumps(results[behaviour]), flush=True)
    _, data = collected("expert", args.train_episodes, args.out / "training-data", seed=7)
    build_cache(data, workers=1, progress=False)
    for algo in ("offripp", "bc", "ppo-offline"):
        config = offline_config(algo, task="fruit3d").replace(task="fruit3d", threads=1)
        run = args.out / f"run-{algo}"
        shutil.rmtree(run, ignore_errors=True)
        start = cpu_s()
        train_offline(algo, data, run, config, ppo_passes=1.0, options=FitOptions(progress=False))
        seconds = cpu_s() - start
        updates = len((run / "log.csv").read_text().splitlines()) - 1
        results[algo] = {"episodes": args.train_episodes, "transitions": data.num_transitions, "updates": updates,
                         "cpu_s_per_update": seconds / updates,
                         "cpu_ms_per_transition_of_a_pass": 1000 * seconds / data.num_transitions}
        print(algo, json.dumps(results[algo]), flush=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
