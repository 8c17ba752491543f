"""``offripp bench policy``: decisions per second of the CAtNIPP network, and PPO throughput.

Measured side by side in one run, on the same observations:

* reference-style loop: one environment at a time, one forward pass per decision at batch 1
  (as the reference acts; it measured 5 ms per forward there);
* batched: B environments in lock-step, one forward pass per decision for all of them;
* PPO: transitions per second of a full PPO update (forward + backward + Adam step over a
  batch, several epochs).

Timings synchronise the device (``bench.timing``), so GPU figures are finished work.
"""

from __future__ import annotations

from typing import Any

import torch

from offripp.algos.ppo import PPOConfig, ppo_update
from offripp.bench.timing import best_seconds
from offripp.config import LightConfig
from offripp.envs import make_env
from offripp.nets import CatnippNet, observations_to_input


def _observations(count: int, num_nodes: int, seed: int) -> list[dict[str, Any]]:
    observations = []
    for i in range(count):
        env = make_env(LightConfig(num_nodes=num_nodes))
        observations.append(env.reset(seed=seed + i)[0])
    return observations


@torch.no_grad()
def run_policy_bench(num_nodes: int = 400, batch: int = 32, decisions: int = 32, ppo_batch: int = 256,
                     ppo_epochs: int = 2, threads: int | None = None, device: str = "cpu",
                     repeats: int = 3, seed: int = 0) -> dict[str, Any]:
    """Decisions/s at batch 1 vs batched, and PPO update transitions/s; returns a dict."""
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    net = CatnippNet().to(device).eval()
    observations = _observations(batch, num_nodes, seed)
    hidden, cell = net.initial_state(batch, device)
    single = [observations_to_input([obs], hidden[:1], cell[:1], device) for obs in observations[:decisions]]
    batched = observations_to_input(observations, hidden, cell, device)
    net(single[0])
    net(batched)  # warm-up

    def batch_one() -> None:
        for x in single:
            net(x)

    def batch_many() -> None:
        net(batched)

    batch1_s = best_seconds(batch_one, repeats, device) / len(single)
    batched_s = best_seconds(batch_many, repeats, device)
    result: dict[str, Any] = {
        "device": device, "threads": torch.get_num_threads(), "num_nodes": num_nodes + 2, "batch": batch,
        "batch1_ms_per_decision": 1e3 * batch1_s, "batch1_decisions_per_s": 1.0 / batch1_s,
        "batched_ms_per_forward": 1e3 * batched_s, "batched_decisions_per_s": batch / batched_s,
        "batched_speedup": (batch / batched_s) / (1.0 / batch1_s),
    }
    result.update(_ppo_update_throughput(net, observations, ppo_batch, ppo_epochs, device, repeats=max(1, repeats - 1)))
    return result


def _ppo_update_throughput(net: CatnippNet, observations: list[dict[str, Any]], ppo_batch: int, epochs: int,
                           device: str, repeats: int) -> dict[str, Any]:
    """Transitions/s of forward + backward + Adam over a batch of ``ppo_batch`` transitions."""
    net.train()
    picks = [observations[i % len(observations)] for i in range(ppo_batch)]
    hidden, cell = net.initial_state(ppo_batch, device)
    x = observations_to_input(picks, hidden, cell, device)
    mask = x.action_mask
    actions = torch.multinomial(mask.float(), 1)[:, 0]
    config = PPOConfig(epochs=epochs, batch_size=ppo_batch)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-6)
    zeros = torch.zeros(ppo_batch, device=device)
    generator = torch.Generator().manual_seed(0)

    def update() -> None:
        with torch.enable_grad():
            ppo_update(net, optimizer, config, x, actions, zeros, zeros + 0.01, zeros, generator)

    update()  # warm-up
    seconds = best_seconds(update, repeats, device)
    net.eval()
    return {"ppo_batch": ppo_batch, "ppo_epochs": epochs, "ppo_update_s": seconds,
            "ppo_transitions_per_s": ppo_batch * epochs / seconds}


def format_policy_bench(result: dict[str, Any]) -> str:
    lines = [
        f"policy bench: {result['device']}, {result['threads']} torch thread(s), {result['num_nodes']} nodes",
        f"  reference-style, batch 1 : {result['batch1_ms_per_decision']:8.2f} ms/decision "
        f"{result['batch1_decisions_per_s']:9.1f} decisions/s",
        f"  lock-step, batch {result['batch']:<3}     : {result['batched_ms_per_forward']:8.2f} ms/forward  "
        f"{result['batched_decisions_per_s']:9.1f} decisions/s   ({result['batched_speedup']:.1f}x batch 1)",
        f"  PPO update ({result['ppo_batch']} transitions x {result['ppo_epochs']} epochs): "
        f"{result['ppo_update_s']:.2f} s, {result['ppo_transitions_per_s']:.0f} transitions/s "
        "(forward + backward + Adam)",
    ]
    return "\n".join(lines)
