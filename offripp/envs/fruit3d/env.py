"""The 3D fruit-identification informative path planning task as a Gymnasium environment.

A clean-room re-implementation of the environment of Vashisth et al. (RA-L 2024) from the
project's specification (``docs/design/fruit3d-reference.md``; § numbers below refer to it).

An episode: an orchard of 25 trees with 200-249 fruits in a 50^3 voxel cube (unknown to the
agent), a UAV starting at (0, 0, 0) with yaw 0, a travel budget, and a GP belief over poses
(x, y, z, yaw) of the *utility*, the share of the world's fruit voxels a camera shot from
that pose sees. Every step the agent picks one of 80 action-nodes (20 positions x 4 yaws)
of a graph resampled around its position; it flies the straight segment, photographs every
``sample_length`` of travelled path, updates the GP and pays the move.

Deliberate decisions where the reference is inconsistent or buggy (spec §9):

1. Step cost: ``step_cost`` picks one of three rules (``yaw_cost`` = 0.05; see
   :mod:`offripp.envs.fruit3d.graph`): ``"yaw_change"`` (default) = 3-D distance +
   ``yaw_cost`` when the yaw changes; ``"graph"`` = the reference's action-graph edge
   weights (``yaw_cost`` for a turn on the spot, the distance for any move); ``"always"`` =
   distance + ``yaw_cost`` on every step, the reference's executed code (§9.1). The
   reference is inconsistent between its graph and its step code. The default stays the
   rule every shipped fruit3d model and dataset was made with: measured on the 50-instance
   protocol, greedy planning is as close to the paper's greedy row under it as under any
   variant, while the ``graph`` rule's cheaper steps lift every planner by 2-7 points
   (docs/fruit3d.md, "Step cost and turn rules"). Staying on the current
   action-node is masked; slot 0 is not special (§9.2).
2. ``turn_measures`` (default True): a yaw-only turn takes one measurement at the current
   position with the new yaw, so turning to look is useful (§9.3). The reference takes no
   picture on a turn (``turn_measures=False``); there, all prior stds tie at the start and
   an arg-max-std planner that breaks ties by slot order turns on the spot forever without
   measuring, which is why greedy planning has a seeded random tie-break option
   (``greedy:tie_break=random``). With True a 0.05-cost turn is the cheapest measurement
   there is, which early PPO snapshots exploit by turning on the spot. Moves measure every
   ``sample_length`` of travelled path with the reference's residual carry-over, from
   interpolated points, with the destination's yaw. Turns leave the residual alone: move
   measurements stay at the multiples of ``sample_length`` of the path length.
3. The camera sees voxel indices 0..49 (§9.4). Kept from the reference and documented:
   no occlusion, no collision checks (the UAV may fly through trees, nodes may lie inside
   them, z may be 0), no sensor noise (§9.5).
4. Detection rate = distinct fruit voxels inside at least one view / fruit voxels in the
   world, so 1.0 is reachable (§9.6). ``info["detection_rate_reference"]`` is the same
   numerator over the sampled fruit count N, the reference's metric.
5. No destination. The budget feature of action-node p is
   (remaining budget - cost(current -> p)) / 10, the yaw term included; a slot is masked if
   that is < 0 or it is the current node. The episode terminates when no slot is
   affordable (in practice: less than ``yaw_cost`` left), or is truncated by the
   ``max_steps`` cap. The remaining budget never goes negative (§9.8, §9.9).
6. Reward (§5): exploration ``max(0, (T_prev - T) / T_prev)`` (0 if T_prev = 0), exploitation
   ``n_new / 100``; on termination ``- T / T0 - (fruit voxels not yet detected)``, the voxel
   count of decision 4 standing in for N (1 - rho). The terminal term is not applied on
   truncation. The stay penalty cannot occur (staying is masked). Coefficients are
   constructor arguments with the reference values as defaults.
7. GP (§4): utility = fruit voxels in view / fruit voxels in the world over 4-D poses with
   the raw yaw index, Matern 1.5, length scale 0.5, alpha 1e-10, never fitted, updated
   incrementally after every measurement (the refit's posterior). High-information lattice
   ``lattice_size``^3 x 4 (50 -> the reference's 500,000 points; smaller for tests and quick
   runs), threshold 0.4, beta 1, T0 = number of lattice points. Exact duplicate poses are not
   re-added (see :mod:`offripp.envs.fruit3d.belief`).
8. The sensor's seen-set is per episode, cleared at reset (§9.14). Layouts ``"random"``
   (default, with §1's quirks: corner-anchored squares on the 0.0198 lattice, the
   non-exhaustive spacing redraw, floor(w_i N) fruits) and ``"grid"``; training and
   evaluation use whatever layout the env is given (§9.13 does not arise).
9. Start pose (0, 0, 0), yaw 0, action-node 0; the per-step graph of §2 (20 positions in the
   shell 0.1 < r < 0.3 clipped to the cube, the current position kept in its slot).
10. Everything random comes from the env's seeded ``np_random``: the same reset seed
    gives the same world, budget, graphs and hence the same episode for the same actions
    (§9.15).
11. The Laplacian positional encoding is omitted: the graph is complete, its eigenspace
    is degenerate and the encoding arbitrary (§9.7).
"""

