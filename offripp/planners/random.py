"""Uniformly random planning: a floor for every other planner (the medium behaviour policy
must be "better than random"). Picks uniformly among the feasible neighbour slots, with its
own generator reseeded from ``seed`` on every ``reset``, so a run is reproducible per
instance whatever the order or process the episodes play in."""

from __future__ import annotations

from typing import Any

import numpy as np


class RandomPlanner:
    """A uniformly random feasible neighbour slot at every decision."""

    name = "random"

    def __init__(self, seed: int = 0) -> None:
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)

    def reset(self, obs: dict[str, Any], env: Any = None) -> None:
        self.rng = np.random.default_rng(self.seed)

    def act(self, obs: dict[str, Any]) -> int:
        feasible = np.flatnonzero(np.asarray(obs["action_mask"]) > 0)
        if not len(feasible):
            raise RuntimeError("no feasible move: every neighbour slot is masked")
        return int(self.rng.choice(feasible))
