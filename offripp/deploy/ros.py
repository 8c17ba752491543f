"""ROS 1 nodes: ``offripp ros-node`` (the online planner) and ``offripp ros-sim-robot``
(the ``sim-robot`` unicycle), thin adapters over :class:`~offripp.deploy.OnlinePlanner`
and :class:`~offripp.deploy.sim_robot.SimulatedRobot` (docs/deploy.md, "Deploy with ROS").

rospy is imported here and nowhere else in offripp; ``import offripp.deploy`` never needs
it. Debian ships rospy for its own ``python3`` in ``/usr/lib/python3/dist-packages``; a
virtual environment on another CPython build of the same minor version (pyenv's 3.11.7
against Debian 12's 3.11.2) can use it: when ``import rospy`` fails, the ROS folders
(``$OFFRIPP_ROS_PYTHONPATH``, else ``/opt/ros/*/lib/python3/dist-packages`` and
``/usr/lib/python3/dist-packages``) are *appended* to ``sys.path``, so every package the
environment has (numpy, PyYAML, ...) is still its own and only the ROS packages come from
Debian. The one compiled module rospy's stack loads (``netifaces``) must fit this
interpreter: a folder whose extensions are tagged for another CPython is refused with the
fix (a venv on that Python) rather than crashing inside rospy.

The planner node (all names relative to the node, ``~`` = private):

* subscribes ``~odometry_topic`` (``nav_msgs/Odometry``, default ``/state_estimation``) and
  ``~reading_topic`` (``sensor_msgs/Illuminance``, default ``/illuminance``; or
  ``std_msgs/Float32`` with ``~reading_type: float32``, placed at the latest odometry). A
  stamped reading is placed at the latest odometry pose not newer than its stamp;
* publishes ``~waypoint_topic`` (``geometry_msgs/PointStamped``, default ``/way_point``,
  latched), ``~route`` and ``~planned`` (``nav_msgs/Path``), ``~belief_mean`` and
  ``~belief_std`` (``nav_msgs/OccupancyGrid``, 0-100), ``~decision_ms`` and
  ``~remaining_budget`` (``std_msgs/Float32``) and ``~status`` (latched ``std_msgs/String``,
  JSON);
* serves ``~start_mission``, ``~stop_mission`` and ``~get_status`` (``std_srvs/Trigger``;
  a mission is described by the parameters, read when it starts);
* decides when the robot's odometry comes within ``~reach_tolerance`` of the waypoint
  (after ``~settle_time`` for readings still on their way), never on a timer;
* drops and logs (never crashes on) NaN or infinite values, positions outside the arena,
  messages older than ``~max_age`` seconds, odometry older than the last one and readings
  from before the last decision (``"dropped"`` in the status counts them);
* logs every decision to ``~state_dir/missions.sqlite`` (the store of ``offripp serve``,
  same event format) before publishing it: a node restarted after ``kill -9`` replays the
  open mission (the network's LSTM state included) and continues from the robot's odometry.
"""

from __future__ import annotations

import bisect
import dataclasses
import importlib.machinery
import importlib.util
import json
import math
import os
import queue
import secrets
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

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
from offripp.envs.light.render import grid_image

ROS_PATH_ENV = "OFFRIPP_ROS_PYTHONPATH"
_ROS_FOLDERS = ("/opt/ros/noetic/lib/python3/dist-packages", "/usr/lib/python3/dist-packages")


def ros_python_folders() -> list[str]:
    """Where rospy is looked for when this interpreter cannot import it."""
    override = os.environ.get(ROS_PATH_ENV)
    return [p for p in override.split(os.pathsep) if p] if override else list(_ROS_FOLDERS)


