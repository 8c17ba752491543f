"""The one interface every planner implements, learned or not.

A planner sees the environment's observation dict and returns a neighbour slot. Planners
that reason about the belief itself (RAOr) also receive the environment at ``reset``: on a
robot this is the robot's own belief state (graph, GP, remaining budget), never the ground
truth, and planners must not read ``env.field``.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

# Planners that reason about the budget plan against the budget left minus this, so every
# move they execute is strictly feasible despite float rounding (RAOr, the waypoint planner).
FEASIBILITY_MARGIN = 1e-6


@runtime_checkable
class Planner(Protocol):
    """``reset(obs, env)`` at the start of an episode, then ``act(obs) -> slot`` per step."""

    name: str

    def reset(self, obs: dict[str, Any], env: Any = None) -> None:
        ...

    def act(self, obs: dict[str, Any]) -> int:
        ...


def play_episode(planner: Planner, env: Any, obs: dict[str, Any]) -> dict[str, Any]:
    """Play ``planner`` on ``env`` from ``obs`` (the env just reset) until the episode ends;
    returns the last step's ``info``."""
    planner.reset(obs, env)
    while True:
        obs, _, terminated, truncated, info = env.step(planner.act(obs))
        if terminated or truncated:
            return info
