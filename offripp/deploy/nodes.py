"""What the robot nodes do, without any middleware: the planner node's missions
(:class:`PlannerCore`) and the simulated robot's legs (:class:`SimRobotCore`).

:mod:`offripp.deploy.ros` wraps them in rospy (topics, services, parameters, its clock);
a ROS 2 node would wrap the same classes in rclpy. Everything here takes plain values:
stamps in seconds, positions in metres, readings in raw units, and a ``clock`` and a
``log`` callable from the middleware.

The planner core (rules, as docs/deploy.md "Deploy with ROS" states them):

* a reading is placed at the latest odometry pose not newer than its stamp (once an
  odometry message newer than the reading has arrived, or when the leg's decision is made);
* odometry within ``reach_tolerance`` of the waypoint is an arrival: the adapter waits
  ``settle_time`` for the leg's last readings, then calls :meth:`PlannerCore.decide`;
* NaN or infinite values, positions outside the arena, messages older than ``max_age``,
  odometry older than the previous one and readings stamped before the last decision are
  dropped, logged and counted (``status()["dropped"]``);
* every decision is logged to the store of ``offripp serve`` (:class:`MissionStore`, its
  event format) before the adapter publishes it; a core built on the same ``state_dir``
  replays the open mission and continues it.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
import os
import secrets
import threading
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from offripp.config import ConfigBase, ConfigError
from offripp.deploy.arena import Arena, DeployError, finite_number
from offripp.deploy.online import READING_POLICIES, Decision, MissionConfig, OnlinePlanner
from offripp.deploy.picture import mission_png
from offripp.deploy.sim_robot import VALUE_RANGE, RobotConfig, SimulatedRobot
from offripp.deploy.store import MissionStore
from offripp.envs.light import GaussianMixtureField, Instance
from offripp.envs.light.graph import UNREACHABLE
from offripp.envs.light.measurements import place_measurements

READING_TYPES = ("illuminance", "float32")
SIM_MODES = ("unicycle", "exact")
# Why a message was dropped (counted in the status and logged).
DROP_REASONS = ("not_finite", "outside_arena", "stale", "out_of_order", "no_odometry")


def coerce_params(config_class: type[ConfigBase], values: dict[str, Any]) -> Any:
    """``config_class`` from a node's parameters, coerced and validated (unknown names are
    refused: a typo must not pass silently)."""
    values = dict(values)
    values.pop("kind", None)
    floats = {f.name for f in dataclasses.fields(config_class) if isinstance(f.default, float)}
    for key in floats & set(values):
        # YAML 1.1 (ROS parameters) reads `1e-6` (no dot) as a string; a number is meant.
        if isinstance(values[key], str):
            try:
                values[key] = float(values[key])
            except ValueError:
                raise ConfigError(f"~{key}: expected a number, got {values[key]!r}") from None
    return config_class.from_dict(values)


@dataclass
class PlannerNodeConfig(ConfigBase):
    """The planner node's parameters (``~name``; metres, seconds)."""

    arena: tuple[float, ...] = (0.0, 0.0, 1.5, 1.5)
    budget: float = 12.0
    start: tuple[float, ...] = ()  # empty: the robot's odometry when the mission starts
    destination: tuple[float, ...] = ()  # empty: the arena's (xmax, ymax) corner
    planner: str = ""  # empty: the CLI's default (the shipped OffRIPP model)
    num_nodes: int = 400
    seed: int = 0
    value_range: tuple[float, ...] = VALUE_RANGE
    alpha: float = 1e-4
    reading_policy: str = "spacing"
    reach_tolerance: float = 0.03
    settle_time: float = 0.05
    max_age: float = 2.0
    reading_type: str = "illuminance"
    frame_id: str = "map"
    autostart: bool = True
    state_dir: str = ""  # empty: $ROS_HOME/offripp (ROS_HOME defaults to ~/.ros)
    picture: str = ""  # a PNG of the mission written when it ends (empty: none)
    odometry_topic: str = "/state_estimation"
    reading_topic: str = "/illuminance"
    waypoint_topic: str = "/way_point"

    def validate(self) -> None:
        if self.reading_type not in READING_TYPES:
            raise ConfigError(f"reading_type must be one of {READING_TYPES}, got {self.reading_type!r}")
        if self.reading_policy not in READING_POLICIES:
            raise ConfigError(f"reading_policy must be one of {READING_POLICIES}, got {self.reading_policy!r}")
        if len(self.start) not in (0, 2) or len(self.destination) not in (0, 2):
            raise ConfigError("start and destination: [x, y] metres, or [] for the defaults")
        if not (self.reach_tolerance > 0 and self.settle_time >= 0 and self.max_age > 0 and self.alpha > 0):
            raise ConfigError("reach_tolerance, max_age and alpha must be > 0 and settle_time >= 0")
        Arena.from_bounds(self.arena)  # square, finite

    @property
    def state_folder(self) -> Path:
        if self.state_dir:
            return Path(self.state_dir).expanduser()
        return Path(os.environ.get("ROS_HOME", Path.home() / ".ros")).expanduser() / "offripp"