def _bridge_ros_python() -> None:
    """Make Debian's (or /opt/ros's) rospy importable from this interpreter (module docstring)."""
    if importlib.util.find_spec("rospy") is not None:
        return
    suffix = importlib.machinery.EXTENSION_SUFFIXES[0]  # e.g. .cpython-311-x86_64-linux-gnu.so
    for folder in ros_python_folders():
        path = Path(folder)
        if not (path / "rospy" / "__init__.py").is_file():
            continue
        tagged = [p.name for p in path.glob("netifaces*.so")]
        if tagged and not any(name.endswith(suffix) for name in tagged):
            raise ImportError(
                f"rospy in {folder} needs {tagged[0]}, built for another Python than this one "
                f"({sys.version.split()[0]}, {suffix}); run the node with a virtual environment on that "
                f"Python (e.g. /usr/bin/python3 -m venv --system-site-packages .venv-ros)")
        sys.path.append(str(path))  # appended: the environment's own packages keep precedence
        return
    raise ImportError(f"rospy not found (looked in {', '.join(ros_python_folders())}); install ROS 1 with "
                      f"`bash scripts/install_ros.sh` or set {ROS_PATH_ENV}")


_bridge_ros_python()
import rospy  # noqa: E402
from geometry_msgs.msg import PointStamped, PoseStamped  # noqa: E402
from nav_msgs.msg import OccupancyGrid, Odometry, Path as PathMsg  # noqa: E402
from sensor_msgs.msg import Illuminance  # noqa: E402
from std_msgs.msg import Float32, String  # noqa: E402
from std_srvs.srv import Trigger, TriggerResponse  # noqa: E402

READING_TYPES = ("illuminance", "float32")
SIM_MODES = ("unicycle", "exact")
# Drop reasons counted in the status (and logged).
DROP_REASONS = ("not_finite", "outside_arena", "stale", "out_of_order", "no_odometry")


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


def read_params(config_class: type[ConfigBase], defaults: dict[str, Any] | None = None) -> Any:
    """``config_class`` from the node's private parameters (``~name``), coerced and
    validated; unknown private parameters are refused (a typo must not pass silently)."""
    values = dict(defaults or {})
    for key in rospy.get_param_names():
        prefix = rospy.get_name().rstrip("/") + "/"
        if key.startswith(prefix):
            values[key[len(prefix):]] = rospy.get_param(key)
    values.pop("kind", None)
    floats = {f.name for f in dataclasses.fields(config_class) if isinstance(f.default, float)}
    for key in floats & set(values):
        # YAML 1.1 reads `1e-6` (no dot) as a string; a number is clearly meant.
        if isinstance(values[key], str):
            try:
                values[key] = float(values[key])
            except ValueError:
                raise ConfigError(f"~{key}: expected a number, got {values[key]!r}") from None
    return config_class.from_dict(values)


# ----------------------------------------------------------------------------- messages
def _stamp(header: Any) -> float:
    """Seconds of a header stamp; an unset (zero) stamp is the time of receipt."""
    stamp = header.stamp.to_sec()
    return stamp if stamp > 0 else rospy.get_time()


def path_message(points: Sequence[Sequence[float]], frame_id: str) -> PathMsg:
    message = PathMsg()
    message.header.frame_id = frame_id
    message.header.stamp = rospy.Time.now()
    for x, y in points:
        pose = PoseStamped()
        pose.header.frame_id = frame_id
        pose.pose.position.x, pose.pose.position.y = float(x), float(y)
        pose.pose.orientation.w = 1.0
        message.poses.append(pose)
    return message


def grid_message(values: np.ndarray, arena: Arena, frame_id: str) -> OccupancyGrid:
    """A 30 x 30 belief grid (x-major, normalised, clipped to [0, 1]) as an OccupancyGrid
    of 0-100 over the arena (row = y, as OccupancyGrid's data are)."""
    image = grid_image(values)  # [y, x]
    message = OccupancyGrid()
    message.header.frame_id = frame_id
    message.header.stamp = rospy.Time.now()
    message.info.height, message.info.width = image.shape
    message.info.resolution = arena.side / image.shape[1]
    message.info.origin.position.x, message.info.origin.position.y = arena.xmin, arena.ymin
    message.info.origin.orientation.w = 1.0
    message.data = np.rint(np.clip(image, 0.0, 1.0) * 100).astype(np.int8).ravel().tolist()
    return message


# ----------------------------------------------------------------------------- planner node
@dataclass
class _Odometry:
    stamp: float
    position: np.ndarray
    distance: float  # odometry path length since the node's first message of the mission


