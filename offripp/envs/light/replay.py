"""Replay an explicit route on an explicit instance, for cross-checks and robot logs.

Route JSON schema: a list of node indices, e.g. ``[1, 57, 203, 0]``; the leading start
node (1) is optional. Each consecutive pair must be an edge of the instance's roadmap
(the target in the source's k-nearest-neighbour row), the route may not continue past the
destination (0), and no move may cost more than the remaining budget.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from offripp.envs.light.env import LightIntensityEnv
from offripp.envs.light.instance import Instance


class RouteError(ValueError):
    """A route cannot be driven on its instance."""


def load_route(path: str | Path) -> list[int]:
    """Read a route JSON file (a list of node indices)."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise RouteError(f"route file not found: {path}") from None
    except json.JSONDecodeError as err:
        raise RouteError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(data, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in data):
        raise RouteError(f"{path}: a route must be a JSON list of integer node indices")
    return data


def _state(env: LightIntensityEnv, step: int, node: int, reward: float | None) -> dict[str, Any]:
    record = {"step": step, "node": node, "cov_trace": env.cov_trace, "rmse": env.rmse,
              "remaining_budget": env.remaining_budget, "num_measurements": env.gp.count}
    if reward is not None:
        record["reward"] = reward
    return record


def replay_route(instance: Instance, route: Sequence[int], k: int = 20, **env_kwargs: Any) -> list[dict[str, Any]]:
    """Drive ``route`` on ``instance``; returns the state before the first move and after
    every move: Tr(P), RMSE, remaining budget, measurement count and reward."""
    env = LightIntensityEnv.from_instance(instance, k=k, include_pos_encoding=False, **env_kwargs)
    env.reset(seed=0)
    nodes = [int(v) for v in route]
    if nodes and nodes[0] == 1:
        nodes = nodes[1:]
    out_of_range = [v for v in nodes if not 0 <= v < instance.num_nodes]
    if out_of_range:
        raise RouteError(f"node index {out_of_range[0]} is out of range (the instance has {instance.num_nodes} nodes)")
    records = [_state(env, 0, 1, None)]
    for step, node in enumerate(nodes, start=1):
        current = env.current_node
        if current == 0:
            raise RouteError(f"move {step}: the route continues after reaching the destination (node 0)")
        if node not in env.graph.neighbors[current, 1:]:
            raise RouteError(f"move {step}: {current} -> {node} is not an edge of the roadmap "
                             f"(node {current}'s neighbours: {env.graph.neighbors[current, 1:].tolist()})")
        length = float(np.hypot(*(env.graph.coords[node] - env.graph.coords[current])))
        if length > env.remaining_budget + 1e-12:
            raise RouteError(f"move {step}: {current} -> {node} needs {length:.6f} of budget, "
                             f"only {env.remaining_budget:.6f} is left")
        reward = env.move_to(node)
        records.append(_state(env, step, node, reward))
    return records
