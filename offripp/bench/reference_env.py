"""A deliberately straightforward reference of the light-intensity environment.

It computes everything the way the reference system (CAtNIPP) does, without any of our
shortcuts, so the benchmark (``offripp bench env``) can check both speed and agreement:

* graph: a plain kNN from the full distance matrix (numpy ``argsort``, k neighbours
  including the node itself in slot 0), directed edges, and a pure-Python Dijkstra from
  every node for all-pairs shortest paths (unreachable = 1000). Two variants: ``"scan"``,
  the textbook O(V^2) Dijkstra that picks the closest unsettled node by a linear scan (the
  style of the reference system's graph utilities; it measured 3.1 s per graph there), and
  ``"heap"``, a lean heapq version, so the benchmark can report both ratios;
* belief: a scikit-learn ``GaussianProcessRegressor`` (Matern nu = 1.5, length scale 0.45,
  alpha = 1e-10, no optimiser) refit on *all* measurements after every step and queried for
  mean and std at every graph node and on the 30x30 grid;
* the same measurement placement rule (:func:`place_measurements`), high-information area
  (mean + beta std >= threshold on the grid), Tr(P) (sum of grid variances over that area),
  reward, budget feature and action mask as :class:`LightIntensityEnv` (slot 0 and
  infeasible neighbours masked; everything masked once at the destination).

The ground truth is our :class:`GaussianMixtureField` (the reference is about GP refits and
Python shortest paths, not about the field). Measurements are noiseless, like our env's
default, so both implementations see identical data.
"""

from __future__ import annotations

import heapq
import warnings

import numpy as np
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import Matern

from offripp.envs.light.field import GaussianMixtureField, evaluation_grid
from offripp.envs.light.instance import Instance
from offripp.envs.light.measurements import place_measurements

UNREACHABLE = 1000.0
INITIAL_COV_TRACE = 900.0
BUDGET_FEATURE_SCALE = 10.0
REVISIT_PENALTY = -0.1