@dataclass
class _Mission:
    mission_id: str
    request: dict[str, Any]
    online: OnlinePlanner
    decision: Decision
    seq: int = 0
    decision_stamp: float = 0.0
    decision_distance: float = 0.0
    status: str = "open"
    resumed: bool = False
    waypoints: list[tuple[float, float]] = field(default_factory=list)


def apply_event(online: OnlinePlanner, event: dict[str, Any]) -> Decision:
    """One logged decision (``{position, samples: [{position, value}], travelled}``, the
    event format of ``offripp serve``) on a mission: live and in replay alike."""
    for sample in event.get("samples", []):
        online.observe(sample["position"], sample["value"])
    return online.next_waypoint(event["position"], travelled=event.get("travelled"))


class PlannerNode:
    """The online planner as a ROS node (module docstring). Build after ``rospy.init_node``."""

    def __init__(self, config: PlannerNodeConfig) -> None:
        config.validate()
        if not config.planner:
            raise ConfigError("PlannerNode: give the planner spec (the CLI fills in its default)")
        self.config = config
        self.default_planner = config.planner
        self.arena = Arena.from_bounds(config.arena)
        self.store = MissionStore(config.state_folder)
        self.token = f"ros:{rospy.get_name()}"  # missions of this node in the shared store
        self.lock = threading.RLock()
        self.mission: _Mission | None = None
        self.odometry: list[_Odometry] = []
        self.pending: list[tuple[float, float]] = []  # (stamp, value) readings not yet placed
        self.placed: list[tuple[float, np.ndarray, float]] = []  # (stamp, position, value)
        self.arrival: _Odometry | None = None
        self.dropped: Counter[str] = Counter()
        self._wake = queue.Queue()
        self._stopped = threading.Event()
        self._picture_written = ""
        self._last_position: np.ndarray | None = None
        # Fail at start-up, not at the first odometry; and load torch (if the planner needs
        # it) now, so that starting a mission does not hold up the odometry for seconds.
        OnlinePlanner.from_spec(config.planner, config=MissionConfig(alpha=config.alpha))

        latched = {"queue_size": 1, "latch": True}
        self.pub_waypoint = rospy.Publisher(config.waypoint_topic, PointStamped, **latched)
        self.pub_status = rospy.Publisher("~status", String, **latched)
        self.pub_route = rospy.Publisher("~route", PathMsg, **latched)
        self.pub_planned = rospy.Publisher("~planned", PathMsg, **latched)
        self.pub_mean = rospy.Publisher("~belief_mean", OccupancyGrid, **latched)
        self.pub_std = rospy.Publisher("~belief_std", OccupancyGrid, **latched)
        self.pub_runtime = rospy.Publisher("~decision_ms", Float32, queue_size=10)
        self.pub_budget = rospy.Publisher("~remaining_budget", Float32, queue_size=10, latch=True)
        self._resume()
        self.worker = threading.Thread(target=self._work, name="offripp-planner", daemon=True)
        self.worker.start()
        rospy.Service("~start_mission", Trigger, self._srv_start)
        rospy.Service("~stop_mission", Trigger, self._srv_stop)
        rospy.Service("~get_status", Trigger, lambda _: TriggerResponse(True, json.dumps(self.status())))
        reading_class = Illuminance if config.reading_type == "illuminance" else Float32
        rospy.Subscriber(config.odometry_topic, Odometry, self._on_odometry, queue_size=None)
        rospy.Subscriber(config.reading_topic, reading_class, self._on_reading, queue_size=None)
        self._publish_status()

    # -------------------------------------------------------------- missions
    def _online(self, request: dict[str, Any]) -> OnlinePlanner:
        mission_config = MissionConfig.from_dict(request["mission_config"])
        online = OnlinePlanner.from_spec(request["planner"], seed=request["seed"], config=mission_config)
        return online

    def _begin(self, online: OnlinePlanner, request: dict[str, Any]) -> Decision:
        return online.start(arena=request["arena"], start=request["start"], destination=request["destination"],
                            budget=request["budget"], num_nodes=request["num_nodes"], seed=request["seed"],
                            value_range=request["value_range"])

    def _resume(self) -> None:
        """Continue this node's open mission from the store, if there is one."""
        open_ids = [i for i in self.store.owned(self.token) if (self.store.mission(i) or {}).get("status") == "open"]
        if not open_ids:
            return
        mission_id = open_ids[-1]
        request = self.store.mission(mission_id)["request"]
        online = self._online(request)
        decision = self._begin(online, request)
        mission = _Mission(mission_id, request, online, decision, waypoints=[decision.waypoint], resumed=True)
        for event in self.store.events(mission_id):
            mission.decision = apply_event(online, event)
            mission.waypoints.append(mission.decision.waypoint)
            mission.seq += 1
        self.mission = mission
        # The robot drove on while the node was down: its next odometry is charged from the
        # position of the last decision (straight line), readings of that time are lost.
        self._last_position = np.asarray(online.reported_path[-1])
        rospy.loginfo(f"offripp: resumed mission {mission_id} after {mission.seq} logged decisions; "
                      f"waypoint {mission.decision.waypoint}")
        self._publish_decision()

    def start_mission(self, position: np.ndarray | None = None) -> _Mission:
        """Start a mission from the current parameters (re-read now) at ``~start`` or the
        robot's ``position``; ends this node's open mission first."""
        config = read_params(PlannerNodeConfig)
        if not config.planner:  # an empty ~planner (as the launch files pass it): the default
            config = config.replace(planner=self.default_planner)
        with self.lock:
            if self.mission is not None and self.mission.status == "open":
                self._end("deleted")
            arena = Arena.from_bounds(config.arena)
            start = list(config.start) if config.start else (None if position is None else position.tolist())
            if start is None:
                raise DeployError("start: no ~start parameter and no odometry yet")
            destination = list(config.destination) if config.destination else [arena.xmax, arena.ymax]
            mission_config = MissionConfig(alpha=config.alpha, reading_policy=config.reading_policy,
                                           arrival_tolerance=config.reach_tolerance / arena.side)
            request = {"arena": list(config.arena), "start": start, "destination": destination,
                       "budget": config.budget, "num_nodes": config.num_nodes, "seed": config.seed,
                       "value_range": list(config.value_range), "planner": config.planner,
                       "mission_config": mission_config.to_dict()}
            online = self._online(request)
            decision = self._begin(online, request)
            self.config, self.arena = config, arena
            mission_id = secrets.token_hex(8)
            self.store.create(mission_id, self.token, request, "done" if decision.done else "open")
            self.mission = _Mission(mission_id, request, online, decision, decision_stamp=rospy.get_time(),
                                    status="done" if decision.done else "open", waypoints=[decision.waypoint])
            self._last_position = np.asarray(online.reported_path[-1])
            self.odometry, self.pending, self.placed, self.arrival = [], [], [], None
            rospy.loginfo(f"offripp: mission {mission_id} started ({config.planner}, budget {config.budget:g} m, "
                          f"{len(online.node_positions())} nodes); first waypoint {decision.waypoint}")
            self._publish_decision()
            return self.mission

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
            self._picture_written = str(picture)

    def _srv_start(self, _request: Any) -> TriggerResponse:
        try:
            latest = self.odometry[-1].position if self.odometry else None
            mission = self.start_mission(latest)
        except (DeployError, ConfigError, ValueError, OSError) as err:
            return TriggerResponse(False, str(err))
        return TriggerResponse(True, json.dumps({"mission_id": mission.mission_id}))

    def _srv_stop(self, _request: Any) -> TriggerResponse:
        with self.lock:
            if self.mission is None or self.mission.status != "open":
                return TriggerResponse(False, "no open mission")
            mission_id = self.mission.mission_id
            self._end("deleted")
            self._publish_status()
        return TriggerResponse(True, json.dumps({"mission_id": mission_id, "status": "stopped"}))

    # -------------------------------------------------------------- input
    def _drop(self, reason: str, message: str) -> None:
        with self.lock:
            self.dropped[reason] += 1
            count = self.dropped[reason]
        if count <= 10 or count % 100 == 0:  # every drop is counted; the log is kept readable
            rospy.logwarn(f"offripp: dropped ({reason}, #{count}): {message}")

    def _check_position(self, position: Sequence[float], what: str) -> np.ndarray | None:
        try:
            return self.arena.check(position, f"{what}.position")
        except DeployError as err:
            finite = all(math.isfinite(float(v)) for v in position)
            self._drop("outside_arena" if finite else "not_finite", str(err))
            return None

    def _on_odometry(self, message: Odometry) -> None:
        stamp = _stamp(message.header)
        point = message.pose.pose.position
        position = self._check_position((point.x, point.y), "odometry")
        if position is None:
            return
        if rospy.get_time() - stamp > self.config.max_age:
            return self._drop("stale", f"odometry stamped {rospy.get_time() - stamp:.2f} s ago")
        with self.lock:
            if self.odometry and stamp < self.odometry[-1].stamp:
                return self._drop("out_of_order", f"odometry at {stamp:.3f} after {self.odometry[-1].stamp:.3f}")
            if self.mission is None and self.config.autostart:
                try:
                    self.start_mission(position)
                except (DeployError, ConfigError, ValueError, OSError) as err:
                    rospy.logerr(f"offripp: mission not started: {err}")
                    self.config = self.config.replace(autostart=False)
                    return
            last = self.odometry[-1].distance if self.odometry else 0.0
            step = (float(np.hypot(*(position - self._last_position)))
                    if self.mission is not None and self._last_position is not None else 0.0)
            self._last_position = position
            self.odometry.append(_Odometry(stamp, position, last + step))
            self._place_readings(final=False)
            mission = self.mission
            if (mission is not None and mission.status == "open" and self.arrival is None
                    and stamp >= mission.decision_stamp
                    and math.hypot(*(position - np.asarray(mission.decision.waypoint))) <= self.config.reach_tolerance):
                self.arrival = self.odometry[-1]
                self._wake.put(True)

    def _on_reading(self, message: Any) -> None:
        if isinstance(message, Illuminance):
            stamp, value = _stamp(message.header), message.illuminance
            variance = message.variance
            if not math.isfinite(variance) or variance < 0:
                return self._drop("not_finite", f"reading variance {variance}")
        else:
            stamp, value = rospy.get_time(), message.data
        try:
            value = finite_number(value, "reading.value")
        except DeployError as err:
            return self._drop("not_finite", str(err))
        if rospy.get_time() - stamp > self.config.max_age:
            return self._drop("stale", f"reading stamped {rospy.get_time() - stamp:.2f} s ago")
        with self.lock:
            mission = self.mission
            if mission is None or mission.status != "open":
                return
            if stamp < mission.decision_stamp:
                return self._drop("stale", "reading stamped before the last decision")
            self.pending.append((stamp, value))
            self._place_readings(final=False)

    def _place_readings(self, final: bool, until: float = math.inf) -> None:
        """Give pending readings (stamp <= ``until``) the latest odometry pose not newer than
        their stamp, once an odometry message newer than the reading has arrived (or
        ``final``: the decision is made now)."""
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
                self._drop("no_odometry", f"reading at {stamp:.3f} has no odometry before it")
                continue
            self.placed.append((stamp, self.odometry[index].position, value))
        self.pending = keep

    # -------------------------------------------------------------- decisions
    def _work(self) -> None:
        while not self._stopped.is_set():
            try:
                self._wake.get(timeout=0.5)
            except queue.Empty:
                continue
            time.sleep(self.config.settle_time)  # readings of the leg still on their way
            with self.lock:
                if self.arrival is not None and self.mission is not None and self.mission.status == "open":
                    try:
                        self._decide(self.arrival)
                    except Exception as err:  # a planner failure must not kill the node
                        rospy.logerr(f"offripp: decision failed: {type(err).__name__}: {err}")
                self.arrival = None

    def _decide(self, arrival: _Odometry) -> None:
        mission = self.mission
        online = mission.online
        self._place_readings(final=True, until=arrival.stamp)
        leg = sorted((r for r in self.placed if r[0] <= arrival.stamp), key=lambda r: r[0])
        self.placed = [r for r in self.placed if r[0] > arrival.stamp]
        samples = []
        for _, position, value in leg:
            samples.append({"position": [float(v) for v in position], "value": float(value)})
        event = {"position": [float(v) for v in arrival.position], "samples": samples,
                 "travelled": arrival.distance - mission.decision_distance}
        decision = apply_event(online, event)
        mission.seq += 1
        status = "done" if decision.done else "open"
        # Logged before it is published: a crash after this line replays to this decision.
        self.store.append(mission.mission_id, mission.seq, event, decision.to_dict(), status)
        mission.decision, mission.decision_stamp, mission.decision_distance = decision, arrival.stamp, arrival.distance
        mission.waypoints.append(decision.waypoint)
        if decision.done:
            self._end("done")
            rospy.loginfo(f"offripp: mission {mission.mission_id} done: {len(online.decisions)} decisions, "
                          f"Tr(P) {decision.cov_trace:.3f}, {decision.remaining_budget:.3f} m left")
        self._publish_decision()

    # -------------------------------------------------------------- output
    def status(self) -> dict[str, Any]:
        with self.lock:
            mission = self.mission
            base = {"dropped": {reason: self.dropped.get(reason, 0) for reason in DROP_REASONS},
                    "node": rospy.get_name(), "state_dir": str(self.config.state_folder)}
            if mission is None:
                return {**base, "state": "idle", "mission_id": None, "done": False}
            decision, online = mission.decision, mission.online
            return {**base, "state": {"deleted": "stopped"}.get(mission.status, mission.status),
                    "mission_id": mission.mission_id, "done": decision.done, "planner": mission.request["planner"],
                    "remaining_budget": decision.remaining_budget, "cov_trace": decision.cov_trace,
                    "decisions": len(online.decisions), "logged_decisions": mission.seq,
                    "readings": online.readings_received, "waypoint": list(decision.waypoint),
                    "node_index": decision.node, "destination_reachable": decision.destination_reachable,
                    "route": online.route, "resumed": mission.resumed, "picture": self._picture_written}

    def _publish_status(self) -> None:
        self.pub_status.publish(String(json.dumps(self.status())))

    def _publish_decision(self) -> None:
        mission, frame = self.mission, self.config.frame_id
        decision, online = mission.decision, mission.online
        waypoint = PointStamped()
        waypoint.header.frame_id, waypoint.header.stamp = frame, rospy.Time.now()
        waypoint.point.x, waypoint.point.y = decision.waypoint
        self.pub_waypoint.publish(waypoint)
        self.pub_route.publish(path_message(online.reported_path, frame))
        self.pub_planned.publish(path_message(self._planned(online, decision), frame))
        self.pub_mean.publish(grid_message(online.belief.grid_mean, online.arena, frame))
        self.pub_std.publish(grid_message(np.sqrt(np.maximum(online.belief.grid_var, 0.0)), online.arena, frame))
        self.pub_runtime.publish(Float32(decision.decision_ms))
        self.pub_budget.publish(Float32(decision.remaining_budget))
        self._publish_status()

    @staticmethod
    def _planned(online: OnlinePlanner, decision: Decision) -> list[tuple[float, float]]:
        """From the robot to the waypoint, then the shortest roadmap path home (what is
        left if the planner explores no more)."""
        nodes = online.node_positions()
        graph = online.belief.graph
        path = [tuple(online.reported_path[-1]), decision.waypoint]
        if decision.node != 0 and graph.to_destination[decision.node] < UNREACHABLE:
            path += [tuple(nodes[n]) for n in graph.shortest_path(decision.node, 0)[1:]]
        return path

    def close(self) -> None:
        self._stopped.set()
        self.store.close()


