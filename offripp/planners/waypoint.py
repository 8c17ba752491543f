"""The waypoint planner: a BC network trained with waypoint targets (``BCConfig.waypoint_steps``)
points at a node of the graph, the robot drives the shortest path there, and the network decides
again on arrival; ``waypoint:RUN`` in method specs (light task).

Each decision runs the network once: the LSTM steps once per decision, as in its training,
where decisions were every ``waypoint_steps``-th state of the data's trajectories. The node
is the arg-max of the pointer over the nodes from which the destination is still reachable
within the budget left (shortest paths on the graph, the destination's own legs excluded
until the last one); with none left, the robot heads for the destination. No solver runs:
the only planning is a single-source shortest path per decision.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from offripp.envs.light.graph import UNREACHABLE
from offripp.nets import observations_to_input
from offripp.planners.catnipp import load_catnipp

# Plan against the budget left minus this, so every executed move is strictly feasible.
_MARGIN = 1e-6


class WaypointPlanner:
    """Acts with a waypoint-trained BC network (see the module docstring).

    Args:
        path: a BC run folder (its ``model.pt``) or checkpoint trained with ``waypoint_steps > 0``.
        task: given by ``make_planner``; only "light" is supported.

    ``decisions`` counts the network's decisions of the current episode.
    """

    def __init__(self, path: str | Path, task: str | None = None) -> None:
        if task not in (None, "light"):
            raise ValueError(f"the waypoint planner plays the light task only, not {task!r}")
        model = Path(path) / "model.pt" if Path(path).is_dir() else Path(path)
        self.net = load_catnipp(model, "light", waypoints=True)  # refuses a next-move network
        self.net.eval()
        self.uses_pos_encoding = self.net.uses_pos_encoding
        self.name = f"waypoint:{path}"
        self.env: Any = None
        self.route: list[int] = []
        self.decisions = 0

    def reset(self, obs: dict[str, Any], env: Any = None) -> None:
        if env is None:
            raise ValueError("WaypointPlanner needs the environment (its graph and budget) at reset")
        self.env = env
        graph = env.graph
        n = graph.num_nodes
        rows = np.repeat(np.arange(n), graph.k - 1)
        cols = np.asarray(graph.neighbors)[:, 1:].ravel()
        lengths = np.asarray(graph.edge_lengths)[:, 1:].ravel()
        # every edge for the last leg, to the destination; none into it for the others
        # (arriving there ends the episode)
        self._all_edges = csr_matrix((lengths, (rows, cols)), shape=(n, n))
        keep = cols != 0
        self._adjacency = csr_matrix((lengths[keep], (rows[keep], cols[keep])), shape=(n, n))
        # the env's own distances to the destination (one Dijkstra, no all-pairs table)
        to_destination = np.asarray(graph.to_destination, dtype=np.float64)
        self._to_destination = np.where(to_destination >= UNREACHABLE, np.inf, to_destination)
        self.hidden, self.cell = self.net.initial_state(1)
        self.route = []
        self.decisions = 0

    def _decide(self, obs: dict[str, Any], cur: int) -> list[int]:
        """The route (node list from ``cur``) to the next waypoint."""
        x = observations_to_input([obs], self.hidden, self.cell)
        self.decisions += 1
        distance, previous = dijkstra(self._adjacency, directed=True, indices=cur, return_predecessors=True)
        reachable = distance + self._to_destination <= float(self.env.remaining_budget) - _MARGIN
        reachable[[cur, 0]] = False
        if not reachable.any():  # only the destination is left (the LSTM still steps)
            out = self.net.trunk(x)
            _, previous = dijkstra(self._all_edges, directed=True, indices=cur, return_predecessors=True)
            node = 0
        else:
            # one encoder pass for the decision and the reachable nodes alone
            candidates = torch.from_numpy(np.flatnonzero(reachable))
            out, embeddings = self.net.trunk.forward_with_nodes(x, candidates[None, :])
            scores = self.net.pointer.scores(out.decision, embeddings)[0]
            node = int(candidates[int(torch.argmax(scores))])
        self.hidden, self.cell = out.hidden, out.cell
        route = [node]
        while route[-1] != cur:
            route.append(int(previous[route[-1]]))
        return route[::-1]

    @torch.no_grad()
    def act(self, obs: dict[str, Any]) -> int:
        if self.env is None:
            raise RuntimeError("call reset(obs, env) before act()")
        cur = int(obs["current_node"])
        if cur not in self.route[:-1]:  # arrived (or off the route): the next waypoint
            self.route = self._decide(obs, cur)
        following = self.route[self.route.index(cur) + 1]
        row = np.asarray(obs["neighbors"])[cur]
        slots = np.flatnonzero((row == following) & (np.asarray(obs["action_mask"]) > 0))
        if not len(slots):  # cannot happen: the route's legs are graph edges within the budget
            raise RuntimeError(f"the route's next node {following} is not an allowed move from node {cur}")
        return int(slots[0])
