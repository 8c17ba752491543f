"""Network-guided RAOr (``guided:PATH``): a learned policy proposes the first moves, RAOr's
exact fantasised Tr(P) decides.

Per decision the CAtNIPP network (any light checkpoint: the expert, a BC or OffRIPP run) gives
its move probabilities; its ``moves`` most probable feasible moves each get one route (the
move, then RAOr's randomised cheapest-insertion fill from its end with the budget left, see
``RAOrPlanner(score_moves=True)``). RAOr's own incumbents (the direct route, the previous plan
re-scored and refilled) and ``iterations`` more RAOr routes compete with them, and the first
move of the best-scoring route is executed. So the network narrows the search where RAOr
would otherwise spread its routes, and the solver overrules the network where its routes
score worse. The two knobs trace a quality-against-time curve: ``moves`` (1 = one route for
the network's own choice) and ``iterations`` (0 = only the proposals and incumbents).

The network runs on every decision (its LSTM state follows the executed route). Seeding:
RAOr's generator as in :mod:`offripp.planners.raor`; the network is arg-max, deterministic.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from offripp.io import checkpoint_file
from offripp.planners.catnipp import CatnippPlanner
from offripp.planners.raor import RAOrPlanner


class GuidedPlanner:
    """RAOr scoring the ``moves`` first moves a network ranks highest (see the module docstring).

    Args:
        path: a light CAtNIPP checkpoint (``model.pt``) or an offline run folder holding one.
        moves: how many of the network's most probable feasible moves get a route (>= 1).
        iterations: RAOr routes per decision besides the proposals (>= 0).
        seed: RAOr's base seed (per episode as RAOr's ``episode_seed`` rule).
        episode_seed: RAOr's fixed per-episode seed component (None: count resets).
    """

    name = "guided"

    def __init__(self, path: str | Path, moves: int = 3, iterations: int = 0, seed: int = 0,
                 episode_seed: int | None = None, task: str | None = None) -> None:
        if int(moves) < 1:
            raise ValueError(f"moves must be >= 1, got {moves}")
        model = checkpoint_file(path)
        self.policy = CatnippPlanner(model, mode="greedy", task=task)
        if self.policy.net.task != "light":
            raise ValueError(f"{model}: the guided planner scores routes with the light GP; this is a "
                             f"{self.policy.net.task} network")
        self.solver = RAOrPlanner(iterations=int(iterations), seed=seed, episode_seed=episode_seed,
                                  score_moves=True)
        self.moves = int(moves)
        self.uses_pos_encoding = self.policy.uses_pos_encoding
        self.stats = {"decisions": 0, "overruled": 0, "act_time": 0.0}
        self.last_slot_scores: np.ndarray | None = None

    def reset(self, obs: dict[str, Any], env: Any = None) -> None:
        if env is None:
            raise ValueError("GuidedPlanner needs the environment (the robot's belief) at reset")
        self.policy.reset(obs, env)
        self.solver.reset(obs, env)
        self.stats = {"decisions": 0, "overruled": 0, "act_time": 0.0}

    def act(self, obs: dict[str, Any]) -> int:
        started = time.perf_counter()
        proposed = self.policy.act(obs)
        probs = np.asarray(self.policy.last_action_probs, dtype=np.float64)
        mask = np.asarray(obs["action_mask"]) > 0
        row = np.asarray(obs["neighbors"])[int(obs["current_node"])]
        ranked = [int(s) for s in np.argsort(-np.where(mask, probs, -1.0), kind="stable") if mask[s]]
        self.solver.move_nodes = {int(row[s]) for s in ranked[: self.moves]}
        slot = self.solver.act(obs)
        self.last_slot_scores = self.solver.last_slot_scores
        self.stats["decisions"] += 1
        self.stats["overruled"] += int(row[slot] != row[proposed])
        self.stats["act_time"] += time.perf_counter() - started
        return slot