# ----------------------------------------------------------------------------- sim robot node
@dataclass
class SimRobotNodeConfig(ConfigBase):
    """The simulated robot node's parameters (``~name``; metres, seconds)."""

    side: float = 1.5  # the arena is (0, 0, side, side)
    seed: int = 0  # the field of Instance.sample(seed): the planner's ~seed gives offripp evaluate's instance
    mode: str = "unicycle"  # or "exact": straight legs, exact readings where the simulator measures
    noise: float = 0.0  # reading noise std, fraction of the value range (unicycle)
    drift: float = 0.0  # odometry drift, rad / sqrt(m) (unicycle)
    start: tuple[float, ...] = (0.0, 0.0)
    heading: float = math.pi / 4
    speed: float = 0.2
    turn_rate: float = 2.0
    reading_rate: float = 5.0
    real_time: float = 1.0  # simulated seconds per wall second; 0: as fast as possible
    idle_rate: float = 5.0  # odometry per second while waiting for a waypoint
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


class SimRobotNode:
    """The ``sim-robot`` unicycle (:class:`SimulatedRobot`) as a ROS node: follows
    ``/way_point``, publishes its odometry and its readings (raw units, VALUE_RANGE)."""

    def __init__(self, config: SimRobotNodeConfig) -> None:
        config.validate()
        self.config = config
        # The field depends on the seed alone (Instance.sample draws it from its own generator).
        instance = Instance.sample(config.seed, 1, budget=1.0, start=(0.0, 0.0), destination=(1.0, 1.0))
        self.field = GaussianMixtureField(instance.field_means, instance.field_sigmas)
        self.robot = RobotConfig(speed=config.speed, turn_rate=config.turn_rate, reading_rate=config.reading_rate)
        self.sim = SimulatedRobot(self.field, config.side, self.robot, config.noise, config.drift,
                                  np.random.default_rng(config.seed))
        self.sim.reset(config.start, config.heading)
        self.residual = 0.0  # exact mode: path since the last measurement, planner units
        self.target: tuple[float, float] | None = None
        self.last_stamp = 0.0
        self.waypoints: queue.Queue = queue.Queue()
        self.pub_odometry = rospy.Publisher(config.odometry_topic, Odometry, queue_size=10000)
        self.pub_reading = rospy.Publisher(config.reading_topic, Illuminance, queue_size=10000)
        rospy.Subscriber(config.waypoint_topic, PointStamped, self._on_waypoint, queue_size=None)

    def _on_waypoint(self, message: PointStamped) -> None:
        self.waypoints.put((message.point.x, message.point.y))

    def _time(self, wait: float) -> rospy.Time:
        """A strictly increasing stamp ``wait`` simulated seconds on (slept at ``real_time``)."""
        if self.config.real_time > 0 and wait > 0:
            time.sleep(wait / self.config.real_time)
        now = max(rospy.get_time(), self.last_stamp + 1e-6)
        self.last_stamp = now
        return rospy.Time.from_sec(now)

    def publish_odometry(self, position: Sequence[float], heading: float, stamp: rospy.Time) -> None:
        message = Odometry()
        message.header.frame_id, message.header.stamp = self.config.frame_id, stamp
        message.child_frame_id = "base_link"
        message.pose.pose.position.x, message.pose.pose.position.y = float(position[0]), float(position[1])
        message.pose.pose.orientation.z, message.pose.pose.orientation.w = math.sin(heading / 2), math.cos(heading / 2)
        self.pub_odometry.publish(message)

    def publish_reading(self, value: float, stamp: rospy.Time) -> None:
        message = Illuminance()
        message.header.frame_id, message.header.stamp = "light_sensor", stamp
        message.illuminance = float(value)
        self.pub_reading.publish(message)

    def drive(self, waypoint: tuple[float, float]) -> None:
        """One leg to ``waypoint``: odometry every step, readings as taken."""
        if self.config.mode == "exact":
            return self._drive_exact(waypoint)
        sim, dt = self.sim, self.robot.dt
        first = len(sim.estimated_path)
        samples, _ = sim.drive_to(waypoint)
        headings = np.arctan2(*np.diff(np.asarray(sim.estimated_path[first - 1:]), axis=0).T[::-1]) \
            if len(sim.estimated_path) > first else []
        pending = list(samples)
        for index, heading in zip(range(first, len(sim.estimated_path)), headings):
            stamp = self._time(dt)
            reported = np.clip(sim.estimated_path[index], 0.0, self.config.side).tolist()
            self.publish_odometry(reported, float(heading), stamp)
            # drive_to tags a reading with the reported position of the step it was taken at.
            if pending and pending[0]["position"] == reported:
                self.publish_reading(pending.pop(0)["value"], stamp)
        for sample in pending:  # none in practice; never silently lost
            self.publish_reading(sample["value"], self._time(0.0))

    def _drive_exact(self, waypoint: tuple[float, float]) -> None:
        """A perfect robot: drives the leg straight, reads the exact field where the
        simulator measures (every ``sample_length`` units of path, residual carried)."""
        side, sim = self.config.side, self.sim
        begin, end = sim.pose[:2] / side, np.asarray(waypoint, dtype=np.float64) / side
        points, self.residual = place_measurements(begin, end, self.residual, self.config.sample_length)
        heading = math.atan2(end[1] - begin[1], end[0] - begin[0])
        low, high = VALUE_RANGE
        previous = begin
        for point, value in zip(points, self.field(points)):
            stamp = self._time(float(np.hypot(*(point - previous))) * side / self.config.speed)
            self.publish_odometry(point * side, heading, stamp)
            self.publish_reading(low + (high - low) * float(value), stamp)
            previous = point
        stamp = self._time(float(np.hypot(*(end - previous))) * side / self.config.speed)
        sim.pose[:2] = sim.estimate[:2] = np.asarray(waypoint, dtype=np.float64)
        sim.pose[2] = sim.estimate[2] = heading
        self.publish_odometry(waypoint, heading, stamp)

    def spin(self) -> None:
        period = 1.0 / self.config.idle_rate
        while not rospy.is_shutdown():
            try:
                waypoint = self.waypoints.get(timeout=period)
            except queue.Empty:  # idle: the robot still reports where it is
                self.publish_odometry(self.sim.reported(), float(self.sim.estimate[2]), self._time(0.0))
                continue
            while not self.waypoints.empty():  # only the newest waypoint counts
                waypoint = self.waypoints.get()
            if waypoint != self.target or math.hypot(*(np.asarray(waypoint) - self.sim.estimate[:2])) > 1e-9:
                self.target = waypoint
                self.drive(waypoint)
            self.publish_odometry(self.sim.reported(), float(self.sim.estimate[2]), self._time(0.0))


