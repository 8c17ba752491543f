"""``offripp bench collect``: collection speed, disk size and loading speed of datasets.

Side by side in one run, on the same episodes (same seeds):

* greedy behaviour: our sharded collection (``--workers`` processes) vs a plain
  one-environment-at-a-time loop in this process;
* network behaviour (a CAtNIPP checkpoint; random weights by default, speed does not depend
  on them): our lock-step collection (one batched forward per decision for a whole shard)
  vs the one-environment-at-a-time loop with a batch-1 forward per decision;
* disk: bytes per episode, extrapolated to the paper's 18,500-episode dataset;
* loading: transitions per second of ``OfflineDataset.iter_transitions`` into
  training-ready batches, on one core, by replay and from the state cache
  (:mod:`offripp.data.cache`), with the cache's size per state.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from offripp.config import CollectConfig, LightConfig
from offripp.data.codecs import build_cache
from offripp.collect import collect, episode_seed
from offripp.data.reader import OfflineDataset
from offripp.envs import make_env
from offripp.nets import CatnippNet
from offripp.nets.checkpoint import save_checkpoint
from offripp.planners import make_planner
from offripp.planners.base import play_episode

PAPER_EPISODES = 18500


def _plain_loop(config: CollectConfig, spec: str) -> float:
    """Seconds for the reference-style loop: one env at a time, act() per decision."""
    started = time.perf_counter()
    for episode in range(config.episodes):
        seed = episode_seed(config.seed, episode)
        env = make_env(config.env, invalid_action="raise")
        planner = make_planner(spec, seed=seed)
        obs, _ = env.reset(seed=seed)
        play_episode(planner, env, obs)
    return time.perf_counter() - started


def run_collect_bench(episodes: int = 40, num_nodes: int = 400, workers: int = 2, network_episodes: int = 16,
                      checkpoint: str | None = None, seed: int = 0) -> dict[str, Any]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    work = Path(tempfile.mkdtemp(prefix="offripp-bench-collect-"))
    try:
        env = LightConfig(num_nodes=num_nodes)
        greedy = CollectConfig(behaviour="greedy", episodes=episodes, seed=seed, env=env,
                               episodes_per_shard=max(1, episodes // (2 * max(workers, 1))), workers=workers)
        started = time.perf_counter()
        manifest = collect(greedy, work / "greedy", progress=False)
        ours_greedy = time.perf_counter() - started
        plain_greedy = _plain_loop(greedy, "greedy")
        size = sum(entry["bytes"] for entry in manifest["shards"].values())
        transitions = sum(entry["transitions"] for entry in manifest["shards"].values())

        dataset = OfflineDataset(work / "greedy")

        def load(use_cache: bool) -> tuple[int, float]:
            begun = time.perf_counter()
            count = sum(len(batch["action"])
                        for batch in dataset.iter_transitions(256, shuffle=True, seed=0, use_cache=use_cache))
            return count, time.perf_counter() - begun

        loaded, load_s = load(False)
        started = time.perf_counter()
        cache = build_cache(dataset, progress=False)
        cache_build_s = time.perf_counter() - started
        cached, cached_s = load(True)

        if checkpoint is None:
            torch.manual_seed(seed)
            checkpoint = str(save_checkpoint({"architecture": CatnippNet.architecture,
                                              "model": CatnippNet().state_dict()}, work / "random.pt"))
        network = CollectConfig(behaviour=f"catnipp:{checkpoint}", episodes=network_episodes, seed=seed, env=env,
                                episodes_per_shard=-(-network_episodes // max(workers, 1)), workers=workers)
        started = time.perf_counter()
        collect(network, work / "network", progress=False)
        ours_network = time.perf_counter() - started
        plain_network = _plain_loop(network, f"catnipp:{checkpoint}")
    finally:
        torch.set_num_threads(threads)
        shutil.rmtree(work, ignore_errors=True)
    per_episode = size / episodes
    greedy_rate = episodes / ours_greedy
    network_rate = network_episodes / ours_network
    return {
        "num_nodes": num_nodes + 2, "episodes": episodes, "workers": workers, "network_episodes": network_episodes,
        "greedy_ours_episodes_per_s": greedy_rate, "greedy_loop_episodes_per_s": episodes / plain_greedy,
        "greedy_speedup": plain_greedy / ours_greedy,
        "network_ours_episodes_per_s": network_rate, "network_loop_episodes_per_s": network_episodes / plain_network,
        "network_speedup": plain_network / ours_network,
        "bytes_per_episode": per_episode, "bytes_per_transition": size / transitions,
        "paper_dataset_gb": per_episode * PAPER_EPISODES / 1e9,
        "paper_greedy_minutes": PAPER_EPISODES / greedy_rate / 60,
        "paper_network_hours": PAPER_EPISODES / network_rate / 3600,
        "load_transitions_per_s": loaded / load_s,
        "load_cached_transitions_per_s": cached / cached_s,
        "cache_bytes_per_state": cache["bytes"] / cache["states"],
        "cache_build_states_per_s": cache["states"] / cache_build_s,
        "paper_cache_gb": cache["bytes"] / episodes * PAPER_EPISODES / 1e9,
    }


def format_collect_bench(result: dict[str, Any]) -> str:
    return "\n".join([
        f"collect bench: {result['num_nodes']} nodes, {result['episodes']} greedy and {result['network_episodes']} "
        f"network episodes, ours with {result['workers']} worker process(es) of 1 thread; loops in 1 process",
        f"  greedy : ours {result['greedy_ours_episodes_per_s']:.2f} ep/s  vs one-env loop "
        f"{result['greedy_loop_episodes_per_s']:.2f} ep/s  ({result['greedy_speedup']:.2f}x); "
        f"18,500 episodes: {result['paper_greedy_minutes']:.1f} min",
        f"  network: ours {result['network_ours_episodes_per_s']:.2f} ep/s  vs batch-1 loop "
        f"{result['network_loop_episodes_per_s']:.2f} ep/s  ({result['network_speedup']:.2f}x); "
        f"18,500 episodes: {result['paper_network_hours']:.2f} h",
        f"  disk   : {result['bytes_per_episode'] / 1e3:.1f} kB/episode, {result['bytes_per_transition']:.0f} B/transition; "
        f"18,500 episodes: {result['paper_dataset_gb']:.2f} GB",
        f"  loading: {result['load_transitions_per_s']:.0f} transitions/s into batches of 256 by replay, "
        f"{result['load_cached_transitions_per_s']:.0f} from the state cache "
        f"({result['load_cached_transitions_per_s'] / result['load_transitions_per_s']:.1f}x; 1 core)",
        f"  cache  : {result['cache_bytes_per_state'] / 1e3:.1f} kB/state, built at {result['cache_build_states_per_s']:.0f} "
        f"states/s; 18,500 episodes: {result['paper_cache_gb']:.1f} GB",
    ])