def node_token(state_dir: Path, node_name: str) -> str:
    """The bearer token that owns the node's missions in the store (kept in ``state_dir``,
    readable by its owner only): the store may be shared with ``offripp serve``, whose
    clients must not reach the node's missions by guessing a token."""
    path = Path(state_dir) / f"ros-node{node_name.replace('/', '.')}.token"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:  # another process of the same node wrote it first
            return path.read_text().strip()
        with os.fdopen(descriptor, "w") as handle:
            handle.write(secrets.token_urlsafe(24))
            handle.flush()
            os.fsync(handle.fileno())
    return path.read_text().strip()


def apply_event(online: OnlinePlanner, event: dict[str, Any]) -> Decision:
    """One logged decision (``{position, samples: [{position, value}], travelled}``, the
    event format of ``offripp serve``) on a mission: live and in replay alike."""
    for sample in event.get("samples", []):
        online.observe(sample["position"], sample["value"])
    return online.next_waypoint(event["position"], travelled=event.get("travelled"))


@dataclass
class Odometry:
    """One accepted odometry message."""

    stamp: float
    position: np.ndarray
    distance: float  # odometry path length since the mission (or the restart) began


@dataclass
class Mission:
    """The node's mission: its request (as logged), planner and last decision."""

    mission_id: str
    request: dict[str, Any]
    online: OnlinePlanner
    decision: Decision
    seq: int = 0
    decision_stamp: float = 0.0
    decision_distance: float = 0.0
    status: str = "open"  # the store's: open, done, deleted (stopped)
    resumed: bool = False


