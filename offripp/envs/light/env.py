"""The 2D light-intensity informative path planning task as a Gymnasium environment.

An episode: a PRM roadmap over the unit square, an unknown ground-truth field, a GP belief
starting at the prior, a start node (1), a destination (0) and a travel budget. Each action
picks one of the current node's k neighbour slots; the robot drives the straight edge,
measures every ``sample_length`` of travelled path, updates its GP and pays the edge length.

Reward (CAtNIPP reference): -0.1 if the chosen node is one of the last two visited (the
information term is then dropped); otherwise the relative drop of Tr(P),
(T_prev - T_new) / T_prev, if positive. Arriving at the destination adds -T_new / 900.
Tr(P) is the sum of GP variances over the 30x30 grid points of the *high-information area*
(mean + beta std >= threshold), recomputed after every step, so T_prev and T_new are sums
over different sets. The episode terminates at the destination and is truncated (a failure)
after ``max_steps`` decisions.

Action mask: slot 0 (the node itself) and every neighbour i whose budget feature
(B_remaining - SP(current, i) - SP(i, destination)) / 10 is <= 0 are masked. Any unmasked
move leaves enough budget to reach the destination, so the budget never goes negative.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from offripp.envs.light.field import REFERENCE_FIELD_ORDER, GaussianMixtureField, check_field_order, evaluation_grid
from offripp.envs.light.gp import ALPHA, LENGTH_SCALE, IncrementalGP
from offripp.envs.light.graph import POS_ENCODING_DIM, UNREACHABLE, PRMGraph
from offripp.envs.light.instance import Instance, InstanceError
from offripp.envs.light.measurements import place_measurements

INITIAL_COV_TRACE = 900.0
BUDGET_FEATURE_SCALE = 10.0
REVISIT_PENALTY = -0.1


class LightIntensityEnv(gym.Env):
    """Light-intensity IPP on a PRM roadmap with a GP belief.

    ## Description
    A robot with a travel budget moves over a probabilistic roadmap of the unit square from
    a start to a destination, measuring an unknown light field every ``sample_length`` of
    path; it should leave as little GP uncertainty as possible over the high-information
    area. ``gymnasium.make("offripp/LightIntensity-v0")``, or
    :func:`offripp.envs.make_env` with a :class:`~offripp.config.LightConfig`.

    ## Action Space
    ``Discrete(k)``: a slot of the current node's neighbour row ``neighbors[current_node]``
    (slot 0 is the node itself); ``action_mask`` marks the allowed slots.

    ## Observation Space
    A dict (below, "Observation"); n = ``num_nodes`` + 2 nodes (destination 0, start 1).

    ## Rewards
    The relative drop of Tr(P) over the high-information area, -0.1 for a revisit of one of
    the last two nodes, and -Tr(P) / 900 on arrival at the destination (module docstring).

    ## Starting State
    A sampled instance (field, PRM points, start and destination in [0, 1)^2, budget from
    ``budget_range``), or the fixed one given; the GP at its prior; the robot at node 1.

    ## Episode End
    Terminated when the robot reaches the destination (node 0); truncated, a failure, after
    ``max_steps`` decisions. The mask keeps every move able to reach the destination.

    ## Arguments
        num_nodes: random PRM points per sampled instance (the graph has num_nodes + 2 nodes).
        k: neighbour slots per node, the node itself included.
        budget_range: budgets are drawn uniformly from this range when ``budget`` is None.
        budget: fixed budget (evaluation); overrides ``budget_range``.
        start, destination: fixed endpoints; random in [0,1)^2 when None.
        sample_length: path length between measurements.
        max_steps: decision cap; reaching it truncates the episode (reported as a failure).
        measurement_noise_std: std of Gaussian noise on measurements (reference: 1e-10; 0 by default).
        length_scale, alpha: GP hyper-parameters (fixed, never fitted).
        threshold, beta: high-information area is mean + beta * std >= threshold.
        invalid_action: what a masked action does. "penalize": the robot stays, reward
            ``invalid_action_penalty``, ``info["invalid_action"] = True`` (keeps Gymnasium's
            env checker, which steps random actions, happy); "raise": ValueError.
        include_pos_encoding: put the 32-d Laplacian encoding in the observation (one
            eigen-decomposition per episode).
        instance: if given, every reset replays this instance (see :meth:`from_instance`).
        field_order: how a sampled instance's mixture is drawn from its seed: "interleaved"
            (default, the reference's order) or "blocked" (offripp's earlier order, which
            datasets collected then record); see :mod:`offripp.envs.light.field`. Unused
            when an instance is given.
        all_pairs_shortest_paths: build all-pairs shortest paths at reset, or (default) only
            the rows of visited nodes, one single-source Dijkstra each (~0.1 ms per step at
            402 nodes, against 25 ms for all pairs at reset: cheaper for any episode under
            ~250 decisions; the paper's episodes take ~70). A
            planner that needs all pairs (RAOr) gets them computed on first use. The
            observations are bit-identical either way.

    Observation (dict): ``node_features`` (n, 4) float32 [x, y, GP mean, GP std];
    ``neighbors`` (n, k) int64; ``budget_feature`` (n, 1) float32; ``current_node`` int;
    ``pos_encoding`` (n, 32) float32; ``action_mask`` (k,) int8 (1 = allowed).

    ## Version History
    * v0: the CAtNIPP reference task; ``field_order`` "interleaved" draws the reference's own
      instances from a seed, "blocked" offripp's earlier ones.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, num_nodes: int = 400, k: int = 20,
                 budget_range: tuple[float, float] = (6.0, 8.0), budget: float | None = None,
                 start: tuple[float, float] | None = None,
                 destination: tuple[float, float] | None = None,
                 sample_length: float = 0.2, max_steps: int = 256,
                 measurement_noise_std: float = 0.0,
                 length_scale: float = LENGTH_SCALE, alpha: float = ALPHA,
                 threshold: float = 0.4, beta: float = 1.0,
                 invalid_action: str = "penalize", invalid_action_penalty: float = -1.0,
                 include_pos_encoding: bool = True, render_mode: str | None = None,
                 instance: Instance | None = None, all_pairs_shortest_paths: bool = False,
                 field_order: str = REFERENCE_FIELD_ORDER) -> None:
        if instance is not None:
            num_nodes = instance.num_nodes - 2
        if not isinstance(num_nodes, (int, np.integer)) or num_nodes < 0:
            raise ValueError(f"num_nodes must be a non-negative integer, got {num_nodes!r}")
        if k > num_nodes + 2:
            raise ValueError(f"k = {k} neighbour slots need at least {k} nodes, the graph has {num_nodes + 2}")
        if budget is not None and not budget > 0:
            raise ValueError(f"budget must be positive, got {budget}")
        low, high = budget_range
        if not 0 < low <= high:
            raise ValueError(f"budget_range must satisfy 0 < low <= high, got {budget_range}")
        if invalid_action not in ("penalize", "raise"):
            raise ValueError("invalid_action must be 'penalize' or 'raise'")
        if sample_length <= 0 or max_steps < 1:
            raise ValueError("sample_length must be positive and max_steps >= 1")
        self.field_order = check_field_order(field_order)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        self.num_nodes = int(num_nodes) + 2
        self.k = int(k)
        self.budget_range = (float(low), float(high))
        self.fixed_budget = budget
        self.fixed_start = start
        self.fixed_destination = destination
        self.sample_length = float(sample_length)
        self.max_steps = int(max_steps)
        self.measurement_noise_std = float(measurement_noise_std)
        self.length_scale = float(length_scale)
        self.alpha = float(alpha)
        self.threshold = float(threshold)
        self.beta = float(beta)
        self.invalid_action = invalid_action
        self.invalid_action_penalty = float(invalid_action_penalty)
        self.include_pos_encoding = bool(include_pos_encoding)
        self.render_mode = render_mode
        self.fixed_instance = instance
        self.all_pairs_shortest_paths = bool(all_pairs_shortest_paths)

        n, kk = self.num_nodes, self.k
        obs_spaces = {
            "node_features": spaces.Box(-np.inf, np.inf, (n, 4), np.float32),
            "neighbors": spaces.Box(0, n - 1, (n, kk), np.int64),
            "budget_feature": spaces.Box(-np.inf, np.inf, (n, 1), np.float32),
            "current_node": spaces.Discrete(n),
            "action_mask": spaces.MultiBinary(kk),
        }
        if self.include_pos_encoding:
            obs_spaces["pos_encoding"] = spaces.Box(-1.0, 1.0, (n, POS_ENCODING_DIM), np.float32)
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Discrete(kk)
        self.grid = evaluation_grid()
        self.instance: Instance | None = None

    @classmethod
    def from_instance(cls, instance: Instance, k: int = 20, **kwargs: Any) -> "LightIntensityEnv":
        """An environment whose every reset replays ``instance`` (graph, field and budget)."""
        return cls(k=k, instance=instance, **kwargs)

    # ------------------------------------------------------------------ episode set-up
    def _sample_instance(self) -> Instance:
        seed = int(self.np_random.integers(2**31 - 1))
        return Instance.sample(seed, self.num_nodes - 2, budget=self.fixed_budget,
                               budget_range=self.budget_range, start=self.fixed_start,
                               destination=self.fixed_destination, field_order=self.field_order)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode. ``options={"instance": Instance}`` plays that instance;
        otherwise the fixed instance, else a fresh one drawn from the env's seeded RNG."""
        super().reset(seed=seed)
        instance = (options or {}).get("instance", self.fixed_instance)
        if instance is not None:
            if instance.num_nodes != self.num_nodes:
                raise InstanceError(f"instance has {instance.num_nodes} nodes, this env expects {self.num_nodes}")
            self._load(instance)
        else:
            # Random endpoints can (rarely) leave the destination unreachable on the directed
            # kNN graph; draw again instead of failing a data-collection run.
            for _ in range(100):
                try:
                    self._load(self._sample_instance())
                    break
                except InstanceError:
                    continue
            else:
                raise RuntimeError("could not draw a feasible instance in 100 attempts")
        return self.observation(), self._info()

    def _load(self, instance: Instance) -> None:
        graph = PRMGraph(instance.node_coords, self.k, all_pairs=self.all_pairs_shortest_paths)
        to_destination = graph.to_destination[1]
        if to_destination >= UNREACHABLE:
            raise InstanceError("the destination (node 0) is unreachable from the start (node 1) "
                                f"on the directed {self.k}-nearest-neighbour roadmap")
        if not instance.budget > to_destination:
            raise InstanceError(
                f"budget {instance.budget:.4f} is too small: the shortest path from the start "
                f"to the destination is {to_destination:.4f}")
        self.instance = instance
        self.graph = graph
        self.field = GaussianMixtureField(instance.field_means, instance.field_sigmas)
        self.gp = IncrementalGP(np.concatenate([graph.coords, self.grid]), self.length_scale, self.alpha)
        self.total_budget = instance.budget
        self.remaining_budget = instance.budget
        self.current_node = 1
        self.route = [1]
        self.visited: list[int] = []  # nodes moved to; the start is not in it (reference rule)
        self.residual = 0.0
        self.steps = 0
        self.path_length = 0.0
        self.measurement_points = np.empty((0, 2))
        self.measurement_values = np.empty(0)
        self._to_destination = graph.to_destination
        if self.include_pos_encoding:
            self._pos_encoding = graph.positional_encoding.astype(np.float32)
            self._pos_encoding.flags.writeable = False
        self._update_belief_summary()
        self.cov_trace = self._trace()

    # ------------------------------------------------------------------ belief summaries
    def _update_belief_summary(self) -> None:
        n = self.num_nodes
        self.node_mean = self.gp.mean[:n]
        self.node_std = np.sqrt(np.maximum(self.gp._var[:n], 0.0))
        grid_var = np.maximum(self.gp._var[n:], 0.0)
        self.grid_mean = self.gp.mean[n:]
        self.grid_var = grid_var
        self.high_info = self.grid_mean + self.beta * np.sqrt(grid_var) >= self.threshold

    def _trace(self) -> float:
        return float(self.grid_var[self.high_info].sum())

    def add_measurements(self, points: np.ndarray, values: np.ndarray) -> None:
        """Condition the belief on measurements ``values`` (M,) at ``points`` (M, 2), in the
        order given: the GP, the node and grid summaries, the high-information area and
        ``cov_trace``. :meth:`move_to` measures through it; a robot's readings enter the same
        way (``offripp.deploy``), so its belief is the simulator's."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        values = np.asarray(values, dtype=np.float64).reshape(-1)
        if len(points) != len(values):
            raise ValueError(f"{len(points)} measurement point(s) but {len(values)} value(s)")
        if not len(points):
            return
        self.gp.add(points, values)
        self.measurement_points = np.concatenate([self.measurement_points, points])
        self.measurement_values = np.concatenate([self.measurement_values, values])
        self._update_belief_summary()
        self.cov_trace = self._trace()

    @property
    def rmse(self) -> float:
        """RMSE of the GP mean against the ground truth on the 30x30 grid."""
        return float(np.sqrt(np.mean((self.grid_mean - self.field.grid_values) ** 2)))

    def budget_feature(self) -> np.ndarray:
        """(n,) (B_remaining - SP(current, i) - SP(i, destination)) / 10, float64."""
        return (self.remaining_budget - self.graph.shortest_row(self.current_node)
                - self._to_destination) / BUDGET_FEATURE_SCALE

    def action_mask(self, budget_feature: np.ndarray | None = None) -> np.ndarray:
        """(k,) int8: 1 where the slot is a feasible move."""
        feature = self.budget_feature() if budget_feature is None else budget_feature
        mask = (feature[self.graph.neighbors[self.current_node]] > 0).astype(np.int8)
        mask[0] = 0
        if self.current_node == 0:
            mask[:] = 0  # the episode is over at the destination: nothing is allowed
        return mask

    def observation(self) -> dict[str, Any]:
        """The observation of the current state, as ``reset`` and ``step`` return it (fresh
        arrays). After :meth:`move_to` (a dataset replay, a robot's reported move) it is what
        ``step`` would have returned."""
        feature = self.budget_feature()
        node_features = np.empty((self.num_nodes, 4), dtype=np.float32)
        node_features[:, :2] = self.graph.coords
        node_features[:, 2] = self.node_mean
        node_features[:, 3] = self.node_std
        self._mask = self.action_mask(feature)
        obs = {
            "node_features": node_features,
            # Copies: Gymnasium requires fresh arrays per call (users keep observations).
            "neighbors": self.graph.neighbors.copy(),
            "budget_feature": feature.astype(np.float32)[:, None],
            "current_node": int(self.current_node),
            "action_mask": self._mask.copy(),
        }
        if self.include_pos_encoding:
            obs["pos_encoding"] = self._pos_encoding.copy()
        return obs

    def _info(self, invalid: bool = False) -> dict[str, Any]:
        return {
            "action_mask": self._mask.copy(),
            "remaining_budget": self.remaining_budget,
            "cov_trace": self.cov_trace,
            "rmse": self.rmse,
            "steps": self.steps,
            "path_length": self.path_length,
            "num_measurements": self.gp.count,
            "success": self.current_node == 0,
            "invalid_action": invalid,
        }

    # ------------------------------------------------------------------ dynamics
    def step(self, action: int):
        if self.instance is None:
            raise RuntimeError("call reset() before step()")
        if self.current_node == 0 or self.steps >= self.max_steps:
            raise RuntimeError("the episode is over; call reset()")
        action = int(action)
        if not 0 <= action < self.k or not self._mask[action]:
            if self.invalid_action == "raise":
                raise ValueError(
                    f"action {action} is masked at node {self.current_node} "
                    f"(allowed slots: {np.flatnonzero(self._mask).tolist()})")
            self.steps += 1
            truncated = self.steps >= self.max_steps
            return self.observation(), self.invalid_action_penalty, False, truncated, self._info(invalid=True)
        reward = self.move_to(int(self.graph.neighbors[self.current_node, action]))
        terminated = self.current_node == 0
        truncated = not terminated and self.steps >= self.max_steps
        return self.observation(), reward, terminated, truncated, self._info()

    def move_to(self, node: int, measured_values: np.ndarray | None = None) -> float:
        """Drive the edge to ``node``, measure, update the belief; returns the reward.

        ``measured_values`` replaces the simulated measurements (one per measurement point
        of the edge; used to replay datasets and robot logs). ``step`` checks the mask
        first; this assumes the move is an allowed edge."""
        coords = self.graph.coords
        start, end = coords[self.current_node], coords[node]
        points, self.residual = place_measurements(start, end, self.residual, self.sample_length)
        if measured_values is not None and len(measured_values) != len(points):
            raise ValueError(f"move {self.current_node} -> {node} takes {len(points)} measurement(s), "
                             f"{len(measured_values)} value(s) were given")
        previous_trace = self.cov_trace
        if len(points):
            if measured_values is not None:
                values = np.asarray(measured_values, dtype=np.float64)
            else:
                values = self.field(points)
                if self.measurement_noise_std > 0:
                    values = values + self.np_random.normal(0.0, self.measurement_noise_std, len(values))
            self.add_measurements(points, values)
        length = float(np.hypot(*(end - start)))
        # Rounding can leave a -1e-16 remainder on the tightest feasible move; the mask
        # guarantees the true remainder is non-negative.
        self.remaining_budget = max(self.remaining_budget - length, 0.0)
        self.path_length += length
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
        self.steps += 1
        return float(reward)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        # Imported here: matplotlib is only needed when a picture is asked for.
        from offripp.envs.light.render import render_frame

        return render_frame(self)
