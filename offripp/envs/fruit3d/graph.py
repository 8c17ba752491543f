"""The per-step dynamic action graph of the 3D fruit task (docs/design/fruit3d-reference.md §2).

After every step (and at reset) 20 positions are drawn around the current position c: the
current position keeps its slot s, the other 19 are uniform samples of the spherical shell
0.1 < |p - c| < 0.3 clipped to the unit cube (z free, points inside trees allowed: there is
no obstacle model). Each position expands to 4 action-nodes, index ``4 * slot + yaw``: 80
nodes. With k = 20 nearest positions out of 20 the graph is complete, so the neighbour
table is just a distance order: row i lists the positions sorted by distance from i's
position (i's own first), each expanded to yaws 0, 1, 2, 3; entry j = 4 m + o is the m-th
nearest position with yaw o.

Move cost between action-nodes, one of three rules (:data:`STEP_COST_RULES`, the env's
``step_cost``), with d the 3-D Euclidean distance of the two positions:

* ``"yaw_change"``: d, plus ``yaw_cost`` when the yaw changes (offripp's first rule; the
  default, so existing datasets and models keep their meaning);
* ``"graph"``: the reference's action-graph edge weights: ``yaw_cost`` to the same position
  with another yaw, 0 to the node itself, d to any other position whatever the yaw (what the
  reference's budget mask and its published result files use; largest step cost 0.300);
* ``"always"``: d + ``yaw_cost`` on every step, turn or move (what the reference's executed
  step code charges at its latest version; largest step cost 0.35).

Each rule satisfies the triangle inequality, so on a complete graph the direct edge is
always a shortest path and no Dijkstra is needed.
"""

from __future__ import annotations

import numpy as np

from offripp.config import FRUIT3D_STEP_COSTS

NUM_POSITIONS = 20
NUM_YAWS = 4
NUM_ACTION_NODES = NUM_POSITIONS * NUM_YAWS
SHELL = (0.1, 0.3)
YAW_COST = 0.05
STEP_COST_RULES = FRUIT3D_STEP_COSTS  # defined in offripp.config, which validates configs with it
_BATCH = 64


def sample_shell(rng: np.random.Generator, center: np.ndarray, count: int,
                 shell: tuple[float, float] = SHELL) -> np.ndarray:
    """(count, 3) points uniform on {p in [0, 1)^3 : shell[0] < |p - center| < shell[1]}.

    Rejection sampling from the box ``[center - r_max, center + r_max]`` clipped to the
    cube: the same distribution as the reference's rejection from the whole cube (the
    shell lies inside that box) at ~50 % acceptance instead of ~1-10 %.
    """
    center = np.asarray(center, dtype=np.float64)
    inner, outer = shell
    low = np.maximum(center - outer, 0.0)
    high = np.minimum(center + outer, 1.0)
    accepted: list[np.ndarray] = []
    total = 0
    while total < count:
        points = low + rng.random((_BATCH, 3)) * (high - low)
        radius = np.sqrt(((points - center) ** 2).sum(axis=1))
        keep = points[(radius > inner) & (radius < outer) & np.all(points < 1.0, axis=1)]
        accepted.append(keep)
        total += len(keep)
    return np.concatenate(accepted)[:count]


class ActionGraph:
    """20 positions x 4 yaws around the current position, with costs and the neighbour table.

    Args:
        positions: (20, 3) positions; ``positions[current_slot]`` is the robot's position.
        current_slot: slot of the robot's position.
        yaw_cost: the yaw term of the cost rule.
        step_cost: the cost rule, one of :data:`STEP_COST_RULES` (module docstring).

    Attributes:
        poses: (80, 4) float64 [x, y, z, yaw index] of the action-nodes.
        neighbors: (80, 80) int64 neighbour table (module docstring).
        distances: (20, 20) Euclidean distances between positions.
    """

    def __init__(self, positions: np.ndarray, current_slot: int, yaw_cost: float = YAW_COST,
                 step_cost: str = "yaw_change") -> None:
        if step_cost not in STEP_COST_RULES:
            raise ValueError(f"step_cost must be one of {', '.join(STEP_COST_RULES)}, got {step_cost!r}")
        positions = np.asarray(positions, dtype=np.float64)
        if positions.shape != (NUM_POSITIONS, 3):
            raise ValueError(f"positions must have shape ({NUM_POSITIONS}, 3), got {positions.shape}")
        if not 0 <= current_slot < NUM_POSITIONS:
            raise ValueError(f"current_slot must be in 0..{NUM_POSITIONS - 1}, got {current_slot}")
        self.positions = positions
        self.current_slot = int(current_slot)
        self.yaw_cost = float(yaw_cost)
        self.step_cost = step_cost
        self.poses = np.column_stack([np.repeat(positions, NUM_YAWS, axis=0),
                                      np.tile(np.arange(NUM_YAWS, dtype=np.float64), NUM_POSITIONS)])
        diff = positions[:, None, :] - positions[None, :, :]
        self.distances = np.sqrt((diff * diff).sum(axis=2))
        order = np.argsort(self.distances, axis=1, kind="stable")
        # Own position first even if another sample coincided with it (distance 0 tie).
        for slot in range(NUM_POSITIONS):
            if order[slot, 0] != slot:
                order[slot] = np.concatenate([[slot], order[slot][order[slot] != slot]])
        slot_rows = (NUM_YAWS * order[:, :, None] + np.arange(NUM_YAWS)[None, None, :]).reshape(NUM_POSITIONS, -1)
        self.neighbors = np.repeat(slot_rows, NUM_YAWS, axis=0).astype(np.int64)
        for array in (self.positions, self.poses, self.distances, self.neighbors):
            array.flags.writeable = False

    @classmethod
    def sample(cls, rng: np.random.Generator, center: np.ndarray, current_slot: int,
               yaw_cost: float = YAW_COST, shell: tuple[float, float] = SHELL,
               step_cost: str = "yaw_change") -> ActionGraph:
        """Draw 20 shell samples around ``center`` and overwrite ``current_slot`` with it."""
        positions = sample_shell(rng, center, NUM_POSITIONS, shell)
        positions[current_slot] = center
        return cls(positions, current_slot, yaw_cost, step_cost)

    def cost(self, source: int, target: int) -> float:
        """Cost of moving from action-node ``source`` to ``target``."""
        return float(self.cost_from(source)[target])

    def cost_from(self, source: int) -> np.ndarray:
        """(80,) cost from action-node ``source`` to every action-node."""
        slot, yaw = divmod(int(source), NUM_YAWS)
        distance = np.repeat(self.distances[slot], NUM_YAWS)
        if self.step_cost == "always":
            return distance + self.yaw_cost
        turned = np.tile(np.arange(NUM_YAWS), NUM_POSITIONS) != yaw
        if self.step_cost == "graph":
            same_position = np.repeat(np.arange(NUM_POSITIONS) == slot, NUM_YAWS)
            return np.where(same_position, self.yaw_cost * turned, distance)
        return distance + self.yaw_cost * turned