class PlannerCore:
    """The planner node without its middleware (module docstring).

    Args:
        config: the node's parameters (``planner`` filled in).
        node_name: the node's name; its missions in the store belong to it.
        clock: seconds now, on the clock the message stamps use.
        log: the logger of what happens (missions started, resumed, done).
        on_change: called (with the core's lock held) after a mission starts, resumes,
            decides or ends: the adapter publishes there.
        warn: the logger of dropped messages and refused starts (default ``log``).
    """

    def __init__(self, config: PlannerNodeConfig, node_name: str, clock: Callable[[], float],
                 log: Callable[[str], None], on_change: Callable[["PlannerCore"], None] = lambda core: None,
                 warn: Callable[[str], None] | None = None) -> None:
        config.validate()
        if not config.planner:
            raise ConfigError("planner: give the planner spec (the CLI fills in its default)")
        self.config, self.default_planner = config, config.planner
        self.node_name, self.clock, self.log, self.on_change = node_name, clock, log, on_change
        self.warn = warn or log
        self.arena = Arena.from_bounds(config.arena)
        self.store = MissionStore(config.state_folder)
        self.token = node_token(config.state_folder, node_name)
        self.lock = threading.RLock()
        self.mission: Mission | None = None
        self.odometry: list[Odometry] = []
        self.pending: list[tuple[float, float]] = []  # (stamp, value): readings not yet placed
        self.placed: list[tuple[float, np.ndarray, float]] = []  # (stamp, position, value)
        self.arrival: Odometry | None = None
        self.dropped: Counter[str] = Counter()
        self.picture_written = ""
        self._last_position: np.ndarray | None = None
        # Fail at start-up, not at the first odometry; and import torch (if the planner needs
        # it) now, so that starting a mission does not hold the odometry up for seconds.
        OnlinePlanner.from_spec(config.planner, config=MissionConfig(alpha=config.alpha))

    # -------------------------------------------------------------- missions
    @staticmethod
    def _online(request: dict[str, Any]) -> tuple[OnlinePlanner, Decision]:
        online = OnlinePlanner.from_spec(request["planner"], seed=request["seed"],
                                         config=MissionConfig.from_dict(request["mission_config"]))
        decision = online.start(arena=request["arena"], start=request["start"], destination=request["destination"],
                                budget=request["budget"], num_nodes=request["num_nodes"], seed=request["seed"],
                                value_range=request["value_range"])
        return online, decision

    def resume(self) -> Mission | None:
        """Continue this node's open mission from the store (replaying its log), if any."""
        with self.lock:
            open_ids = [i for i in self.store.owned(self.token)
                        if (self.store.mission(i) or {}).get("status") == "open"]
            if not open_ids:
                return None
            mission_id = open_ids[-1]
            request = self.store.mission(mission_id)["request"]
            online, decision = self._online(request)
            mission = Mission(mission_id, request, online, decision, resumed=True)
            for event in self.store.events(mission_id):
                mission.decision = apply_event(online, event)
                mission.seq += 1
            self.mission = mission
            # The robot drove on while the node was down: its next odometry is charged from
            # the last decision's position (a straight line); readings of that time are lost.
            self._last_position = np.asarray(online.reported_path[-1])
            self.log(f"offripp: resumed mission {mission_id} after {mission.seq} logged decisions; "
                     f"waypoint {mission.decision.waypoint}")
            self.on_change(self)
            return mission

    def start_mission(self, config: PlannerNodeConfig, position: Sequence[float] | None = None) -> Mission:
        """Start a mission from ``config`` (the parameters as they are now) at its ``start``
        or the robot's ``position``; ends this node's open mission first."""
        if not config.planner:  # an empty ~planner (as the launch files pass it): the default
            config = config.replace(planner=self.default_planner)
        with self.lock:
            arena = Arena.from_bounds(config.arena)
            if config.start:
                start = list(config.start)
            elif position is not None:
                start = [float(v) for v in position]
            else:
                raise DeployError("start: no ~start parameter and no odometry yet")
            destination = list(config.destination) if config.destination else [arena.xmax, arena.ymax]
            mission_config = MissionConfig(alpha=config.alpha, reading_policy=config.reading_policy,
                                           arrival_tolerance=config.reach_tolerance / arena.side)
            request = {"arena": list(config.arena), "start": start, "destination": destination,
                       "budget": config.budget, "num_nodes": config.num_nodes, "seed": config.seed,
                       "value_range": list(config.value_range), "planner": config.planner,
                       "mission_config": mission_config.to_dict()}
            online, decision = self._online(request)  # a bad request fails here, the open mission intact
            if self.mission is not None and self.mission.status == "open":
                self._end("deleted")
            self.config, self.arena = config, arena
            mission_id = secrets.token_hex(8)
            status = "done" if decision.done else "open"
            self.store.create(mission_id, self.token, request, status)
            self.mission = Mission(mission_id, request, online, decision, decision_stamp=self.clock(), status=status)
            self._last_position = np.asarray(online.reported_path[-1])
            self.odometry, self.pending, self.placed, self.arrival = [], [], [], None
            self.log(f"offripp: mission {mission_id} started ({config.planner}, budget {config.budget:g} m, "
                     f"{len(online.node_positions())} nodes); first waypoint {decision.waypoint}")
            self.on_change(self)
            return self.mission

    def stop_mission(self) -> str | None:
        """End the open mission; its id, or None when there was none."""
        with self.lock:
            if self.mission is None or self.mission.status != "open":
                return None
            self._end("deleted")
            self.on_change(self)
            return self.mission.mission_id

    def _end(self, status: str) -> None:
        mission = self.mission
        mission.status = status
        self.store.set_status(mission.mission_id, status)
        if self.config.picture:
            picture = Path(self.config.picture).expanduser()
            picture.parent.mkdir(parents=True, exist_ok=True)
            title = (f"{mission.request['planner']}: {len(mission.online.decisions)} decisions, "
                     f"Tr(P) {mission.decision.cov_trace:.2f}, {mission.decision.remaining_budget:.2f} m left")
            picture.write_bytes(mission_png(mission.online, mission.decision.waypoint, title))
            self.picture_written = str(picture)

    # -------------------------------------------------------------- input
    def drop(self, reason: str, message: str) -> None:
        with self.lock:
            self.dropped[reason] += 1
            count = self.dropped[reason]
        if count <= 10 or count % 100 == 0:  # every drop is counted; the log stays readable
            self.warn(f"offripp: dropped ({reason}, #{count}): {message}")

    def _stamp(self, stamp: float) -> float:
        return stamp if stamp > 0 else self.clock()  # an unset stamp: the time of arrival

    def _check_position(self, position: Sequence[float], what: str) -> np.ndarray | None:
        try:
            return self.arena.check(position, f"{what}.position")
        except DeployError as err:
            finite = all(math.isfinite(float(v)) for v in position)
            self.drop("outside_arena" if finite else "not_finite", str(err))
            return None

    def on_odometry(self, stamp: float, position: Sequence[float]) -> bool:
        """An odometry message; True when it is an arrival at the waypoint (the adapter
        then calls :meth:`decide`, after ``settle_time``)."""
        stamp = self._stamp(stamp)
        point = self._check_position(position, "odometry")
        if point is None:
            return False
        age = self.clock() - stamp
        if age > self.config.max_age:
            self.drop("stale", f"odometry stamped {age:.2f} s ago")
            return False
        with self.lock:
            if self.odometry and stamp < self.odometry[-1].stamp:
                self.drop("out_of_order", f"odometry at {stamp:.3f} after {self.odometry[-1].stamp:.3f}")
                return False
            if self.mission is None and self.config.autostart:
                try:
                    self.start_mission(self.config, point)
                except (DeployError, ConfigError, ValueError, OSError) as err:
                    self.warn(f"offripp: mission not started (autostart off until ~start_mission): {err}")
                    self.config = self.config.replace(autostart=False)
                    return False
            last = self.odometry[-1].distance if self.odometry else 0.0
            step = (float(np.hypot(*(point - self._last_position)))
                    if self.mission is not None and self._last_position is not None else 0.0)
            self._last_position = point
            self.odometry.append(Odometry(stamp, point, last + step))
            self._place_readings(final=False)
            mission = self.mission
            if (mission is not None and mission.status == "open" and self.arrival is None
                    and stamp >= mission.decision_stamp
                    and math.hypot(*(point - np.asarray(mission.decision.waypoint))) <= self.config.reach_tolerance):
                self.arrival = self.odometry[-1]
                return True
            return False

    def on_reading(self, stamp: float | None, value: float, variance: float = 0.0) -> None:
        """A reading (raw units); ``stamp`` None: now (an unstamped reading)."""
        stamp = self.clock() if stamp is None else self._stamp(stamp)
        if not math.isfinite(variance) or variance < 0:
            return self.drop("not_finite", f"reading variance {variance}")
        try:
            value = finite_number(value, "reading.value")
        except DeployError as err:
            return self.drop("not_finite", str(err))
        age = self.clock() - stamp
        if age > self.config.max_age:
            return self.drop("stale", f"reading stamped {age:.2f} s ago")
        with self.lock:
            mission = self.mission
            if mission is None or mission.status != "open":
                return None
            if stamp < mission.decision_stamp:
                return self.drop("stale", "reading stamped before the last decision")
            self.pending.append((stamp, value))
            self._place_readings(final=False)
        return None

    def _place_readings(self, final: bool, until: float = math.inf) -> None:
        """Place pending readings (stamp <= ``until``) at the latest odometry pose not newer
        than their stamp, once a newer odometry message has arrived (or ``final``)."""
        if not self.pending:
            return
        stamps = [o.stamp for o in self.odometry]
        keep = []
        for stamp, value in self.pending:
            if stamp > until or (not final and (not stamps or stamps[-1] < stamp)):
                keep.append((stamp, value))
                continue
            index = bisect.bisect_right(stamps, stamp) - 1
            if index < 0:
                self.drop("no_odometry", f"reading at {stamp:.3f} has no odometry before it")
                continue
            self.placed.append((stamp, self.odometry[index].position, value))
        self.pending = keep

    # -------------------------------------------------------------- decisions
    def decide(self) -> Decision | None:
        """The decision at the pending arrival (None without one): the leg's readings are
        fed, the decision is logged, then ``on_change`` publishes it."""
        with self.lock:
            arrival, self.arrival = self.arrival, None
            mission = self.mission
            if arrival is None or mission is None or mission.status != "open":
                return None
            self._place_readings(final=True, until=arrival.stamp)
            leg = sorted((r for r in self.placed if r[0] <= arrival.stamp), key=lambda r: r[0])
            self.placed = [r for r in self.placed if r[0] > arrival.stamp]
            event = {"position": [float(v) for v in arrival.position],
                     "samples": [{"position": [float(v) for v in p], "value": float(v)} for _, p, v in leg],
                     "travelled": arrival.distance - mission.decision_distance}
            decision = apply_event(mission.online, event)
            mission.seq += 1
            status = "done" if decision.done else "open"
            # Logged before it is published: a crash after this line replays to this decision.
            self.store.append(mission.mission_id, mission.seq, event, decision.to_dict(), status)
            mission.decision, mission.decision_stamp = decision, arrival.stamp
            mission.decision_distance = arrival.distance
            if decision.done:
                self._end("done")
                self.log(f"offripp: mission {mission.mission_id} done: {len(mission.online.decisions)} decisions, "
                         f"Tr(P) {decision.cov_trace:.3f}, {decision.remaining_budget:.3f} m left")
            self.on_change(self)
            return decision

    # -------------------------------------------------------------- output
    def status(self) -> dict[str, Any]:
        """The ``~status`` JSON object."""
        with self.lock:
            mission = self.mission
            base = {"dropped": {reason: self.dropped.get(reason, 0) for reason in DROP_REASONS},
                    "node": self.node_name, "state_dir": str(self.config.state_folder)}
            if mission is None:
                return {**base, "state": "idle", "mission_id": None, "done": False}
            decision, online = mission.decision, mission.online
            return {**base, "state": {"deleted": "stopped"}.get(mission.status, mission.status),
                    "mission_id": mission.mission_id, "done": decision.done, "planner": mission.request["planner"],
                    "remaining_budget": decision.remaining_budget, "cov_trace": decision.cov_trace,
                    "decisions": len(online.decisions), "logged_decisions": mission.seq,
                    "readings": online.readings_received, "waypoint": list(decision.waypoint),
                    "node_index": decision.node, "destination_reachable": decision.destination_reachable,
                    "route": online.route, "resumed": mission.resumed, "picture": self.picture_written}

    def planned(self) -> list[tuple[float, float]]:
        """From the robot to the waypoint, then the shortest roadmap path home (what is
        left if the planner explores no more)."""
        online, decision = self.mission.online, self.mission.decision
        nodes, graph = online.node_positions(), online.belief.graph
        path = [tuple(online.reported_path[-1]), decision.waypoint]
        if decision.node != 0 and graph.to_destination[decision.node] < UNREACHABLE:
            path += [tuple(nodes[n]) for n in graph.shortest_path(decision.node, 0)[1:]]
        return path

    def close(self) -> None:
        self.store.close()


