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

What the nodes do is :mod:`offripp.deploy.nodes` (no middleware); this module is the rospy
glue: messages to plain values and back, parameters, services, a worker thread.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import json
import os
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from offripp.config import ConfigBase, ConfigError
from offripp.deploy.arena import Arena, DeployError
from offripp.deploy.nodes import PlannerCore, PlannerNodeConfig, SimRobotCore, SimRobotNodeConfig, Step, coerce_params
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


def read_params(config_class: type[ConfigBase], defaults: dict[str, Any] | None = None) -> Any:
    """``config_class`` from the node's private parameters (``~name``), coerced and
    validated by :func:`~offripp.deploy.nodes.coerce_params`."""
    values = dict(defaults or {})
    prefix = rospy.get_name().rstrip("/") + "/"
    for key in rospy.get_param_names():
        if key.startswith(prefix):
            values[key[len(prefix):]] = rospy.get_param(key)
    return coerce_params(config_class, values)


# ----------------------------------------------------------------------------- messages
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
class PlannerNode:
    """The planner node: a :class:`~offripp.deploy.nodes.PlannerCore` on rospy (module
    docstring). Build after ``rospy.init_node``."""

    def __init__(self, config: PlannerNodeConfig) -> None:
        latched = {"queue_size": 1, "latch": True}
        self.pub_waypoint = rospy.Publisher(config.waypoint_topic, PointStamped, **latched)
        self.pub_status = rospy.Publisher("~status", String, **latched)
        self.pub_route = rospy.Publisher("~route", PathMsg, **latched)
        self.pub_planned = rospy.Publisher("~planned", PathMsg, **latched)
        self.pub_mean = rospy.Publisher("~belief_mean", OccupancyGrid, **latched)
        self.pub_std = rospy.Publisher("~belief_std", OccupancyGrid, **latched)
        self.pub_runtime = rospy.Publisher("~decision_ms", Float32, queue_size=10)
        self.pub_budget = rospy.Publisher("~remaining_budget", Float32, queue_size=10, latch=True)
        self.core = PlannerCore(config, rospy.get_name(), rospy.get_time, rospy.loginfo, self._publish,
                                warn=rospy.logwarn)
        self.core.resume()
        self._wake: queue.Queue = queue.Queue()
        self._stopped = threading.Event()
        self.worker = threading.Thread(target=self._work, name="offripp-planner", daemon=True)
        self.worker.start()
        rospy.Service("~start_mission", Trigger, self._srv_start)
        rospy.Service("~stop_mission", Trigger, self._srv_stop)
        rospy.Service("~get_status", Trigger, lambda _: TriggerResponse(True, json.dumps(self.core.status())))
        reading_class = Illuminance if config.reading_type == "illuminance" else Float32
        rospy.Subscriber(config.odometry_topic, Odometry, self._on_odometry, queue_size=None)
        rospy.Subscriber(config.reading_topic, reading_class, self._on_reading, queue_size=None)
        self.pub_status.publish(String(json.dumps(self.core.status())))

    def _on_odometry(self, message: Odometry) -> None:
        point = message.pose.pose.position
        if self.core.on_odometry(message.header.stamp.to_sec(), (point.x, point.y)):
            self._wake.put(True)

    def _on_reading(self, message: Any) -> None:
        if isinstance(message, Illuminance):
            self.core.on_reading(message.header.stamp.to_sec(), message.illuminance, message.variance)
        else:
            self.core.on_reading(None, message.data)

    def _work(self) -> None:
        while not self._stopped.is_set():
            try:
                self._wake.get(timeout=0.5)
            except queue.Empty:
                continue
            time.sleep(self.core.config.settle_time)  # the leg's last readings may still be on their way
            try:
                self.core.decide()
            except Exception as err:  # a planner failure must not take the node down
                rospy.logerr(f"offripp: decision failed: {type(err).__name__}: {err}")

    def _srv_start(self, _request: Any) -> TriggerResponse:
        try:
            latest = self.core.odometry[-1].position if self.core.odometry else None
            mission = self.core.start_mission(read_params(PlannerNodeConfig), latest)
        except (DeployError, ConfigError, ValueError, OSError) as err:
            return TriggerResponse(False, str(err))
        return TriggerResponse(True, json.dumps({"mission_id": mission.mission_id}))

    def _srv_stop(self, _request: Any) -> TriggerResponse:
        stopped = self.core.stop_mission()
        if stopped is None:
            return TriggerResponse(False, "no open mission")
        return TriggerResponse(True, json.dumps({"mission_id": stopped, "status": "stopped"}))

    def _publish(self, core: PlannerCore) -> None:
        """After every change of the mission (the core's lock is held)."""
        mission, frame = core.mission, core.config.frame_id
        decision, online = mission.decision, mission.online
        waypoint = PointStamped()
        waypoint.header.frame_id, waypoint.header.stamp = frame, rospy.Time.now()
        waypoint.point.x, waypoint.point.y = decision.waypoint
        self.pub_waypoint.publish(waypoint)
        self.pub_route.publish(path_message(online.reported_path, frame))
        self.pub_planned.publish(path_message(core.planned(), frame))
        self.pub_mean.publish(grid_message(online.belief.grid_mean, online.arena, frame))
        self.pub_std.publish(grid_message(np.sqrt(np.maximum(online.belief.grid_var, 0.0)), online.arena, frame))
        self.pub_runtime.publish(Float32(decision.decision_ms))
        self.pub_budget.publish(Float32(decision.remaining_budget))
        self.pub_status.publish(String(json.dumps(core.status())))

    def close(self) -> None:
        self._stopped.set()
        self.core.close()


