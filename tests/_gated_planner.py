"""A planner for the service tests whose decision lasts exactly as long as the test wants.

``--planner _gated_planner:Gated`` (with tests/ on the server's PYTHONPATH and
``OFFRIPP_TEST_GATE`` naming a folder): ``act`` creates ``GATE/entered`` and then waits while
``GATE/armed`` exists (at most 120 s), then decides as greedy planning does. A test arms the
gate, sends a request, waits for ``entered`` and knows the decision is running, on any
machine, for as long as it keeps the gate armed. With the gate unarmed a decision is a greedy
one, so missions can be created first.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from offripp.planners.greedy import GreedyPlanner


def gate_folder() -> Path:
    return Path(os.environ["OFFRIPP_TEST_GATE"])


class Gated(GreedyPlanner):
    def __init__(self, seed: int = 0) -> None:
        super().__init__(seed=seed)
        self.name = "gated"

    def act(self, obs: dict[str, Any]) -> int:
        gate = gate_folder()
        if (gate / "armed").exists():
            (gate / "entered").touch()
            deadline = time.monotonic() + 120
            while (gate / "armed").exists() and time.monotonic() < deadline:
                time.sleep(0.01)
        return super().act(obs)
