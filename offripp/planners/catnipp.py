"""A trained CAtNIPP checkpoint as a :class:`~offripp.planners.base.Planner`.

The checkpoint may hold either network: the light one (architecture "catnipp-v1", acts on
``LightIntensityEnv`` observations) or the fruit3d one ("catnipp3d-v1", ``Fruit3DEnv``);
the planner checks the first observation of every episode against it and names the file
when they do not match.

Modes:

* ``greedy`` (default): the arg-max slot, the paper's "greedy variant".
* ``sample``: draw from the policy with the planner's own seeded generator.
* ``ts``: trajectory sampling, the reference's second test-time variant
  (``docs/design/catnipp-reference.md`` §7; see :class:`CatnippPlanner`).
  Light only: its fantasy belief is the light env's GP and graph.

The LSTM state starts at zero on ``reset`` and is carried across decisions.

Trajectory sampling (``mode="ts"``)
    At a planning iteration, from the current real state and the carried LSTM state, run
    ``num_samples`` rollouts of up to ``plan_steps`` decisions with the network: rollout 0
    takes the arg-max slot, rollouts 1..S-1 sample from the policy. The rollouts advance in
    lock-step, one network forward per step for all rollouts still running (a rollout
    stops at the destination). Every rollout plays on its own :class:`FantasyBelief`, the
    reference's "measurement off" step: a copy of the GP receives zero-valued fake
    measurements at the points the real robot would measure (same spacing and carried
    residual; only the variance matters), node means stay frozen at the real values, node
    stds and the budget feature / action mask follow the fantasised belief and the
    remaining budget, and the high-information area stays the current real one. Score =
    Tr(P) over that area at the rollout's end (sum of fantasised grid variances over
    ``env.high_info``); the lowest wins (ties: the lower index, so the greedy rollout wins
    ties). The first ``execute`` (default 3) moves of the winner are then executed, one per
    ``act`` call, with real measurements; then the planner replans.

    LSTM state (``carry_state``): ``"rollout_end"`` (default, as the reference) carries the
    state from the END of the winning rollout (up to ``plan_steps`` decisions ahead of the
    robot) into the next planning iteration; ``"executed"`` carries the state after the
    last *executed* move instead (the state the policy would have had acting greedily along
    the executed prefix), which is the self-consistent choice.

    Differences from the reference (deliberate):

    * Seeded: sampling uses the planner's ``torch.Generator``, reseeded from ``seed`` on
      every ``reset`` (the reference seeds from wall-clock time), so a ts run is
      reproducible for a seed and an instance.
    * One process, lock-step batch (the reference runs one process per rollout on a deep
      copy of the whole environment). Results are the same up to batched-vs-single float
      rounding in the forward pass.
    * Fake measurements go through our :class:`~offripp.envs.light.gp.IncrementalGP` (copied
      per rollout) with its jitter policy, so coinciding fantasy points never fail.
    * Safety net: a planned move that is masked in the real observation (or starts from an
      unexpected node) triggers an immediate replan. With the env's deterministic budget
      mask this does not happen in practice.
    * Planning time (``offripp evaluate``: wall time inside ``act``) contains the rollouts,
      their GP updates and the selection, but no environment copy and no process-pool
      start-up as in the reference, so it is lower than the reference's ts times. Moves
      executed from a stored plan cost almost nothing; the cost sits in the planning
      ``act`` calls.

    Rollouts never modify the real environment or its GP (checked in the tests).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from offripp.config import TASKS
from offripp.io import checkpoint_file
from offripp.envs.light.measurements import place_measurements
from offripp.nets import ARCHITECTURES, CatnippNet, observations_to_input
from offripp.nets.checkpoint import CheckpointError, load_checkpoint, load_model_state

MODES = ("greedy", "sample", "ts")
CARRY_STATES = ("rollout_end", "executed")
_BUDGET_FEATURE_SCALE = 10.0  # the env's constant (envs/light/env.py), repeated for the fantasy belief


def load_catnipp(path: str | Path, task: str | None = None, waypoints: bool = False) -> CatnippNet:
    """Load the policy network of any checkpoint with CAtNIPP weights (PPO last.pt or
    snapshot), light or fruit3d (the class its architecture names); given ``task``, a
    network of the other task raises CheckpointError naming the file. A network trained with
    waypoint targets (``BCConfig.waypoint_steps``) points at nodes, not neighbour slots: it
    loads only with ``waypoints=True`` (the waypoint planner), which in turn refuses any other."""
    if task is not None and task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose from {', '.join(TASKS)}")
    payload = load_checkpoint(path, tuple(ARCHITECTURES))
    trained_on_waypoints = bool((payload.get("config") or {}).get("waypoint_steps"))
    if trained_on_waypoints and not waypoints:
        raise CheckpointError(f"{path}: trained with waypoint targets (BCConfig.waypoint_steps): its pointer "
                              f"scores nodes, not neighbour slots; play it as waypoint:{path}")
    if waypoints and not trained_on_waypoints:
        raise CheckpointError(f"{path}: not trained with waypoint targets (BCConfig.waypoint_steps is 0); "
                              f"play it as bc:{path} or catnipp:{path}")
    network = ARCHITECTURES[payload["architecture"]]
    if task is not None and network.task != task:
        raise CheckpointError(f"{path}: holds a {network.task} network ({network.architecture}), "
                              f"which cannot play the {task} task")
    net = network()
    load_model_state(net, payload, path)
    net.eval()
    return net


class TorchWaypointNetwork:
    """A network trained with waypoint targets, in PyTorch, for the waypoint planner
    (:class:`~offripp.planners.waypoint.WaypointPlanner`; ``path``: a BC run folder or
    checkpoint). One encoder pass per decision computes the decision rows and the
    candidates' rows alone (:meth:`~offripp.nets.CatnippTrunk.forward_with_nodes`)."""

    def __init__(self, path: str | Path) -> None:
        self.net = load_catnipp(checkpoint_file(path), "light", waypoints=True)  # refuses a next-move network
        self.uses_pos_encoding = self.net.uses_pos_encoding

    def initial_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.net.initial_state(1)

    @torch.no_grad()
    def decide(self, obs: dict[str, Any], state: tuple[torch.Tensor, torch.Tensor],
               candidates: np.ndarray) -> tuple[np.ndarray, tuple[torch.Tensor, torch.Tensor]]:
        x = observations_to_input([obs], *state)
        if not len(candidates):
            out = self.net.trunk(x)
            return np.empty(0, np.float32), (out.hidden, out.cell)
        out, embeddings = self.net.trunk.forward_with_nodes(x, torch.from_numpy(candidates)[None, :])
        return self.net.pointer.scores(out.decision, embeddings)[0].numpy(), (out.hidden, out.cell)