# ----------------------------------------------------------------------------- entry points
def _init(name: str, argv: Sequence[str]) -> None:
    # rospy reads `_param:=value` (private parameters) and `from:=to` (remaps) from argv.
    rospy.init_node(name, argv=[sys.argv[0], *argv], disable_signals=False)


def run_planner_node(argv: Sequence[str], default_planner: str) -> int:
    """``offripp ros-node``: run the planner node until shutdown (exit code)."""
    _init("offripp_planner", argv)
    try:
        config = read_params(PlannerNodeConfig, {"planner": default_planner})
        if not config.planner:
            config = config.replace(planner=default_planner)
        node = PlannerNode(config)
    except (ConfigError, DeployError, ValueError, OSError) as err:
        rospy.logfatal(f"offripp: {err}")
        return 2
    rospy.loginfo(f"offripp: planner node ready ({config.planner}); state in {config.state_folder}")
    rospy.spin()
    node.close()
    return 0


def run_sim_robot_node(argv: Sequence[str]) -> int:
    """``offripp ros-sim-robot``: run the simulated robot until shutdown (exit code)."""
    _init("offripp_sim_robot", argv)
    try:
        node = SimRobotNode(read_params(SimRobotNodeConfig))
    except (ConfigError, ValueError) as err:
        rospy.logfatal(f"offripp: {err}")
        return 2
    node.spin()
    return 0


__all__ = ["DROP_REASONS", "PlannerNode", "PlannerNodeConfig", "READING_TYPES", "ROS_PATH_ENV", "SIM_MODES",
           "SimRobotNode", "SimRobotNodeConfig", "apply_event", "grid_message", "path_message", "read_params",
           "ros_python_folders", "run_planner_node", "run_sim_robot_node"]