# ----------------------------------------------------------------------------- sim robot node
_FAST_ARRIVAL_PAUSE = 0.02  # seconds before a leg's arrival odometry when real_time is 0
class SimRobotNode:
    """The simulated robot (:class:`~offripp.deploy.nodes.SimRobotCore`) on rospy: follows
    ``/way_point``, publishes its odometry and readings (raw units, 0-1000)."""

    def __init__(self, config: SimRobotNodeConfig) -> None:
        self.config = config
        self.core = SimRobotCore(config)
        self.target: tuple[float, float] | None = None
        self.last_stamp = 0.0
        self.waypoints: queue.Queue = queue.Queue()
        self.pub_odometry = rospy.Publisher(config.odometry_topic, Odometry, queue_size=10000)
        self.pub_reading = rospy.Publisher(config.reading_topic, Illuminance, queue_size=10000)
        rospy.Subscriber(config.waypoint_topic, PointStamped, self._on_waypoint, queue_size=None)

    def _on_waypoint(self, message: PointStamped) -> None:
        self.waypoints.put((message.point.x, message.point.y))

    def publish(self, step: Step) -> None:
        """One step: slept at ``real_time``, stamped (strictly increasing), its odometry and
        its reading with the same stamp."""
        if self.config.real_time > 0 and step.wait > 0:
            time.sleep(step.wait / self.config.real_time)
        now = max(rospy.get_time(), self.last_stamp + 1e-6)
        self.last_stamp = now
        stamp = rospy.Time.from_sec(now)
        message = Odometry()
        message.header.frame_id, message.header.stamp = self.config.frame_id, stamp
        message.child_frame_id = "base_link"
        message.pose.pose.position.x, message.pose.pose.position.y = step.position
        message.pose.pose.orientation.z = float(np.sin(step.heading / 2))
        message.pose.pose.orientation.w = float(np.cos(step.heading / 2))
        self.pub_odometry.publish(message)
        if step.reading is not None:
            reading = Illuminance()
            reading.header.frame_id, reading.header.stamp = "light_sensor", stamp
            reading.illuminance = step.reading
            self.pub_reading.publish(reading)

    def spin(self) -> None:
        period = 1.0 / self.config.idle_rate
        while not rospy.is_shutdown():
            try:
                waypoint = self.waypoints.get(timeout=period)
            except queue.Empty:  # idle: the robot still reports where it is
                self.publish(self.core.here())
                continue
            while not self.waypoints.empty():  # only the newest waypoint counts
                waypoint = self.waypoints.get()
            if waypoint != self.target or self.core.here().position != waypoint:
                self.target = waypoint
                steps = self.core.drive(waypoint)
                for index, step in enumerate(steps):
                    if index == len(steps) - 1 and self.config.real_time == 0:
                        # As fast as possible, the leg's last readings would race the arrival
                        # odometry on the other topic; the planner waits ~settle_time on top.
                        time.sleep(_FAST_ARRIVAL_PAUSE)
                    self.publish(step)
            self.publish(self.core.here())


# ----------------------------------------------------------------------------- entry points
def _init(name: str, argv: Sequence[str]) -> None:
    # rospy reads `_param:=value` (private parameters) and `from:=to` (remaps) from argv.
    rospy.init_node(name, argv=[sys.argv[0], *argv])


def run_planner_node(argv: Sequence[str], default_planner: str) -> int:
    """``offripp ros-node``: run the planner node until shutdown (exit code)."""
    _init("offripp_planner", argv)
    try:
        config = read_params(PlannerNodeConfig)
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


__all__ = ["PlannerNode", "ROS_PATH_ENV", "SimRobotNode", "grid_message", "path_message", "read_params",
           "ros_python_folders", "run_planner_node", "run_sim_robot_node"]