# ----------------------------------------------------------------------------- sim robot
@dataclass
class SimRobotNodeConfig(ConfigBase):
    """The simulated robot node's parameters (``~name``; metres, seconds)."""

    side: float = 1.5  # the arena is (0, 0, side, side)
    seed: int = 0  # the field of Instance.sample(seed): with the planner's ~seed, offripp evaluate's instance
    mode: str = "unicycle"  # or "exact": straight legs, exact readings where the simulator measures
    noise: float = 0.0  # reading noise std, fraction of the value range (unicycle)
    drift: float = 0.0  # odometry drift, rad / sqrt(m) (unicycle)
    start: tuple[float, ...] = (0.0, 0.0)
    heading: float = math.pi / 4
    speed: float = 0.2
    turn_rate: float = 2.0
    reading_rate: float = 5.0
    real_time: float = 1.0  # simulated seconds per wall second; 0: as fast as possible
    idle_rate: float = 5.0  # odometry messages per second while waiting for a waypoint
    sample_length: float = 0.2  # exact mode: the simulator's measurement spacing, planner units
    frame_id: str = "map"
    odometry_topic: str = "/state_estimation"
    reading_topic: str = "/illuminance"
    waypoint_topic: str = "/way_point"

    def validate(self) -> None:
        if self.mode not in SIM_MODES:
            raise ConfigError(f"mode must be one of {SIM_MODES}, got {self.mode!r}")
        if not (self.side > 0 and self.real_time >= 0 and self.idle_rate > 0 and self.sample_length > 0):
            raise ConfigError("side, idle_rate and sample_length must be > 0, real_time >= 0")
        if len(self.start) != 2:
            raise ConfigError("start: [x, y] metres")


