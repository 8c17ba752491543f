"""Greedy planning (the paper's baseline): move to the feasible neighbour of highest GP
entropy. For a Gaussian the entropy is monotone in the predicted std, so we take the
arg-max of std over unmasked slots (the first slot on ties).

The std is read from the *last* column of ``node_features``, the convention of every env
here: column 3 of the light env's [x, y, mean, std], column 5 of fruit3d's
[x, y, z, yaw, mean, std]."""

from __future__ import annotations

from typing import Any

import numpy as np


class GreedyPlanner:
    """Arg-max of GP std over the feasible neighbour slots."""

    name = "greedy"

    def reset(self, obs: dict[str, Any], env: Any = None) -> None:
        pass

    def act(self, obs: dict[str, Any]) -> int:
        mask = np.asarray(obs["action_mask"]) > 0
        if not mask.any():
            raise RuntimeError("no feasible move: every neighbour slot is masked")
        neighbours = np.asarray(obs["neighbors"])[int(obs["current_node"])]
        std = np.asarray(obs["node_features"])[neighbours, -1].astype(np.float64)
        return int(np.argmax(np.where(mask, std, -np.inf)))