from __future__ import annotations

import math
from contextlib import nullcontext
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from offripp.envs.fruit3d.belief import ALPHA, BETA, LENGTH_SCALE, THRESHOLD, UtilityBelief
from offripp.envs.fruit3d.graph import NUM_ACTION_NODES, NUM_YAWS, STEP_COST_RULES, YAW_COST, ActionGraph
from offripp.envs.fruit3d.sensor import FruitSensor
from offripp.envs.fruit3d.world import LAYOUTS, FruitWorld
from offripp.envs.light.measurements import place_measurements
from offripp.parallel import blas_controller

BUDGET_FEATURE_SCALE = 10.0
START_POSITION = (0.0, 0.0, 0.0)
START_YAW = 0
NODE_FEATURE_DIM = 6


class Fruit3DEnv(gym.Env):
    """3D fruit identification on a per-step resampled 80-node action graph with a GP belief.

    ## Description
    A UAV with a travel budget flies over an orchard and photographs it; it should find as
    many fruit voxels as it can while reducing the GP uncertainty over the high-information
    lattice. ``gymnasium.make("offripp/Fruit3D-v0")``, or :func:`offripp.envs.make_env` with
    a :class:`~offripp.config.Fruit3DConfig`.

    ## Action Space
    ``Discrete(80)``: a slot of ``neighbors[current_node]`` (20 positions x 4 yaws, resampled
    every step); ``action_mask`` marks the affordable ones (the current node is masked).

    ## Observation Space
    A dict (below, "Observation").

    ## Rewards
    Exploration ``max(0, (T_prev - T) / T_prev)`` plus ``exploitation_weight`` per newly
    detected fruit voxel; on termination ``-T / T0 - (fruit voxels not detected)``
    (module docstring, item 6).

    ## Starting State
    A sampled world (or the given one), the pose (0, 0, 0) with yaw 0, a budget from
    ``budget_range`` (or the fixed one), the GP at its prior.

    ## Episode End
    Terminated when no slot is affordable; truncated after ``max_steps`` decisions.

    ## Arguments
        layout: tree layout of sampled worlds, "random" or "grid".
        budget_range: budgets are drawn uniformly from this range when ``budget`` is None
            (training: (7, 9)).
        budget: fixed budget (evaluation; the reference tests at 10); overrides ``budget_range``.
        lattice_size: points per spatial axis of the high-information lattice (50 = the
            reference; the cost per step grows with its cube, see the module
            :mod:`~offripp.envs.fruit3d.belief`).
        lattice_dtype: float type of the lattice-side GP arrays ("float32" or "float64").
        sample_length: path length between measurements.
        max_steps: decision cap; reaching it truncates the episode.
        yaw_cost: the yaw term of the step cost.
        step_cost: the step-cost rule, "yaw_change" (default), "graph" or "always"
            (module docstring, decision 1).
        turn_measures: whether a yaw-only turn takes a picture (decision 2).
        length_scale, alpha: GP hyper-parameters (fixed, never fitted).
        threshold, beta: high-information area is mean + beta * std >= threshold.
        exploration_weight: weight of the relative trace drop (T_prev - T) / T_prev.
        exploitation_weight: reward per newly detected fruit voxel (reference 1/100).
        terminal_trace_weight: weight of -T / T0 at termination.
        terminal_missed_weight: weight of -(fruit voxels not detected) at termination.
        invalid_action: what a masked action does. "penalize": nothing happens, reward
            ``invalid_action_penalty``, ``info["invalid_action"] = True`` (Gymnasium's env
            checker steps random actions); "raise": ValueError.
        render_mode: None or "rgb_array" (a matplotlib 3-D picture).
        world: if given, every reset replays this world (budget and graphs still come from
            the RNG); ``reset(options={"world": w})`` does so for one episode.
        blas_threads: BLAS threads inside ``reset`` and ``step`` (None: leave as is). One by
            default: the GP's small triangular solves and (m, T) products only contend
            with more (measured at lattice 50 on a busy 2-core machine: 70 ms per step with
            the default threading, 22 ms with one thread).

    Observation (dict): ``node_features`` (80, 6) float32 [x, y, z, yaw index, GP mean,
    GP std] (std last, as in the light env); ``neighbors`` (80, 80) int64, row i = the
    positions by distance from i's (its own first), each expanded to yaws 0..3;
    ``budget_feature`` (80, 1) float32; ``current_node`` int (4 slot + yaw); ``action_mask``
    (80,) int8 (1 = allowed) over the slots of ``neighbors[current_node]``. No positional
    encoding (module docstring, item 11). An action is a slot j of the current node's row.

    ## Version History
    * v0: the 3D RL-IPP reference task; ``step_cost`` and ``turn_measures`` select the step
      cost and turn rules (docs/fruit3d.md compares them), defaults unchanged since v0.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, layout: str = "random", budget_range: tuple[float, float] = (7.0, 9.0),
                 budget: float | None = None, lattice_size: int = 50, lattice_dtype: str = "float32",
                 sample_length: float = 0.2, max_steps: int = 256, yaw_cost: float = YAW_COST,
                 step_cost: str = "yaw_change", turn_measures: bool = True,
                 length_scale: float = LENGTH_SCALE, alpha: float = ALPHA,
                 threshold: float = THRESHOLD, beta: float = BETA,
                 exploration_weight: float = 1.0, exploitation_weight: float = 0.01,
                 terminal_trace_weight: float = 1.0, terminal_missed_weight: float = 1.0,
                 invalid_action: str = "penalize", invalid_action_penalty: float = -1.0,
                 render_mode: str | None = None, world: FruitWorld | None = None,
                 blas_threads: int | None = 1) -> None:
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        if not np.isfinite(yaw_cost) or yaw_cost < 0:
            raise ValueError(f"yaw_cost must be a non-negative number, got {yaw_cost}")
        if step_cost not in STEP_COST_RULES:
            raise ValueError(f"step_cost must be one of {', '.join(STEP_COST_RULES)}, got {step_cost!r}")
        # A turn on the spot (cost yaw_cost) must be affordable at the start, otherwise the
        # episode would be over before it began.
        if budget is not None and not (budget > 0 and budget >= yaw_cost):
            raise ValueError(f"budget must be positive and at least yaw_cost = {yaw_cost}, got {budget}")
        low, high = budget_range
        if not 0 < low <= high:
            raise ValueError(f"budget_range must satisfy 0 < low <= high, got {budget_range}")
        if budget is None and low < yaw_cost:
            raise ValueError(f"budget_range must start at yaw_cost = {yaw_cost} or more, got {budget_range}")
        if not isinstance(lattice_size, (int, np.integer)) or isinstance(lattice_size, bool) or lattice_size < 2:
            raise ValueError(f"lattice_size must be an integer >= 2, got {lattice_size!r}")
        if lattice_dtype not in ("float32", "float64"):
            raise ValueError(f"lattice_dtype must be 'float32' or 'float64', got {lattice_dtype!r}")
        if not sample_length > 0:
            raise ValueError(f"sample_length must be positive, got {sample_length}")
        if not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
            raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        if not length_scale > 0 or not alpha > 0:
            raise ValueError(f"length_scale and alpha must be positive, got {length_scale}, {alpha}")
        if invalid_action not in ("penalize", "raise"):
            raise ValueError("invalid_action must be 'penalize' or 'raise'")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        if world is not None and not isinstance(world, FruitWorld):
            raise ValueError(f"world must be a FruitWorld, got {type(world).__name__}")
        if blas_threads is not None and (not isinstance(blas_threads, (int, np.integer)) or blas_threads < 1):
            raise ValueError(f"blas_threads must be None or an integer >= 1, got {blas_threads!r}")
        self.layout = layout
        self.budget_range = (float(low), float(high))
        self.fixed_budget = None if budget is None else float(budget)
        self.lattice_size = int(lattice_size)
        self.sample_length = float(sample_length)
        self.max_steps = int(max_steps)
        self.yaw_cost = float(yaw_cost)
        self.step_cost = step_cost
        self.turn_measures = bool(turn_measures)
        self.exploration_weight = float(exploration_weight)
        self.exploitation_weight = float(exploitation_weight)
        self.terminal_trace_weight = float(terminal_trace_weight)
        self.terminal_missed_weight = float(terminal_missed_weight)
        self.invalid_action = invalid_action
        self.invalid_action_penalty = float(invalid_action_penalty)
        self.render_mode = render_mode
        self.fixed_world = world
        self.blas_threads = None if blas_threads is None else int(blas_threads)

        n = NUM_ACTION_NODES
        self.observation_space = spaces.Dict({
            "node_features": spaces.Box(-np.inf, np.inf, (n, NODE_FEATURE_DIM), np.float32),
            "neighbors": spaces.Box(0, n - 1, (n, n), np.int64),
            "budget_feature": spaces.Box(-np.inf, np.inf, (n, 1), np.float32),
            "current_node": spaces.Discrete(n),
            "action_mask": spaces.MultiBinary(n),
        })
        self.action_space = spaces.Discrete(n)
        # The belief and its lattice buffers are built once; reset only clears the posterior.
        self.belief = self._make_belief(self.lattice_size, length_scale, alpha, threshold, beta,
                                        np.dtype(lattice_dtype))
        self.world: FruitWorld | None = None
        self.graph: ActionGraph | None = None

    def _make_belief(self, lattice_size: int, length_scale: float, alpha: float, threshold: float,
                     beta: float, dtype: np.dtype) -> UtilityBelief:
        """The GP belief (a hook: the reference env of the benchmark builds its own)."""
        return UtilityBelief(lattice_size, length_scale, alpha, threshold, beta, dtype=dtype)

    def _make_sensor(self, world: FruitWorld) -> FruitSensor:
        """The camera over ``world`` (a hook, as :meth:`_make_belief`)."""
        return FruitSensor(world)

    def _blas_limit(self):
        if self.blas_threads is None:
            return nullcontext()
        return blas_controller().limit(limits=self.blas_threads, user_api="blas")

    # ------------------------------------------------------------------ episode set-up
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode. ``options``: ``"world"`` (a :class:`FruitWorld` to play) and
        ``"budget"`` (a budget for this episode); otherwise the fixed world / budget, else
        fresh ones drawn from the env's seeded RNG."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"world", "budget"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; known: 'world', 'budget'")
        world = options.get("world", self.fixed_world)
        if world is None:
            world = FruitWorld.sample(self.np_random, self.layout)
        elif not isinstance(world, FruitWorld):
            raise ValueError(f"options['world'] must be a FruitWorld, got {type(world).__name__}")
        budget = options.get("budget", self.fixed_budget)
        if budget is None:
            budget = float(self.np_random.uniform(*self.budget_range))
        elif not (budget > 0 and budget >= self.yaw_cost):
            raise ValueError(f"budget must be positive and at least yaw_cost = {self.yaw_cost}, got {budget}")
        self.world = world
        self.sensor = self._make_sensor(world)
        self.belief.reset()
        self.total_budget = float(budget)
        self.remaining_budget = float(budget)
        self.residual = 0.0
        self.steps = 0
        self.path_length = 0.0
        self.cov_trace = self.belief.trace
        self.last_new_fruit_voxels = 0
        self._reward_terms = (0.0, 0.0, 0.0)
        self._measurement_poses: list[np.ndarray] = []
        self._measurement_utilities: list[float] = []
        start = np.array(START_POSITION)
        self.graph = ActionGraph.sample(self.np_random, start, 0, self.yaw_cost, step_cost=self.step_cost)
        self.current_node = START_YAW  # slot 0, yaw 0
        self.trajectory = [self.pose.copy()]
        self._terminated = False
        with self._blas_limit():
            obs = self.observation()
        return obs, self._info()

    # ------------------------------------------------------------------ state summaries
    @property
    def pose(self) -> np.ndarray:
        """(4,) current [x, y, z, yaw index]."""
        return self.graph.poses[self.current_node]

    @property
    def measurement_poses(self) -> np.ndarray:
        """(M, 4) [x, y, z, yaw] of every camera shot this episode, in order."""
        return np.array(self._measurement_poses).reshape(-1, 4)

    @property
    def measurement_utilities(self) -> np.ndarray:
        """(M,) utility of every shot (fruit voxels in view / fruit voxels in the world)."""
        return np.array(self._measurement_utilities)

    @property
    def fruits_detected(self) -> int:
        """Distinct fruit voxels that were inside at least one view this episode."""
        return self.sensor.fruit_voxels_seen

    @property
    def detection_rate(self) -> float:
        """Detected fruit voxels / fruit voxels in the world (decision 4)."""
        return self.fruits_detected / self.world.num_fruit_voxels

    @property
    def detection_rate_reference(self) -> float:
        """Detected fruit voxels / sampled fruit count N (the reference's metric)."""
        return self.fruits_detected / self.world.num_sampled

    @property
    def rmse(self) -> float:
        """RMSE between the true voxel grid (0/1/2) and the observed one (reference metric)."""
        # An integer sum of squares, so the same float as the mean over the 50^3 grids.
        return math.sqrt(self.sensor.squared_error / self.world.grid.size)

    def budget_feature(self) -> np.ndarray:
        """(80,) (remaining budget - cost(current -> p)) / 10, float64."""
        return (self.remaining_budget - self.graph.cost_from(self.current_node)) / BUDGET_FEATURE_SCALE

    def action_mask(self, budget_feature: np.ndarray | None = None) -> np.ndarray:
        """(80,) int8 over the current node's neighbour slots: 1 where affordable and not
        the current node itself."""
        feature = self.budget_feature() if budget_feature is None else budget_feature
        row = self.graph.neighbors[self.current_node]
        return ((feature[row] >= 0) & (row != self.current_node)).astype(np.int8)

    def observation(self) -> dict[str, Any]:
        """The observation of the current state, as ``reset`` and ``step`` return it (fresh
        arrays); after :meth:`move_to` it is what ``step`` would have returned."""
        feature = self.budget_feature()
        mean, std = self.belief.predict(self.graph.poses)
        node_features = np.empty((NUM_ACTION_NODES, NODE_FEATURE_DIM), dtype=np.float32)
        node_features[:, :4] = self.graph.poses
        node_features[:, 4] = mean
        node_features[:, 5] = std
        self._mask = self.action_mask(feature)
        return {
            "node_features": node_features,
            # Copies: Gymnasium requires fresh arrays per call (users keep observations).
            "neighbors": self.graph.neighbors.copy(),
            "budget_feature": feature.astype(np.float32)[:, None],
            "current_node": int(self.current_node),
            "action_mask": self._mask.copy(),
        }

    def _info(self, invalid: bool = False) -> dict[str, Any]:
        exploration, exploitation, terminal = self._reward_terms
        return {
            "action_mask": self._mask.copy(),
            "remaining_budget": self.remaining_budget,
            "budget": self.total_budget,
            "detection_rate": self.detection_rate,
            "detection_rate_reference": self.detection_rate_reference,
            "fruits_detected": self.fruits_detected,
            "fruit_voxels": self.world.num_fruit_voxels,
            "fruits_placed": self.world.num_fruits,
            "fruits_sampled": self.world.num_sampled,
            "new_fruit_voxels": self.last_new_fruit_voxels,
            "cov_trace": self.cov_trace,
            "high_info_points": self.belief.high_info_count,
            "rmse": self.rmse,
            "steps": self.steps,
            "path_length": self.path_length,
            "num_measurements": len(self._measurement_poses),
            "pose": tuple(float(v) for v in self.pose),
            "reward_exploration": exploration,
            "reward_exploitation": exploitation,
            "reward_terminal": terminal,
            "success": self._terminated,
            "invalid_action": invalid,
        }

    # ------------------------------------------------------------------ dynamics
    def step(self, action: int):
        if self.graph is None:
            raise RuntimeError("call reset() before step()")
        if self._terminated or self.steps >= self.max_steps:
            raise RuntimeError("the episode is over; call reset()")
        action = int(action)
        if not 0 <= action < NUM_ACTION_NODES or not self._mask[action]:
            if self.invalid_action == "raise":
                raise ValueError(
                    f"action {action} is masked at node {self.current_node} "
                    f"(allowed slots: {np.flatnonzero(self._mask).tolist()})")
            self.steps += 1
            self.last_new_fruit_voxels = 0
            self._reward_terms = (0.0, 0.0, 0.0)
            truncated = self.steps >= self.max_steps
            with self._blas_limit():
                obs = self.observation()
            return obs, self.invalid_action_penalty, False, truncated, self._info(invalid=True)
        with self._blas_limit():
            reward = self.move_to(int(self.graph.neighbors[self.current_node, action]))
            obs = self.observation()
        terminated = not self._mask.any()
        if terminated:
            self._terminated = True
            terminal = -(self.terminal_trace_weight * self.cov_trace / self.belief.initial_trace
                         + self.terminal_missed_weight * (self.world.num_fruit_voxels - self.fruits_detected))
            self._reward_terms = self._reward_terms[:2] + (terminal,)
            reward += terminal
        truncated = not terminated and self.steps >= self.max_steps
        return obs, float(reward), terminated, truncated, self._info()

    def move_to(self, node: int) -> float:
        """Move to action-node ``node`` of the current graph, measure, update the belief,
        resample the graph; returns the step reward without the terminal term. ``step``
        checks the mask first; this assumes the move is allowed."""
        graph = self.graph
        slot, yaw = divmod(int(node), NUM_YAWS)
        current_slot = self.current_node // NUM_YAWS
        start, end = graph.positions[current_slot], graph.positions[slot]
        cost = graph.cost(self.current_node, node)
        if slot == current_slot:
            # Yaw-only turn (decision 2): one look from here with the new yaw, or none.
            points = start[None, :].copy() if self.turn_measures else np.empty((0, 3))
        else:
            points, self.residual = place_measurements(start, end, self.residual, self.sample_length)
        new = 0
        poses = np.column_stack([points, np.full(len(points), float(yaw))])
        utilities = np.empty(len(points))
        for i, point in enumerate(points):
            shot = self.sensor.measure(point, yaw)
            new += shot.new_fruit_voxels
            utilities[i] = shot.fruit_count / self.world.num_fruit_voxels
            self._measurement_poses.append(poses[i])
            self._measurement_utilities.append(float(utilities[i]))
        if len(points):
            self.belief.add(poses, utilities)
        # Rounding cannot make an allowed move overdraw (the mask tests the same difference),
        # the clamp only guards against it.
        self.remaining_budget = max(self.remaining_budget - cost, 0.0)
        self.path_length += float(graph.distances[current_slot, slot])
        previous_trace = self.cov_trace
        self.cov_trace = self.belief.trace
        exploration = (max(0.0, (previous_trace - self.cov_trace) / previous_trace)
                       if previous_trace > 0 else 0.0)
        exploration *= self.exploration_weight
        exploitation = self.exploitation_weight * new
        self._reward_terms = (exploration, exploitation, 0.0)
        self.last_new_fruit_voxels = new
        self.graph = ActionGraph.sample(self.np_random, end, slot, self.yaw_cost, step_cost=self.step_cost)
        self.current_node = int(node)
        self.steps += 1
        self.trajectory.append(self.pose.copy())
        return float(exploration + exploitation)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from offripp.envs.fruit3d.render import render_frame

        return render_frame(self)