def knn_table(coords: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(neighbours, lengths), both (n, k): every node's k nearest nodes, itself first."""
    coords = np.asarray(coords, dtype=np.float64)
    diff = coords[:, None, :] - coords[None, :, :]
    distances = np.sqrt((diff * diff).sum(axis=2))
    neighbors = np.argsort(distances, axis=1, kind="stable")[:, :k]
    return neighbors, np.take_along_axis(distances, neighbors, axis=1)


def dijkstra_from(adjacency: list[list[tuple[int, float]]], source: int) -> list[float]:
    """Shortest directed distances from ``source`` (inf where unreachable), heapq Dijkstra."""
    distance = [float("inf")] * len(adjacency)
    distance[source] = 0.0
    settled = [False] * len(adjacency)
    heap = [(0.0, source)]
    while heap:
        d, node = heapq.heappop(heap)
        if settled[node]:
            continue
        settled[node] = True
        for neighbor, length in adjacency[node]:
            candidate = d + length
            if candidate < distance[neighbor]:
                distance[neighbor] = candidate
                heapq.heappush(heap, (candidate, neighbor))
    return distance


def dijkstra_scan_from(adjacency: list[list[tuple[int, float]]], source: int) -> list[float]:
    """Shortest directed distances from ``source``: textbook O(V^2) Dijkstra that settles
    the closest unsettled node found by scanning the whole unsettled set."""
    distance = {node: float("inf") for node in range(len(adjacency))}
    distance[source] = 0.0
    unsettled = list(range(len(adjacency)))
    while unsettled:
        closest = min(unsettled, key=lambda node: distance[node])
        unsettled.remove(closest)
        if distance[closest] == float("inf"):
            break
        for neighbor, length in adjacency[closest]:
            candidate = distance[closest] + length
            if candidate < distance[neighbor]:
                distance[neighbor] = candidate
    return [distance[node] for node in range(len(adjacency))]


class ReferenceGraph:
    """kNN roadmap with all-pairs shortest paths by a Python Dijkstra from every node
    (``algorithm`` = "heap" or "scan", see the module docstring)."""

    def __init__(self, coords: np.ndarray, k: int = 20, algorithm: str = "heap") -> None:
        self.coords = np.asarray(coords, dtype=np.float64)
        self.k = int(k)
        self.num_nodes = len(self.coords)
        self.neighbors, self.edge_lengths = knn_table(self.coords, self.k)
        # Slot 0 is the self-loop: it never shortens a path, so it is left out of the lists.
        adjacency = [list(zip(row[1:].tolist(), lengths[1:].tolist()))
                     for row, lengths in zip(self.neighbors, self.edge_lengths)]
        single_source = {"heap": dijkstra_from, "scan": dijkstra_scan_from}[algorithm]
        shortest = np.array([single_source(adjacency, source) for source in range(self.num_nodes)])
        shortest[~np.isfinite(shortest)] = UNREACHABLE
        self.shortest = shortest


class ReferenceLightEnv:
    """Replays node routes on an instance with a refit-every-step scikit-learn GP.

    Usage: ``reset(instance)`` (or ``reset(instance, graph)`` with a prebuilt
    :class:`ReferenceGraph`), then ``step_to(node)`` per move; after each call the
    attributes ``node_mean``, ``node_std``, ``grid_mean``, ``grid_var``, ``high_info``,
    ``cov_trace``, ``budget_feature``, ``action_mask`` and ``remaining_budget`` describe the
    new state. ``step_to`` returns the reward.
    """

    def __init__(self, k: int = 20, sample_length: float = 0.2, length_scale: float = 0.45,
                 alpha: float = 1e-10, threshold: float = 0.4, beta: float = 1.0) -> None:
        self.k = int(k)
        self.sample_length = float(sample_length)
        self.length_scale = float(length_scale)
        self.alpha = float(alpha)
        self.threshold = float(threshold)
        self.beta = float(beta)
        self.grid = evaluation_grid()

    def _new_gp(self) -> GaussianProcessRegressor:
        return GaussianProcessRegressor(kernel=Matern(length_scale=self.length_scale, nu=1.5),
                                        alpha=self.alpha, optimizer=None)

    def reset(self, instance: Instance, graph: ReferenceGraph | None = None) -> None:
        self.instance = instance
        self.graph = ReferenceGraph(instance.node_coords, self.k) if graph is None else graph
        self.field = GaussianMixtureField(instance.field_means, instance.field_sigmas)
        self.gp = self._new_gp()
        self.points: list[list[float]] = []
        self.values: list[float] = []
        self.remaining_budget = float(instance.budget)
        self.residual = 0.0
        self.current_node = 1
        self.visited: list[int] = []
        self.route = [1]
        self._update_belief()
        self.cov_trace = self._trace()
        self._update_budget()

    # ------------------------------------------------------------------ belief
    def _predict(self, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with warnings.catch_warnings():
            # "Predicted variances smaller than 0" at measured points: clipped to 0 by sklearn.
            warnings.simplefilter("ignore")
            return self.gp.predict(targets, return_std=True)

    def _update_belief(self) -> None:
        if self.points:
            self.gp.fit(np.asarray(self.points), np.asarray(self.values))
        # Unfitted, scikit-learn predicts the prior (mean 0, std 1).
        self.node_mean, self.node_std = self._predict(self.graph.coords)
        self.grid_mean, grid_std = self._predict(self.grid)
        self.grid_var = grid_std ** 2
        self.high_info = self.grid_mean + self.beta * grid_std >= self.threshold

    def _trace(self) -> float:
        return float(self.grid_var[self.high_info].sum())

    def _update_budget(self) -> None:
        shortest = self.graph.shortest
        self.budget_feature = (self.remaining_budget - shortest[self.current_node]
                               - shortest[:, 0]) / BUDGET_FEATURE_SCALE
        mask = (self.budget_feature[self.graph.neighbors[self.current_node]] > 0).astype(np.int8)
        mask[0] = 0
        if self.current_node == 0:
            mask[:] = 0  # arrived: the episode is over, nothing is allowed (our env's rule)
        self.action_mask = mask

    # ------------------------------------------------------------------ dynamics
    def step_to(self, node: int) -> float:
        """Drive the straight edge to ``node``: measure, refit, recompute everything."""
        node = int(node)
        start, end = self.graph.coords[self.current_node], self.graph.coords[node]
        points, self.residual = place_measurements(start, end, self.residual, self.sample_length)
        if len(points):
            self.points.extend(points.tolist())
            self.values.extend(self.field(points).tolist())
        self._update_belief()
        length = float(np.sqrt(((end - start) ** 2).sum()))
        self.remaining_budget -= length
        if self.remaining_budget < -1e-9:
            raise AssertionError(f"budget overrun: {self.remaining_budget}")
        previous_trace = self.cov_trace
        self.cov_trace = self._trace()
        if node in self.visited[-2:]:
            reward = REVISIT_PENALTY
        elif self.cov_trace < previous_trace:
            reward = (previous_trace - self.cov_trace) / previous_trace
        else:
            reward = 0.0
        if node == 0:
            reward -= self.cov_trace / INITIAL_COV_TRACE
        self.visited.append(node)
        self.route.append(node)
        self.current_node = node
        self._update_budget()
        return float(reward)