class FantasyBelief:
    """A private copy of the robot's belief for "measurement off" rollouts.

    Built from a :class:`~offripp.envs.light.LightIntensityEnv` in any state; the env is
    only read. ``move_to`` mirrors ``env.move_to`` except that measurements are fake
    zeros on a copied GP, node means stay at the real values and the high-information
    area is not recomputed. ``observation`` has the env's keys and dtypes (arrays that do
    not change, the neighbour table and positional encoding, are shared, not copied).
    """

    def __init__(self, env: Any, pos_encoding: np.ndarray | None = None) -> None:
        self.graph = env.graph
        self.num_nodes = int(env.num_nodes)
        self.sample_length = float(env.sample_length)
        self.gp = copy.deepcopy(env.gp)
        self.node_mean = np.array(env.node_mean, dtype=np.float64)  # frozen (copied)
        self.high_info = np.array(env.high_info, dtype=bool)  # frozen: the current real area
        self.current_node = int(env.current_node)
        self.remaining_budget = float(env.remaining_budget)
        self.residual = float(env.residual)
        self.pos_encoding = pos_encoding
        self._to_destination = self.graph.to_destination
        self._coords32 = np.asarray(self.graph.coords, dtype=np.float32)
        self._mean32 = self.node_mean.astype(np.float32)
        self.node_std = np.sqrt(np.maximum(self.gp._var[: self.num_nodes], 0.0))
        self.route = [self.current_node]

    @property
    def grid_var(self) -> np.ndarray:
        return np.maximum(self.gp._var[self.num_nodes:], 0.0)

    def cov_trace(self) -> float:
        """Fantasised Tr(P) over the frozen high-information area."""
        return float(self.grid_var[self.high_info].sum())

    def budget_feature(self) -> np.ndarray:
        return (self.remaining_budget - self.graph.shortest_row(self.current_node)
                - self._to_destination) / _BUDGET_FEATURE_SCALE

    def action_mask(self, feature: np.ndarray | None = None) -> np.ndarray:
        feature = self.budget_feature() if feature is None else feature
        mask = (feature[self.graph.neighbors[self.current_node]] > 0).astype(np.int8)
        mask[0] = 0
        if self.current_node == 0:
            mask[:] = 0
        return mask

    def observation(self) -> dict[str, Any]:
        feature = self.budget_feature()
        node_features = np.empty((self.num_nodes, 4), dtype=np.float32)
        node_features[:, :2] = self._coords32
        node_features[:, 2] = self._mean32
        node_features[:, 3] = self.node_std
        obs = {
            "node_features": node_features,
            "neighbors": self.graph.neighbors,
            "budget_feature": feature.astype(np.float32)[:, None],
            "current_node": self.current_node,
            "action_mask": self.action_mask(feature),
        }
        if self.pos_encoding is not None:
            obs["pos_encoding"] = self.pos_encoding
        return obs

    def move_to(self, node: int) -> None:
        coords = self.graph.coords
        start, end = coords[self.current_node], coords[node]
        points, self.residual = place_measurements(start, end, self.residual, self.sample_length)
        if len(points):
            self.gp.add(points, np.zeros(len(points)))
            self.node_std = np.sqrt(np.maximum(self.gp._var[: self.num_nodes], 0.0))
        length = float(np.hypot(*(end - start)))
        self.remaining_budget = max(self.remaining_budget - length, 0.0)
        self.current_node = int(node)
        self.route.append(self.current_node)

    def step(self, slot: int) -> None:
        """Take neighbour slot ``slot`` of the current node (no mask check)."""
        self.move_to(int(self.graph.neighbors[self.current_node, int(slot)]))


