"""A trained CAtNIPP checkpoint as a :class:`~offripp.planners.base.Planner`.

Modes: ``greedy`` (arg-max slot, the paper's "greedy variant"; default) and ``sample``
(draw from the policy with the planner's own seeded generator). The LSTM state starts at
zero on ``reset`` and is carried across decisions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from offripp.nets import CatnippNet, observations_to_input
from offripp.nets.checkpoint import load_checkpoint, load_model_state


def load_catnipp(path: str | Path) -> CatnippNet:
    """Load the policy network of any checkpoint with CAtNIPP weights (PPO last.pt or snapshot)."""
    payload = load_checkpoint(path, CatnippNet.architecture)
    net = CatnippNet()
    load_model_state(net, payload, path)
    net.eval()
    return net


class CatnippPlanner:
    """Acts with a CAtNIPP policy network loaded from ``path``."""

    uses_pos_encoding = True

    def __init__(self, path: str | Path, mode: str = "greedy", seed: int = 0, threads: int | None = None) -> None:
        if mode not in ("greedy", "sample"):
            raise ValueError(f"mode must be 'greedy' or 'sample', got {mode!r}")
        self.path = Path(path)
        self.net = load_catnipp(self.path)
        self.mode = mode
        self.seed = int(seed)
        self.threads = threads
        self.name = f"catnipp:{self.path}"
        self.generator = torch.Generator().manual_seed(self.seed)

    def reset(self, obs: dict[str, Any], env: Any = None) -> None:
        # threads=None leaves torch's process-wide setting alone (evaluation workers are
        # spawned with one thread each already).
        if self.threads:
            torch.set_num_threads(self.threads)
        self.hidden, self.cell = self.net.initial_state(1)
        self.generator.manual_seed(self.seed)

    @torch.no_grad()
    def act(self, obs: dict[str, Any]) -> int:
        log_probs, _, out = self.net(observations_to_input([obs], self.hidden, self.cell))
        self.hidden, self.cell = out.hidden, out.cell
        if self.mode == "greedy":
            return int(torch.argmax(log_probs[0]))
        return int(torch.multinomial(log_probs[0].exp(), 1, generator=self.generator))
