"""Online planning on a robot: odometry and readings in, one waypoint out.

A mission (:meth:`OnlinePlanner.start`) builds a roadmap over the robot's square arena in
metres, runs the belief and the planner in planner units (the unit square, see
:mod:`offripp.deploy.arena`) and answers every :meth:`OnlinePlanner.next_waypoint` with a
:class:`Decision` in metres. The robot drives to the waypoint however it likes, sends the
readings it took on the way (:meth:`OnlinePlanner.observe`, any spacing) and asks again on
arrival.

Rules (what a robot integrator needs to know):

* **Readings** are normalised by ``value_range`` ((value - lo) / (hi - lo); the policies
  were trained on fields in [0, 1]). NaN or infinite values, and positions outside the
  arena, raise :class:`~offripp.deploy.arena.DeployError`; nothing reaches the belief.
  A value more than ``value_tolerance`` (a fraction of hi - lo, default 0.5: room for
  sensor noise) outside ``value_range`` is refused (``value_policy="refuse"``, default) or
  clipped onto that band and counted in ``Decision.values_clipped`` (``"clip"``): raw
  0-255 readings sent with the default range [0, 1] are a mistake, not a reading.
  With ``reading_policy="spacing"`` (default) the belief takes one reading per
  ``sample_length`` (0.2 units = 0.2 L metres) of reported path, the first one
  ``sample_length`` after the start, as the simulator measured: the policies' node
  std features then mean what they meant in training, however fast the sensor is. The
  others are validated and logged but not used. ``"all"`` feeds every reading.
  ``max_readings_per_decision`` and ``max_readings`` (0: no limit) cap what one decision
  and the whole mission feed to the GP (each kept reading costs O(m^2)): beyond the
  first cap the kept readings are thinned to ones evenly spaced by distance along the
  reported path; beyond the second they are not used (``Decision.readings_capped``).
* **GP noise**: ``alpha`` is the reading noise variance in normalised units. The
  default, 1e-4 (a reading std of 1% of the value range), suits a camera or photodiode
  reading; the simulator's noise-free 1e-10 is what ``offripp evaluate`` uses.
* **Budget** is charged by the distance the robot reported travelling: the polyline
  through every reported position (readings and waypoint requests, in order), or the
  odometer distance passed as ``travelled`` to :meth:`next_waypoint` instead. A
  ``travelled`` of 0 counts as absent (the polyline is charged): a robot whose readings
  moved did move.
* **Mission checks**: start and destination must differ, the budget must be at most
  ``MAX_BUDGET_UNITS`` arena sides, and ``value_range`` must have a finite width.
* **Finite input**: the observation a planner decides on is checked to be finite first
  (a DeployError otherwise), so no network ever runs on NaN.
* **Snapping**: the planner decides from one roadmap node, the *snapped node*: the
  waypoint the robot was sent to if it reports a position within ``arrival_tolerance``
  of it (it arrived, as a goal tolerance says), otherwise the node nearest to the
  reported position (ties: the lower index). Without the first rule a robot parked a
  centimetre off its waypoint could snap to a neighbouring node and be sent back and
  forth. The snap offset d (reported position to the snapped node) is charged in
  advance: the planner plans with ``remaining - d``. Any move it allows then costs at
  most d + edge length when driven straight from the real position, so the destination
  stays reachable. A robot that stopped short or drifted gets a valid waypoint the same
  way; offsets below ``snap_tolerance`` count as zero.
* **Reachability**: ``Decision.destination_reachable`` says whether the shortest roadmap
  path from the snapped node to the destination fits in ``remaining - d``. When the
  planner has no allowed move (the budget is tight) the waypoint is the next node on that
  shortest path, reachable or not, and the decision says so.
* **Done** when the snapped node is the destination. After ``max_decisions`` decisions
  the planner is no longer asked: waypoints follow the shortest path home.
* Every :meth:`next_waypoint` call is one decision (a network planner's LSTM state
  advances); ask once per arrival.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import numpy as np

from offripp.config import ConfigBase, ConfigError
from offripp.deploy.arena import Arena, DeployError, finite_number
from offripp.deploy.belief import RobotBelief
from offripp.deploy.onnx_runtime import OnnxPlanner
from offripp.envs.light import Instance, InstanceError
from offripp.envs.light.graph import UNREACHABLE
from offripp.planners import Planner, make_planner

READING_POLICIES = ("spacing", "all")
VALUE_POLICIES = ("refuse", "clip")
# A budget of more than 1000 arena sides has no use (the decision cap ends a mission long
# before) and keeps the budget feature finite for any side.
MAX_BUDGET_UNITS = 1000.0
# Start and destination closer than this (planner units) are the same point.
_SAME_POINT = 1e-9
# Path lengths are sums of rounded segment lengths; a reading exactly one spacing after
# the last one must not be lost to the last bit.
_SPACING_SLACK = 1e-9


@dataclass
class MissionConfig(ConfigBase):
    """Settings of an online mission that are not the mission itself (planner units where
    lengths are concerned; see :mod:`offripp.deploy.arena` for metres)."""

    k: int = 20
    sample_length: float = 0.2
    length_scale: float = 0.45
    alpha: float = 1e-4  # reading noise variance, normalised units (std 1% of value_range)
    threshold: float = 0.4
    beta: float = 1.0
    reading_policy: str = "spacing"
    max_decisions: int = 256
    snap_tolerance: float = 1e-9
    arrival_tolerance: float = 0.02  # reported within this of the waypoint = arrived (3 cm at 1.5 m)
    arena_margin: float = 0.0  # metres outside the arena still accepted (clipped)
    value_policy: str = "refuse"  # readings beyond value_tolerance outside value_range: refuse or clip
    value_tolerance: float = 0.5  # fraction of (hi - lo) a reading may lie outside value_range (noise)
    max_readings_per_decision: int = 0  # readings one decision feeds to the GP (0: no limit)
    max_readings: int = 0  # readings the whole mission feeds to the GP (0: no limit)

    def validate(self) -> None:
        if self.reading_policy not in READING_POLICIES:
            raise ConfigError(f"MissionConfig.reading_policy must be one of {READING_POLICIES}, "
                              f"got {self.reading_policy!r}")
        if self.value_policy not in VALUE_POLICIES:
            raise ConfigError(f"MissionConfig.value_policy must be one of {VALUE_POLICIES}, "
                              f"got {self.value_policy!r}")
        if not 0 <= self.value_tolerance <= 1e6 or self.max_readings_per_decision < 0 or self.max_readings < 0:
            raise ConfigError("MissionConfig: value_tolerance in [0, 1e6], max_readings_per_decision >= 0 and "
                              "max_readings >= 0 (0: no limit)")
        if not self.alpha > 0 or not self.sample_length > 0 or not self.length_scale > 0:
            raise ConfigError("MissionConfig.alpha, sample_length and length_scale must be > 0")
        if (self.k < 2 or self.max_decisions < 1 or self.snap_tolerance < 0 or self.arena_margin < 0
                or self.arrival_tolerance < 0):
            raise ConfigError("MissionConfig: k >= 2, max_decisions >= 1, and snap_tolerance, arrival_tolerance, "
                              "arena_margin >= 0")


@dataclass
class Decision:
    """One answer to the robot (metres, milliseconds).

    ``waypoint``: the node to drive to; ``node``: its roadmap index; ``remaining_budget``:
    the budget left after the travel reported so far; ``done``: the robot is at the
    destination (the waypoint is the destination); ``destination_reachable``: see the
    module docstring; ``cov_trace``: Tr(P) of the belief over its high-information area;
    ``belief_ms`` (GP update with the new readings), ``observation_ms`` (snapping, budget
    feature and mask), ``planner_ms`` (the planner's decision), ``decision_ms`` (all three);
    ``snapped_node`` and ``snap_offset`` (metres): where the robot was taken to be.
    """

    waypoint: tuple[float, float]
    node: int
    remaining_budget: float
    done: bool
    destination_reachable: bool
    cov_trace: float
    belief_ms: float
    observation_ms: float
    planner_ms: float
    decision_ms: float
    step: int
    snapped_node: int
    snap_offset: float
    planned: bool = True  # False: shortest path home (no allowed move, decision cap or done)
    readings_used: int = 0  # readings this decision fed to the GP
    readings_capped: int = 0  # readings kept by the reading policy but dropped by the reading caps
    values_clipped: int = 0  # readings since the last decision clipped by value_policy="clip"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class _Reading:
    point: np.ndarray  # planner units
    value: float  # normalised
    along: float = 0.0  # planner units of reported path since the mission's start


class OnlinePlanner:
    """A planner driven by a robot; build it with :meth:`from_spec`, then ``start`` a
    mission, ``observe`` readings and ask ``next_waypoint`` on every arrival."""

    def __init__(self, planner: Planner, spec: str = "", config: MissionConfig | None = None) -> None:
        self.planner = planner
        self.spec = spec or getattr(planner, "name", type(planner).__name__)
        self.config = config or MissionConfig()
        self.config.validate()
        self.belief: RobotBelief | None = None
        self.decisions: list[Decision] = []

    @classmethod
    def from_spec(cls, spec: str, seed: int = 0, config: MissionConfig | None = None) -> "OnlinePlanner":
        """Any planner offripp has: ``greedy``, ``random``, ``raor[:opts]``,
        ``catnipp:PATH``, ``bc:RUN``, ``offripp:RUN``, ``module:Class``, and ``onnx:PATH``
        (an exported network on onnxruntime, no torch). ``seed`` seeds sampling planners."""
        name, _, arg = spec.partition(":")
        if name == "onnx":  # onnxruntime itself is imported only when the model is opened
            return cls(OnnxPlanner(arg, seed=seed), spec, config)
        return cls(make_planner(spec, seed=seed, task="light"), spec, config)

    # ------------------------------------------------------------------ mission
    def start(self, arena: Sequence[float], start: Sequence[float], destination: Sequence[float], budget: float,
              num_nodes: int = 400, seed: int = 0, value_range: Sequence[float] = (0.0, 1.0)) -> Decision:
        """Begin a mission and return the first waypoint.

        Args:
            arena: (xmin, ymin, xmax, ymax) metres, square.
            start, destination: (x, y) metres inside the arena.
            budget: path length the robot may drive, metres.
            num_nodes: random roadmap points (the roadmap has num_nodes + 2 nodes).
            seed: draws the roadmap points (``Instance.sample``'s generator: with the
                evaluation protocol's seed, start (0, 0) and destination (L, L), the roadmap
                is that of ``offripp evaluate``'s instance).
            value_range: (lo, hi) of the raw readings, mapped to [0, 1].
        """
        config = self.config
        self.arena = Arena.from_bounds(arena, margin=config.arena_margin)
        start_m = self.arena.check(start, "start")
        destination_m = self.arena.check(destination, "destination")
        budget_m = finite_number(budget, "budget")
        if budget_m <= 0:
            raise DeployError(f"budget: must be positive, got {budget_m:g}")
        if not budget_m / self.arena.side <= MAX_BUDGET_UNITS:
            raise DeployError(f"budget: {budget_m:g} m is over {MAX_BUDGET_UNITS:g} times the arena's side "
                              f"({self.arena.side:g} m)")
        if float(np.hypot(*(self.arena.to_unit(destination_m) - self.arena.to_unit(start_m)))) < _SAME_POINT:
            raise DeployError(f"destination: equals the start {start_m.tolist()}; a mission needs somewhere to go")
        if isinstance(num_nodes, bool) or not isinstance(num_nodes, (int, np.integer)) or not 1 <= num_nodes <= 5000:
            raise DeployError(f"num_nodes: must be an integer in [1, 5000], got {num_nodes!r}")
        if num_nodes + 2 < config.k:
            raise DeployError(f"num_nodes: {num_nodes} + 2 nodes are fewer than k = {config.k} neighbour slots")
        low, high = (finite_number(v, "value_range") for v in _pair(value_range, "value_range"))
        if not high > low:
            raise DeployError(f"value_range: needs hi > lo, got ({low:g}, {high:g})")
        if not (math.isfinite(high - low) and high - low > 1e-12 * max(abs(low), abs(high))):
            raise DeployError(f"value_range: the width of ({low:g}, {high:g}) must be finite and resolvable "
                              f"(at least 1e-12 of the values)")
        self.value_range = (low, high)
        scale = self.arena.side
        instance = Instance.sample(int(seed), int(num_nodes), budget=budget_m / scale,
                                   start=self.arena.to_unit(start_m), destination=self.arena.to_unit(destination_m))
        try:
            self.belief = RobotBelief(
                instance.node_coords, instance.budget, k=config.k, sample_length=config.sample_length,
                length_scale=config.length_scale, alpha=config.alpha, threshold=config.threshold,
                beta=config.beta, include_pos_encoding=getattr(self.planner, "uses_pos_encoding", True))
        except InstanceError as err:
            raise DeployError(f"budget: {err} (planner units; 1 unit = {scale:g} m)") from None
        self.total_budget = budget_m
        self.travelled = 0.0  # metres charged so far
        self.position = start_m
        self.reported_path: list[tuple[float, float]] = [tuple(float(v) for v in start_m)]
        self._since_reading = 0.0  # planner units of path since the last reading the belief took
        self._since_decision = 0.0  # metres of reported path since the last decision
        self._along = 0.0  # planner units of reported path since the start
        self._pending: list[_Reading] = []
        self._clipped = 0
        self.readings_received = 0
        self.decisions = []
        self._done = False
        started = time.perf_counter()
        self.planner.reset(self.belief.observation(), self.belief)
        reset_ms = (time.perf_counter() - started) * 1e3
        decision = self._decide(start_m, travelled=0.0)
        decision.planner_ms += reset_ms
        decision.decision_ms += reset_ms
        return decision

    @property
    def remaining_budget(self) -> float:
        """Metres left after the travel reported so far."""
        return max(self.total_budget - self.travelled, 0.0)

    def check_reading(self, position: Sequence[float], value: float) -> tuple[np.ndarray, float, bool]:
        """Validate a reading without changing the mission: its position (metres, inside
        the arena), its normalised value and whether ``value_policy="clip"`` clipped it.
        DeployError naming the field (``position`` or ``value``) otherwise."""
        self._require_mission()
        point = self.arena.check(position, "position")
        value = finite_number(value, "value")
        low, high = self.value_range
        normalised = (value - low) / (high - low)
        tolerance = self.config.value_tolerance
        if -tolerance <= normalised <= 1.0 + tolerance:
            return point, normalised, False
        if self.config.value_policy == "clip":
            return point, min(max(normalised, -tolerance), 1.0 + tolerance), True
        width = high - low
        raise DeployError(f"value: {value:g} is outside value_range [{low:g}, {high:g}] by more than "
                          f"{tolerance:g} of its width (accepted: [{low - tolerance * width:g}, "
                          f"{high + tolerance * width:g}]); send readings in the mission's value_range")

    def observe(self, position: Sequence[float], value: float) -> None:
        """A reading ``value`` (raw units) taken at ``position`` (metres). Validated now,
        fed to the belief at the next decision."""
        point, normalised, clipped = self.check_reading(position, value)
        self._advance(point)
        self.readings_received += 1
        self._clipped += clipped
        unit_point = self.arena.to_unit(point)
        if self.config.reading_policy == "spacing":
            if self._since_reading < self.config.sample_length * (1.0 - _SPACING_SLACK):
                return
            self._since_reading = 0.0
        self._pending.append(_Reading(unit_point, normalised, self._along))

    def next_waypoint(self, position: Sequence[float], travelled: float | None = None) -> Decision:
        """The next waypoint from the robot's reported ``position`` (metres).

        ``travelled``: odometer metres since the previous decision; when given it is
        charged instead of the reported polyline's length."""
        self._require_mission()
        point = self.arena.check(position, "position")
        if travelled is not None:
            travelled = finite_number(travelled, "travelled")
            if travelled < 0:
                raise DeployError(f"travelled: must be >= 0, got {travelled:g}")
        self._advance(point)
        return self._decide(point, travelled)

    # ------------------------------------------------------------------ internals
    def _require_mission(self) -> None:
        if self.belief is None:
            raise RuntimeError("no mission: call start() first")

    def _advance(self, point: np.ndarray) -> None:
        """Extend the reported path to ``point``."""
        step = float(np.hypot(*(point - self.position)))
        self._since_decision += step
        self._since_reading += step / self.arena.side
        self._along += step / self.arena.side
        self.position = point
        self.reported_path.append((float(point[0]), float(point[1])))

    def _decide(self, point: np.ndarray, travelled: float | None) -> Decision:
        belief = self.belief
        config = self.config
        started = time.perf_counter()
        kept, capped = self._capped_readings()
        if kept:
            belief.add_readings(np.stack([r.point for r in kept]), [r.value for r in kept])
        self._pending = []
        clipped, self._clipped = self._clipped, 0
        belief_done = time.perf_counter()

        # travelled 0 counts as absent: readings spread over the arena with no distance
        # charged would make the belief's work free.
        self.travelled += travelled if travelled else self._since_decision
        self._since_decision = 0.0
        scale = self.arena.side
        unit_point = self.arena.to_unit(point)
        offsets = np.hypot(*(belief.graph.coords - unit_point).T)
        node = int(np.argmin(offsets))
        if self.decisions and offsets[self.decisions[-1].node] <= config.arrival_tolerance:
            node = self.decisions[-1].node  # arrived at the waypoint it was sent to
        offset = float(offsets[node]) if offsets[node] > config.snap_tolerance else 0.0
        remaining = self.remaining_budget / scale - offset
        belief.set_state(node, remaining, min(self._since_reading, config.sample_length))
        home = float(belief.graph.to_destination[node])
        reachable = home < UNREACHABLE and remaining - home >= -1e-12
        self._done = self._done or node == 0
        obs = None if self._done else belief.observation()
        if obs is not None:
            _check_finite(obs)
        observed = time.perf_counter()

        planned = False
        if self._done:
            target = 0
        elif obs["action_mask"].any() and len(self.decisions) < config.max_decisions:
            slot = int(self.planner.act(obs))
            if not (0 <= slot < config.k and obs["action_mask"][slot]):
                raise RuntimeError(f"planner {self.spec!r} chose slot {slot}, which is not allowed at node {node} "
                                   f"(allowed: {np.flatnonzero(obs['action_mask']).tolist()})")
            target = int(belief.graph.neighbors[node, slot])
            planned = True
        else:
            target = _next_on_shortest_path(belief, node)
        finished = time.perf_counter()

        decision = Decision(
            waypoint=tuple(float(v) for v in self.arena.to_metres(belief.graph.coords[target])),
            node=target, remaining_budget=self.remaining_budget, done=self._done,
            destination_reachable=bool(reachable or self._done), cov_trace=float(belief.cov_trace),
            belief_ms=(belief_done - started) * 1e3, observation_ms=(observed - belief_done) * 1e3,
            planner_ms=(finished - observed) * 1e3, decision_ms=(finished - started) * 1e3,
            step=len(self.decisions), snapped_node=node, snap_offset=offset * scale, planned=planned,
            readings_used=len(kept), readings_capped=capped, values_clipped=clipped)
        self.decisions.append(decision)
        return decision

    def _capped_readings(self) -> tuple[list[_Reading], int]:
        """The pending readings within ``max_readings_per_decision`` (thinned to ones evenly
        spaced by distance along the reported path) and ``max_readings``; and how many
        were dropped."""
        pending, config = self._pending, self.config
        limit = len(pending)
        if config.max_readings_per_decision:
            limit = min(limit, config.max_readings_per_decision)
        if config.max_readings:
            limit = min(limit, max(config.max_readings - int(self.belief.gp.count), 0))
        if limit >= len(pending):
            return pending, 0
        if limit == 0:
            return [], len(pending)
        along = np.array([r.along for r in pending])
        targets = np.linspace(along[0], along[-1], limit)
        # The reading at or after each target distance: distinct, in path order.
        chosen = np.unique(np.minimum(np.searchsorted(along, targets), len(pending) - 1))
        return [pending[i] for i in chosen], len(pending) - len(chosen)

    @property
    def route(self) -> list[int]:
        """Snapped roadmap nodes the robot has been at, start first."""
        self._require_mission()
        return list(self.belief.route)

    def node_positions(self) -> np.ndarray:
        """(n, 2) roadmap nodes in metres (destination 0, start 1)."""
        self._require_mission()
        return self.arena.to_metres(self.belief.graph.coords)


def _pair(value: Any, field_name: str) -> tuple[Any, Any]:
    try:
        items = list(value)
    except TypeError:
        raise DeployError(f"{field_name}: expected [lo, hi], got {value!r}") from None
    if len(items) != 2:
        raise DeployError(f"{field_name}: expected [lo, hi], got {len(items)} value(s)")
    return items[0], items[1]


def _check_finite(obs: dict[str, Any]) -> None:
    """DeployError if an observation holds NaN or an infinity (before any planner sees it)."""
    for key in ("node_features", "budget_feature", "pos_encoding"):
        if key in obs and not np.all(np.isfinite(obs[key])):
            raise DeployError(f"samples: the belief is not finite after these readings ({key}); "
                              f"check the readings against the mission's value_range")


def _next_on_shortest_path(belief: RobotBelief, node: int) -> int:
    """The node after ``node`` on the shortest roadmap path to the destination (itself at
    the destination or when the destination cannot be reached at all)."""
    if node == 0 or belief.graph.to_destination[node] >= UNREACHABLE:
        return node
    return belief.graph.shortest_path(node, 0)[1]


__all__ = ["Decision", "MAX_BUDGET_UNITS", "MissionConfig", "OnlinePlanner", "READING_POLICIES", "VALUE_POLICIES"]
