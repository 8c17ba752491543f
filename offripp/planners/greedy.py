"""Greedy planning (the paper's baseline): move to the feasible neighbour of highest GP
entropy. For a Gaussian the entropy is monotone in the predicted std, so we take the
arg-max of std over unmasked slots.

Ties: ``tie_break="first"`` (default) takes the first slot of the neighbour row, which is
what every published greedy figure of offripp used; ``"random"`` picks uniformly among the
slots of equal std with a generator reseeded from ``seed`` on every ``reset`` (reproducible
per instance). Ties are real at the start of an episode, when every prior std is 1: on the
light task the first slot is simply the nearest node, but on fruit3d under the reference's
rule that a turn on the spot takes no picture (``Fruit3DConfig.turn_measures=False``) the
first slot is a turn, which measures nothing, so the stds stay tied and a first-slot greedy
turns on the spot until its budget is gone. ``greedy:tie_break=random`` is the baseline for
those rules.

The std is read from the *last* column of ``node_features``, the convention of every env
here: column 3 of the light env's [x, y, mean, std], column 5 of fruit3d's
[x, y, z, yaw, mean, std]."""

from __future__ import annotations

from typing import Any

import numpy as np

TIE_BREAKS = ("first", "random")


class GreedyPlanner:
    """Arg-max of GP std over the feasible neighbour slots (ties: module docstring)."""

    name = "greedy"

    def __init__(self, seed: int = 0, tie_break: str = "first") -> None:
        if tie_break not in TIE_BREAKS:
            raise ValueError(f"tie_break must be one of {', '.join(TIE_BREAKS)}, got {tie_break!r}")
        self.seed = int(seed)
        self.tie_break = tie_break
        self.rng = np.random.default_rng(self.seed)

    def reset(self, obs: dict[str, Any], env: Any = None) -> None:
        self.rng = np.random.default_rng(self.seed)

    def act(self, obs: dict[str, Any]) -> int:
        mask = np.asarray(obs["action_mask"]) > 0
        if not mask.any():
            raise RuntimeError("no feasible move: every neighbour slot is masked")
        neighbours = np.asarray(obs["neighbors"])[int(obs["current_node"])]
        std = np.where(mask, np.asarray(obs["node_features"])[neighbours, -1].astype(np.float64), -np.inf)
        if self.tie_break == "first":
            return int(np.argmax(std))
        return int(self.rng.choice(np.flatnonzero(std == std.max())))