@dataclass
class Step:
    """One message time of a leg: ``wait`` simulated seconds after the previous step, the
    reported pose, and the reading taken there (raw units) or None."""

    wait: float
    position: tuple[float, float]
    heading: float
    reading: float | None = None


@dataclass
class SimRobotCore:
    """The simulated robot's legs (``offripp sim-robot``'s :class:`SimulatedRobot`, or a
    perfect robot in ``exact`` mode) as the messages to publish."""

    config: SimRobotNodeConfig
    residual: float = 0.0  # exact mode: path since the last measurement, planner units
    sim: SimulatedRobot = field(init=False)
    field_: GaussianMixtureField = field(init=False)

    def __post_init__(self) -> None:
        config = self.config
        config.validate()
        # The field depends on the seed alone (Instance.sample draws it from its own generator).
        instance = Instance.sample(config.seed, 1, budget=1.0, start=(0.0, 0.0), destination=(1.0, 1.0))
        self.field_ = GaussianMixtureField(instance.field_means, instance.field_sigmas)
        self.robot = RobotConfig(speed=config.speed, turn_rate=config.turn_rate, reading_rate=config.reading_rate)
        self.sim = SimulatedRobot(self.field_, config.side, self.robot, config.noise, config.drift,
                                  np.random.default_rng(config.seed))
        self.sim.reset(config.start, config.heading)

    def here(self) -> Step:
        """The robot's pose now (what it reports while it waits)."""
        return Step(0.0, tuple(self.sim.reported()), float(self.sim.estimate[2]))

    def drive(self, waypoint: Sequence[float]) -> list[Step]:
        """The messages of one leg to ``waypoint``."""
        return self._exact(waypoint) if self.config.mode == "exact" else self._unicycle(waypoint)

    def _unicycle(self, waypoint: Sequence[float]) -> list[Step]:
        sim, side = self.sim, self.config.side
        first = len(sim.estimated_path)
        samples, _ = sim.drive_to(waypoint)
        path = np.asarray(sim.estimated_path[first - 1:])
        headings = np.arctan2(np.diff(path[:, 1]), np.diff(path[:, 0]))
        pending = list(samples)
        steps = []
        for point, heading in zip(path[1:], headings):
            reported = np.clip(point, 0.0, side).tolist()
            # drive_to tags a reading with the reported position of the step it was taken at.
            reading = pending.pop(0)["value"] if pending and pending[0]["position"] == reported else None
            steps.append(Step(self.robot.dt, tuple(reported), float(heading), reading))
        if pending:
            raise RuntimeError(f"{len(pending)} reading(s) of the leg match no step")  # never silently lost
        return steps

    def _exact(self, waypoint: Sequence[float]) -> list[Step]:
        """A perfect robot: the leg straight, the exact field read where the simulator
        measures (every ``sample_length`` units of path, the residual carried over)."""
        side, sim, speed = self.config.side, self.sim, self.config.speed
        begin, end = sim.pose[:2] / side, np.asarray(waypoint, dtype=np.float64) / side
        points, self.residual = place_measurements(begin, end, self.residual, self.config.sample_length)
        heading = math.atan2(end[1] - begin[1], end[0] - begin[0])
        low, high = VALUE_RANGE
        steps, previous = [], begin
        for point, value in zip(points, self.field_(points)):
            steps.append(Step(float(np.hypot(*(point - previous))) * side / speed, tuple(point * side), heading,
                              low + (high - low) * float(value)))
            previous = point
        target = tuple(float(v) for v in waypoint)
        steps.append(Step(float(np.hypot(*(end - previous))) * side / speed, target, heading))
        sim.pose[:2] = sim.estimate[:2] = target
        sim.pose[2] = sim.estimate[2] = heading
        return steps


__all__ = ["DROP_REASONS", "Mission", "Odometry", "PlannerCore", "PlannerNodeConfig", "READING_TYPES", "SIM_MODES",
           "SimRobotCore", "SimRobotNodeConfig", "Step", "apply_event", "coerce_params", "node_token"]
