"""The waypoint planner: a BC network trained with waypoint targets (``BCConfig.waypoint_steps``)
points at a node of the graph, the robot drives the shortest path there, and the network decides
again on arrival; ``waypoint:RUN`` in method specs (light task).

Each decision runs the network once: the LSTM steps once per decision, as in its training,
where decisions were every ``waypoint_steps``-th state of the data's trajectories. The node
is the arg-max of the pointer over the nodes from which the destination is still reachable
within the budget left (shortest paths on the graph, the destination's own legs excluded
until the last one); with none left, the robot heads for the destination. No solver runs:
the only planning is a single-source shortest path per decision.

The network runs in PyTorch (``waypoint:RUN`` with a run folder or checkpoint:
:class:`~offripp.planners.catnipp.TorchWaypointNetwork`) or on onnxruntime
(``waypoint:MODEL.onnx``, written by ``offripp export RUN``: :class:`OnnxWaypointNetwork`).
Both score the same nodes with the same function up to float32 rounding; this module and
the onnxruntime one need no torch.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np
from scipy.sparse.csgraph import dijkstra

from offripp.envs.light.graph import UNREACHABLE
from offripp.planners.base import FEASIBILITY_MARGIN
from offripp.planners.onnx import decision_feeds, onnx_session, zero_state


class WaypointNetwork(Protocol):
    """What the planner needs of a waypoint network, whatever runs it."""

    uses_pos_encoding: bool

    def initial_state(self) -> tuple[Any, Any]:
        """The LSTM state (hidden, cell) at an episode's start."""
        ...

    def decide(self, obs: dict[str, Any], state: tuple[Any, Any],
               candidates: np.ndarray) -> tuple[np.ndarray, tuple[Any, Any]]:
        """One decision: the pointer's scores (m,) of the nodes ``candidates`` (m,) and the
        LSTM state after it. With no candidates, only the LSTM steps (empty scores)."""
        ...


class OnnxWaypointNetwork:
    """A waypoint network exported by ``offripp export`` (kind "waypoint"), on onnxruntime.

    The exported graph scores every node (the encoder over all of them, the network as
    specified); the planner reads the candidates' scores. ``threads``: onnxruntime's
    intra-op threads (default 1).
    """

    uses_pos_encoding = True

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        self.path = Path(path)
        self.session = onnx_session(self.path, threads)
        kind = self.session.get_modelmeta().custom_metadata_map.get("offripp_kind")
        if kind is None:
            raise ValueError(f"{self.path}: not an offripp export (no offripp_kind metadata); "
                             "write it with `offripp export`")
        if kind != "waypoint":
            raise ValueError(f"{self.path}: not a waypoint network but a {kind} network (it scores neighbour "
                             f"slots); plan with it as onnx:{self.path} in the online API, offripp serve or sim-robot")

    def initial_state(self) -> tuple[np.ndarray, np.ndarray]:
        return zero_state(self.session)

    def decide(self, obs: dict[str, Any], state: tuple[np.ndarray, np.ndarray],
               candidates: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        node_scores, hidden, cell = self.session.run(None, decision_feeds(obs, *state))
        return node_scores[0][candidates], (hidden, cell)


class WaypointPlanner:
    """Acts with a waypoint network (see the module docstring).

    Args:
        network: a :class:`WaypointNetwork` (``make_planner("waypoint:...")`` builds one
            from a run folder, a checkpoint or an exported ``.onnx`` file).
        name: the planner's name in results.

    ``decisions`` counts the network's decisions of the current episode.
    """

    def __init__(self, network: WaypointNetwork, name: str = "waypoint") -> None:
        self.network = network
        self.uses_pos_encoding = network.uses_pos_encoding
        self.name = name
        self.env: Any = None
        self.route: list[int] = []
        self.decisions = 0

    def reset(self, obs: dict[str, Any], env: Any = None) -> None:
        if env is None:
            raise ValueError("WaypointPlanner needs the environment (its graph and budget) at reset")
        self.env = env
        # the env's own distances to the destination (one Dijkstra, no all-pairs table)
        to_destination = np.asarray(env.graph.to_destination, dtype=np.float64)
        self._to_destination = np.where(to_destination >= UNREACHABLE, np.inf, to_destination)
        self.state = self.network.initial_state()
        self.route = []
        self.decisions = 0

    def candidate_nodes(self, obs: dict[str, Any], cur: int, reachable: np.ndarray,
                        distance: np.ndarray) -> np.ndarray:
        """The nodes the network chooses among: every node from which the destination stays
        reachable (``reachable``, sorted; ``distance``: path lengths from ``cur``). A
        subclass may narrow them (an empty result sends the robot home)."""
        return reachable

    def _decide(self, obs: dict[str, Any], cur: int) -> list[int]:
        """The route (node list from ``cur``) to the next waypoint."""
        graph = self.env.graph
        self.decisions += 1
        # No leg passes through the destination: arriving there ends the episode.
        distance, previous = dijkstra(graph.adjacency_avoiding_destination, directed=True, indices=cur,
                                      return_predecessors=True)
        reachable = distance + self._to_destination <= float(self.env.remaining_budget) - FEASIBILITY_MARGIN
        reachable[[cur, 0]] = False
        candidates = self.candidate_nodes(obs, cur, np.flatnonzero(reachable), distance)
        scores, self.state = self.network.decide(obs, self.state, candidates)
        if len(candidates):
            node = int(candidates[int(np.argmax(scores))])  # ties: the lower node, as torch.argmax
        else:  # only the destination is left (the LSTM still stepped)
            _, previous = dijkstra(graph.adjacency, directed=True, indices=cur, return_predecessors=True)
            node = 0
        route = [node]
        while route[-1] != cur:
            route.append(int(previous[route[-1]]))
        return route[::-1]

    def act(self, obs: dict[str, Any]) -> int:
        if self.env is None:
            raise RuntimeError("call reset(obs, env) before act()")
        cur = int(obs["current_node"])
        if cur not in self.route[:-1]:  # arrived (or off the route): the next waypoint
            self.route = self._decide(obs, cur)
        following = self.route[self.route.index(cur) + 1]
        row = np.asarray(obs["neighbors"])[cur]
        allowed = np.asarray(obs["action_mask"]) > 0
        slots = np.flatnonzero((row == following) & allowed)
        if len(slots):
            return int(slots[0])
        # Only float rounding at the budget's very end can mask the route's next move (the
        # legs fit the budget with FEASIBILITY_MARGIN to spare; the last leg home may not):
        # then take the allowed move that leaves the shortest way home, and decide afresh.
        if not allowed.any():
            raise RuntimeError(f"no move is allowed from node {cur} (the episode should have ended)")
        home = np.asarray(self.env.graph.edge_lengths)[cur] + self._to_destination[row]
        self.route = []
        return int(np.flatnonzero(allowed)[np.argmin(home[allowed])])


__all__ = ["OnnxWaypointNetwork", "WaypointNetwork", "WaypointPlanner"]
