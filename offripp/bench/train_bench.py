"""``offripp bench train``: offline training throughput (transitions per second).

Measured in one run, on the same freshly collected episodes (greedy behaviour by default):

* data: rebuilding the episodes' observations from the dataset (GP replay) and assembling
  them into whole-episode batches, as training consumes them;
* gradient steps of BC (NLL), OffRIPP's pre-training phase (NLL) and its policy phase
  (NLL + TD with the target network's extra forward pass), on batches of about
  ``batch_transitions`` decisions of whole episodes (the LSTM runs over each episode);
* the same OffRIPP policy step fed one episode per batch, the straightforward loop, as the
  side-by-side baseline of batching;
* the projected time of one epoch over a dataset of ``paper_episodes`` episodes of the
  measured mean length, data and OffRIPP policy steps in sequence on one process.
"""

from __future__ import annotations

import copy
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import torch

from offripp.algos.bc import bc_loss
from offripp.algos.offripp import OffRIPPConfig, OffRIPPNet, offripp_losses
from offripp.config import EnvConfig
from offripp.bench.timing import best_seconds
from offripp.data.collect import CollectConfig, collect
from offripp.data.reader import OfflineDataset
from offripp.data.sequences import SequenceBatch, dataset_sequences, episode_groups, make_sequence_batch
from offripp.nets import CatnippNet

PAPER_EPISODES = 18500


def _steps_rate(step: Callable[[SequenceBatch], None], batches: list[SequenceBatch], repeats: int,
                device: str) -> float:
    """Transitions per second of ``step`` over ``batches`` (best of ``repeats`` passes)."""
    transitions = sum(int(batch.step_valid.sum()) for batch in batches)
    step(batches[0])  # warm-up

    def one_pass() -> None:
        for batch in batches:
            step(batch)

    return transitions / best_seconds(one_pass, repeats, device)


def run_train_bench(num_nodes: int = 400, episodes: int = 12, batch_transitions: int = 256,
                    behaviour: str = "greedy", threads: int | None = 1, device: str = "cpu", repeats: int = 1,
                    seed: int = 0, paper_episodes: int = PAPER_EPISODES) -> dict[str, Any]:
    """Offline training throughput on ``episodes`` collected episodes; returns a dict."""
    previous_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    work = Path(tempfile.mkdtemp(prefix="offripp-bench-train-"))
    try:
        collect(CollectConfig(behaviour=behaviour, episodes=episodes, seed=seed, env=EnvConfig(num_nodes=num_nodes),
                              episodes_per_shard=episodes, workers=1), work / "data", progress=False)
        dataset = OfflineDataset(work / "data")

        started = time.perf_counter()
        sequences = list(dataset_sequences(dataset, epoch=0, seed=seed))
        groups = list(episode_groups(sequences, batch_transitions))
        batches = [make_sequence_batch(group).to(device) for group in groups]
        data_s = time.perf_counter() - started
        transitions = sum(len(sequence.actions) for sequence in sequences)
        singles = [make_sequence_batch([sequence]).to(device) for sequence in sequences]

        torch.manual_seed(seed)
        config = OffRIPPConfig(device=device)
        bc_net = CatnippNet().to(device)
        net = OffRIPPNet().to(device)
        target = copy.deepcopy(net)
        bc_opt = torch.optim.Adam(bc_net.parameters(), lr=1e-6)
        opt = torch.optim.Adam(net.parameters(), lr=1e-6)

        def bc_step(batch: SequenceBatch) -> None:
            loss = bc_loss(bc_net, batch)
            bc_opt.zero_grad()
            loss.backward()
            bc_opt.step()

        def offripp_step(policy_learning: bool) -> Callable[[SequenceBatch], None]:
            def step(batch: SequenceBatch) -> None:
                loss = offripp_losses(net, target, config, batch, policy_learning)["loss"]
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
                opt.step()
            return step

        bc_rate = _steps_rate(bc_step, batches, repeats, device)
        pretrain_rate = _steps_rate(offripp_step(False), batches, repeats, device)
        policy_rate = _steps_rate(offripp_step(True), batches, repeats, device)
        single_rate = _steps_rate(offripp_step(True), singles, repeats, device)
    finally:
        torch.set_num_threads(previous_threads)
        shutil.rmtree(work, ignore_errors=True)
    data_rate = transitions / data_s
    mean_length = transitions / episodes
    # Data and gradient steps in sequence on one process (no prefetching worker).
    end_to_end = 1.0 / (1.0 / data_rate + 1.0 / policy_rate)
    return {
        "device": device, "threads": threads or previous_threads, "num_nodes": num_nodes + 2,
        "behaviour": behaviour, "episodes": episodes, "transitions": transitions, "mean_episode_length": mean_length,
        "batch_transitions": batch_transitions, "batches": len(batches),
        "data_transitions_per_s": data_rate, "bc_transitions_per_s": bc_rate,
        "offripp_pretrain_transitions_per_s": pretrain_rate, "offripp_policy_transitions_per_s": policy_rate,
        "offripp_one_episode_batches_transitions_per_s": single_rate, "batching_speedup": policy_rate / single_rate,
        "end_to_end_transitions_per_s": end_to_end, "paper_episodes": paper_episodes,
        "paper_epoch_minutes": paper_episodes * mean_length / end_to_end / 60,
    }


def format_train_bench(result: dict[str, Any]) -> str:
    return "\n".join([
        f"train bench: {result['device']}, {result['threads']} torch thread(s), {result['num_nodes']} nodes, "
        f"{result['episodes']} {result['behaviour']} episodes ({result['transitions']} transitions, "
        f"mean length {result['mean_episode_length']:.1f})",
        f"  data (replay + batching)          : {result['data_transitions_per_s']:9.0f} transitions/s",
        f"  BC step                           : {result['bc_transitions_per_s']:9.0f} transitions/s",
        f"  OffRIPP pre-training step         : {result['offripp_pretrain_transitions_per_s']:9.0f} transitions/s",
        f"  OffRIPP policy step (NLL + TD)    : {result['offripp_policy_transitions_per_s']:9.0f} transitions/s "
        f"(batches of ~{result['batch_transitions']} decisions)",
        f"  same step, one episode per batch  : {result['offripp_one_episode_batches_transitions_per_s']:9.0f} "
        f"transitions/s   (batching {result['batching_speedup']:.1f}x)",
        f"  one epoch over {result['paper_episodes']} episodes of this length: "
        f"{result['paper_epoch_minutes']:.0f} min (data + policy steps, one process)",
    ])
