"""Behaviour cloning (paper Sec. V-C baseline): the CAtNIPP network trained by negative
log-likelihood of the dataset's actions only.

Whole episodes per batch, the LSTM state recomputed by the network from each episode's
start, masked slots excluded by the network's own mask. The result is a CAtNIPP checkpoint
of the config's task (``BCConfig.task``: architecture "catnipp-v1" for light, "catnipp3d-v1"
for fruit3d), so it deploys with ``catnipp:RUN/model.pt`` or ``bc:RUN``.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import torch
from tqdm.auto import tqdm

from offripp.config import TASKS, ConfigBase, ConfigError
from offripp.data.sequences import EpisodeSequence, episode_batches
from offripp.nets import TASK_NETWORKS, CatnippNet
from offripp.nets.checkpoint import save_checkpoint


@dataclass
class BCConfig(ConfigBase):
    epochs: float = 1.0
    batch_transitions: int = 256
    lr: float = 1e-4
    grad_clip: float = 10.0
    seed: int = 0
    threads: int = 0
    # The dataset's task, which picks the network; config files written before it existed are light.
    task: str = "light"

    def validate(self) -> None:
        if self.task not in TASKS:
            raise ConfigError(f"BCConfig.task must be one of {', '.join(TASKS)}, got {self.task!r}")
        if self.epochs <= 0 or self.batch_transitions < 1 or self.lr <= 0:
            raise ConfigError("BCConfig.epochs, batch_transitions and lr must be positive")


BC_PRESETS: dict[str, BCConfig] = {
    "paper": BCConfig(),
    # Small datasets: the same step budget as OffRIPP's quick preset.
    "quick": BCConfig(epochs=3.0, batch_transitions=64, lr=3e-4),
}


def bc_preset(name: str) -> BCConfig:
    if name not in BC_PRESETS:
        raise ConfigError(f"unknown BC preset {name!r}; choose from {', '.join(BC_PRESETS)}")
    return BCConfig.from_dict(BC_PRESETS[name].to_dict())


def bc_loss(net: CatnippNet, batch) -> torch.Tensor:
    """Mean NLL of the dataset actions over the batch's real decisions."""
    out = net.trunk.forward_sequence(batch.x, batch.steps)
    log_probs = net.pointer(out.decision, out.slots, batch.x.action_mask)
    taken = log_probs.gather(1, batch.actions.reshape(-1, 1))[:, 0]
    return -taken[batch.step_valid.reshape(-1)].mean()


def train_bc(config: BCConfig, episodes_per_epoch: Callable[[int], Iterable[EpisodeSequence]], run_dir: str | Path,
             num_transitions: int, progress: bool = True, metadata: dict[str, Any] | None = None) -> Path:
    """Train BC; writes ``run_dir/config.json``, ``log.csv`` and ``model.pt``."""
    config.validate()
    if config.threads:
        torch.set_num_threads(config.threads)
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    config.save(run / "config.json")
    torch.manual_seed(config.seed)
    net = TASK_NETWORKS[config.task]()
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
    budget = int(math.ceil(config.epochs * num_transitions))
    seen = step = epoch = 0
    started = time.perf_counter()
    with (run / "log.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["step", "epoch", "nll", "transitions", "wall_s"])
        with tqdm(total=budget, desc="bc", unit="tr", disable=not progress) as bar:
            while seen < budget:
                for batch in episode_batches(episodes_per_epoch(epoch), config.batch_transitions):
                    loss = bc_loss(net, batch)
                    if not torch.isfinite(loss):
                        raise RuntimeError(f"BC loss became {loss.item()} at step {step}")
                    optimizer.zero_grad()
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
                    optimizer.step()
                    step += 1
                    seen += batch.num_transitions
                    bar.update(batch.num_transitions)
                    writer.writerow([step, epoch, loss.item(), seen, time.perf_counter() - started])
                    handle.flush()  # the log is readable while training runs
                    if seen >= budget:
                        break
                epoch += 1
    return save_checkpoint({"architecture": net.architecture, "model": net.state_dict(), "algo": "bc",
                            "config": config.to_dict(), "steps": step, "transitions": seen,
                            "wall_s": time.perf_counter() - started, "dataset": metadata or {}, "complete": True},
                           run / "model.pt")