@dataclass
class Rollout:
    """One ts rollout: the slots and nodes it took, its score and LSTM states.

    ``states[t]`` is the (hidden, cell) pair after decision t (each (1, D)); the state at the
    rollout's end is ``states[-1]``.
    """

    greedy: bool
    start_node: int
    slots: list[int] = field(default_factory=list)
    nodes: list[int] = field(default_factory=list)
    states: list[tuple[torch.Tensor, torch.Tensor]] = field(default_factory=list)
    score: float = float("inf")

    @property
    def reached_destination(self) -> bool:
        return bool(self.nodes) and self.nodes[-1] == 0


class CatnippPlanner:
    """Acts with a CAtNIPP policy network loaded from ``path``.

    Args:
        path: checkpoint with CAtNIPP weights (light or fruit3d network).
        mode: ``"greedy"``, ``"sample"`` or ``"ts"`` (module docstring; ts: light only).
        seed: seeds the sampling generator (reseeded on every ``reset``).
        threads: if set, ``torch.set_num_threads(threads)`` on ``reset``.
        plan_steps, num_samples, execute, carry_state: ts only; decisions per rollout,
            rollouts per planning iteration (1 greedy + num_samples - 1 sampled), moves
            executed per iteration, and which LSTM state to carry forward.
        task: if given ("light" or "fruit3d"), a checkpoint of the other task's network
            is refused at construction (``make_planner`` passes the evaluation's task).

    In ts mode ``reset`` needs the environment (the robot's belief); ``stats`` counts
    planning iterations, rollout decisions, network forwards and the planning wall time,
    and ``last_rollouts`` / ``last_choice`` keep the latest iteration's rollouts.
    """

    def __init__(self, path: str | Path, mode: str = "greedy", seed: int = 0, threads: int | None = None,
                 plan_steps: int = 15, num_samples: int = 4, execute: int = 3,
                 carry_state: str = "rollout_end", task: str | None = None) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(map(repr, MODES))}, got {mode!r}")
        if carry_state not in CARRY_STATES:
            raise ValueError(f"carry_state must be 'rollout_end' or 'executed', got {carry_state!r}")
        if int(plan_steps) < 1 or int(num_samples) < 1 or int(execute) < 1:
            raise ValueError("plan_steps, num_samples and execute must be >= 1")
        self.path = Path(path)
        self.net = load_catnipp(self.path, task)
        if mode == "ts" and self.net.task != "light":
            raise ValueError(f"{self.path}: trajectory sampling (mode='ts') is implemented for the light task "
                             f"only, this is a {self.net.task} network ({self.net.architecture}); "
                             "use mode='greedy' or 'sample'")
        # Read by the light evaluation to build its env with or without the encoding.
        self.uses_pos_encoding = self.net.uses_pos_encoding
        self.mode = mode
        self.seed = int(seed)
        self.threads = threads
        self.plan_steps = int(plan_steps)
        self.num_samples = int(num_samples)
        self.execute = int(execute)
        self.carry_state = carry_state
        self.name = f"catnipp:{self.path}"
        self.generator = torch.Generator().manual_seed(self.seed)
        self.env: Any = None
        self._reset_ts_state()

    def _reset_ts_state(self) -> None:
        # None in ts mode: a planned move has no single policy distribution behind it.
        self.last_action_probs: np.ndarray | None = None
        self._queue: list[tuple[int, int, tuple[torch.Tensor, torch.Tensor]]] = []
        self.last_rollouts: list[Rollout] = []
        self.last_choice = -1
        self.stats = {"iterations": 0, "rollout_decisions": 0, "forwards": 0, "replans_invalid": 0,
                      "plan_time_s": 0.0}

    def check_observation(self, obs: dict[str, Any]) -> None:
        """Raise CheckpointError naming the file if ``obs`` is not from the network's env."""
        net = self.net
        features = np.shape(obs["node_features"])[-1]
        if features != net.node_dim or (net.uses_pos_encoding and "pos_encoding" not in obs):
            wanted = f"{net.node_dim} node features" + (" and 'pos_encoding'" if net.uses_pos_encoding else "")
            raise CheckpointError(
                f"{self.path}: holds a {net.task} network ({net.architecture}) that needs {wanted}; these "
                f"observations have {features} node features{'' if 'pos_encoding' in obs else ' and no pos_encoding'} "
                f"(an environment of another task?)")

    def reset(self, obs: dict[str, Any], env: Any = None) -> None:
        self.check_observation(obs)
        # threads=None leaves torch's process-wide setting alone (evaluation workers are
        # spawned with one thread each already).
        if self.threads:
            torch.set_num_threads(self.threads)
        self.hidden, self.cell = self.net.initial_state(1)
        self.generator.manual_seed(self.seed)
        self._reset_ts_state()
        if self.mode == "ts":
            if env is None:
                raise ValueError("CatnippPlanner(mode='ts') needs the environment (the robot's belief) at reset")
            self.env = env
            self._pos_encoding = obs["pos_encoding"]

    @torch.no_grad()
    def act(self, obs: dict[str, Any]) -> int:
        if self.mode == "ts":
            return self._act_ts(obs)
        log_probs, _, out = self.net(observations_to_input([obs], self.hidden, self.cell))
        self.hidden, self.cell = out.hidden, out.cell
        # The policy this decision was drawn from, recorded by dataset collection.
        self.last_action_probs = log_probs[0].exp().numpy()
        if self.mode == "greedy":
            return int(torch.argmax(log_probs[0]))
        return int(torch.multinomial(log_probs[0].exp(), 1, generator=self.generator))

    # ------------------------------------------------------------------ trajectory sampling
    def _act_ts(self, obs: dict[str, Any]) -> int:
        current = int(obs["current_node"])
        mask = obs["action_mask"]
        if self._queue:
            node, slot, _ = self._queue[0]
            if node != current or not mask[slot]:
                self._queue.clear()
                self.stats["replans_invalid"] += 1
        if not self._queue:
            start = time.perf_counter()
            self._queue = self._plan(current)
            self.stats["plan_time_s"] += time.perf_counter() - start
        node, slot, state = self._queue.pop(0)
        if not mask[slot]:
            raise RuntimeError(f"ts planned masked slot {slot} at node {current}")  # cannot happen
        if self.carry_state == "executed":
            self.hidden, self.cell = state
        return slot

    def _plan(self, current: int) -> list[tuple[int, int, tuple[torch.Tensor, torch.Tensor]]]:
        """One planning iteration: rollouts, selection; returns the moves to execute and
        (rollout_end) sets the carried LSTM state."""
        env = self.env
        if int(env.current_node) != current:
            raise RuntimeError(f"the observation is at node {current}, the environment at {env.current_node}")
        rollouts = self.rollouts()
        scores = np.array([r.score for r in rollouts])
        choice = int(np.argmin(scores))  # first minimum: the greedy rollout wins ties
        best = rollouts[choice]
        self.last_rollouts, self.last_choice = rollouts, choice
        self.stats["iterations"] += 1
        if not best.slots:
            raise RuntimeError(f"no allowed move at node {current}")
        if self.carry_state == "rollout_end":
            self.hidden, self.cell = best.states[-1]
        count = min(self.execute, len(best.slots))
        froms = [best.start_node] + best.nodes[:-1]
        return [(froms[t], best.slots[t], best.states[t]) for t in range(count)]

    @torch.no_grad()
    def rollouts(self) -> list[Rollout]:
        """Run the ts rollouts from the environment's current state and the carried LSTM
        state (the environment and the carried state are not modified)."""
        env = self.env
        count = self.num_samples
        beliefs = [FantasyBelief(env, self._pos_encoding) for _ in range(count)]
        records = [Rollout(greedy=i == 0, start_node=int(env.current_node)) for i in range(count)]
        hidden = self.hidden.expand(count, -1).clone()
        cell = self.cell.expand(count, -1).clone()
        active = list(range(count))
        for _ in range(self.plan_steps):
            observations, still = [], []
            for i in active:
                if beliefs[i].current_node == 0:
                    continue
                obs = beliefs[i].observation()
                if not obs["action_mask"].any():
                    continue  # dead end (cannot happen with the budget mask); the rollout stops
                observations.append(obs)
                still.append(i)
            active = still
            if not active:
                break
            index = torch.as_tensor(active)
            log_probs, _, out = self.net(observations_to_input(observations, hidden[index], cell[index]))
            self.stats["forwards"] += 1
            slots = torch.argmax(log_probs, dim=-1)
            sampled = [r for r, i in enumerate(active) if i != 0]
            if sampled:
                rows = torch.as_tensor(sampled)
                draws = torch.multinomial(log_probs[rows].exp(), 1, generator=self.generator)[:, 0]
                slots[rows] = draws
            hidden[index], cell[index] = out.hidden, out.cell
            for r, i in enumerate(active):
                slot = int(slots[r])
                beliefs[i].step(slot)
                record = records[i]
                record.slots.append(slot)
                record.nodes.append(beliefs[i].current_node)
                record.states.append((out.hidden[r : r + 1].clone(), out.cell[r : r + 1].clone()))
            self.stats["rollout_decisions"] += len(active)
        for belief, record in zip(beliefs, records):
            record.score = belief.cov_trace()
        return records
