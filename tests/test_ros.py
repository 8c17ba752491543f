"""The ROS 1 nodes (offripp/deploy/ros.py) against a real ROS master on loopback.

Each test module run starts its own ``roscore`` on a free port (``ROS_MASTER_URI``) with its
own ``ROS_HOME``; the nodes run as separate processes (``roslaunch`` of the shipped launch
files, or the ``offripp ros-node`` / ``ros-sim-robot`` commands), and this process never
imports rospy: it reads the mission log the node writes (the SQLite store of ``offripp
serve``), the master's XML-RPC API and a small rospy client run as a child
(tests/_ros_client.py). Skipped where ROS 1 is not installed, except under CI, which
installs it (scripts/install_ros.sh) and fails here without it.
"""

from __future__ import annotations

import ast
import json
import math
import os
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import time
import xmlrpc.client
from pathlib import Path

import pytest

from _helpers import in_ci
from offripp.config import LightConfig
from offripp.deploy import MissionConfig, OnlinePlanner
from offripp.envs.light import evaluation_seed
from offripp.eval.runner import evaluation_instance
from test_deploy_online import evaluate_route

ROOT = Path(__file__).resolve().parents[1]
ROS_PACKAGE = ROOT / "offripp/deploy/offripp_ros"
OFFRIPP_MODEL = f"offripp:{ROOT / 'models/offripp/light-expert'}"
SEED = evaluation_seed(0, 0)  # offripp evaluate's instance 0
NODE = "/offripp_planner"
# A perfect robot: straight legs, readings of the exact field where the simulator measures,
# and the evaluation's GP noise; the node then plans on offripp evaluate's instance 0 at budget 8.
EXACT = {"budget": "12.0", "seed": str(SEED), "mode": "exact", "real_time": "0", "reach_tolerance": "1e-6"}

if shutil.which("roscore") is None or shutil.which("roslaunch") is None:
    if in_ci():
        pytest.fail("ROS 1 is not installed; CI installs it with scripts/install_ros.sh", pytrace=False)
    pytest.skip("ROS 1 is not installed (bash scripts/install_ros.sh)", allow_module_level=True)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def ros_env(tmp_path_factory):
    """A roscore on its own loopback port; the environment nodes are started with."""
    home = tmp_path_factory.mktemp("ros_home")
    port = _free_port()
    env = {**os.environ, "ROS_MASTER_URI": f"http://127.0.0.1:{port}", "ROS_HOME": str(home),
           "ROS_IP": "127.0.0.1", "ROS_PACKAGE_PATH": str(ROS_PACKAGE.parent), "OFFRIPP_PYTHON": sys.executable,
           "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")]), "PYTHONUNBUFFERED": "1"}
    env.pop("ROS_HOSTNAME", None)
    log = open(home / "roscore.log", "w")
    core = subprocess.Popen(["roscore", "-p", str(port)], env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    master = xmlrpc.client.ServerProxy(env["ROS_MASTER_URI"])
    deadline = time.monotonic() + 30
    while True:
        try:
            master.getSystemState("/test")
            break
        except OSError:
            if time.monotonic() > deadline or core.poll() is not None:
                pytest.fail(f"roscore did not come up: {(home / 'roscore.log').read_text()[-2000:]}")
            time.sleep(0.2)
    yield env
    os.killpg(core.pid, signal.SIGINT)
    try:
        core.wait(timeout=15)
    except subprocess.TimeoutExpired:
        os.killpg(core.pid, signal.SIGKILL)
    log.close()


class Process:
    """A node or roslaunch in its own process group, its output in a file."""

    def __init__(self, argv: list[str], env: dict[str, str], log: Path) -> None:
        self.log_path = log
        self._log = open(log, "w")
        self.proc = subprocess.Popen(argv, env=env, stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True)

    def output(self) -> str:
        return self.log_path.read_text()

    def stop(self, sig: int = signal.SIGINT) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, sig)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._log.close()


def offripp_command(command: str, *ros_args: str) -> list[str]:
    return [sys.executable, "-c", "import sys; from offripp.cli import main; sys.exit(main())", command, *ros_args]


def roslaunch(env: dict[str, str], log: Path, launch: str, **args: str) -> Process:
    return Process(["roslaunch", "offripp_ros", launch, *(f"{k}:={v}" for k, v in args.items())], env, log)


def missions(state_dir: Path) -> list[tuple[str, str, dict]]:
    """(id, status, request) of the node's missions in its store."""
    if not (state_dir / "missions.sqlite").exists():
        return []
    try:
        with sqlite3.connect(state_dir / "missions.sqlite") as db:
            rows = db.execute("SELECT id, status, request FROM missions ORDER BY created").fetchall()
    except sqlite3.OperationalError:  # the node is creating the tables right now
        return []
    return [(i, s, json.loads(r)) for i, s, r in rows]


def events(state_dir: Path, mission_id: str) -> list[tuple[int, dict, dict]]:
    with sqlite3.connect(state_dir / "missions.sqlite") as db:
        rows = db.execute("SELECT seq, request, decision FROM events WHERE mission_id = ? ORDER BY seq",
                          (mission_id,)).fetchall()
    return [(seq, json.loads(r), json.loads(d)) for seq, r, d in rows]


def wait_for(predicate, timeout: float, what: str, *processes: Process):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        for process in processes:
            if process.proc.poll() is not None:
                pytest.fail(f"{what}: {process.proc.args[0]} exited ({process.proc.returncode}):\n"
                            f"{process.output()[-3000:]}")
        time.sleep(0.1)
    pytest.fail(f"{what}: not within {timeout:g} s\n" + "\n".join(p.output()[-3000:] for p in processes))


def done_mission(state_dir: Path):
    found = missions(state_dir)
    return found if found and found[-1][1] == "done" else None


def decided(decision: dict) -> dict:
    """What a decision decided (its timings left out)."""
    return {key: list(value) if key == "waypoint" else value for key, value in decision.items()
            if not key.endswith("_ms")}


def replay(request: dict, logged: list[tuple[int, dict, dict]]) -> list[dict]:
    """The logged mission replayed in this process: an independent OnlinePlanner fed the
    logged readings and positions (the reference the node's decisions must equal)."""
    online = OnlinePlanner.from_spec(request["planner"], seed=request["seed"],
                                     config=MissionConfig.from_dict(request["mission_config"]))
    online.start(arena=request["arena"], start=request["start"], destination=request["destination"],
                 budget=request["budget"], num_nodes=request["num_nodes"], seed=request["seed"],
                 value_range=request["value_range"])
    decisions = []
    for _, event, _ in logged:
        for sample in event["samples"]:
            online.observe(sample["position"], sample["value"])
        decisions.append(decided(online.next_waypoint(event["position"], travelled=event["travelled"]).to_dict()))
    return decisions


@pytest.mark.parametrize("planner", ["greedy", OFFRIPP_MODEL], ids=["greedy", "offripp-expert-data"])
def test_launched_mission_through_the_sim_robot_is_offripp_evaluates(ros_env, tmp_path, planner) -> None:
    state = tmp_path / "state"
    launch = roslaunch(ros_env, tmp_path / "launch.log", "sim.launch", planner=planner, state_dir=str(state),
                       picture=str(tmp_path / "mission.png"), alpha="1e-10", **EXACT)
    try:
        found = wait_for(lambda: done_mission(state), 180, "mission done", launch)
        # The picture is drawn after the last decision was logged.
        wait_for(lambda: (tmp_path / "mission.png").exists(), 30, "mission picture", launch)
    finally:
        launch.stop()
    (mission_id, _, request), = found
    logged = events(state, mission_id)
    route = [1] + [decision["snapped_node"] for _, _, decision in logged]
    expected_route, expected_trace = evaluate_route(planner, 8.0, 0, 400)
    assert route == expected_route and len(route) > 10
    assert math.isclose(logged[-1][2]["cov_trace"], expected_trace, rel_tol=1e-9)
    # Every reading of the route reached the belief where the simulator measured it.
    instance = evaluation_instance(LightConfig(num_nodes=400), 8.0, 0, 0)
    assert sum(len(event["samples"]) for _, event, _ in logged) > 20
    assert all(0 <= s["position"][0] <= 1.5 for _, event, _ in logged for s in event["samples"])
    assert request["seed"] == SEED and len(instance.node_coords) == 402
    assert "dropped" not in launch.output()
    assert (tmp_path / "mission.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_unicycle_with_noise_and_drift_completes_and_every_decision_replays(ros_env, tmp_path) -> None:
    # The launch file's defaults: the shipped OffRIPP model plans (an empty ~planner).
    state = tmp_path / "state"
    launch = roslaunch(ros_env, tmp_path / "launch.log", "sim.launch", state_dir=str(state),
                       noise="0.05", drift="0.02", real_time="0", seed=str(evaluation_seed(0, 1)))
    try:
        found = wait_for(lambda: done_mission(state), 180, "mission done", launch)
    finally:
        launch.stop()
    (mission_id, _, request), = found
    logged = events(state, mission_id)
    assert len(logged) > 10 and logged[-1][2]["done"]
    assert [seq for seq, _, _ in logged] == list(range(1, len(logged) + 1))
    # The budget charged is the odometry's path, never shorter than the straight line between
    # the positions the decisions were made at (the unicycle curves, drift or not).
    positions = [request["start"]] + [event["position"] for _, event, _ in logged]
    for (_, event, _), a, b in zip(logged, positions, positions[1:]):
        assert event["travelled"] >= math.dist(a, b) - 1e-9
    assert replay(request, logged) == [decided(decision) for _, _, decision in logged]


def test_malformed_messages_are_dropped_logged_and_counted(ros_env, tmp_path) -> None:
    node = Process(offripp_command("ros-node", "_planner:=greedy", f"_state_dir:={tmp_path / 'state'}"),
                   ros_env, tmp_path / "node.log")
    try:
        client = subprocess.run([sys.executable, str(ROOT / "tests/_ros_client.py"), "malformed", NODE],
                                env=ros_env, capture_output=True, text=True, timeout=120)
        assert client.returncode == 0, client.stderr[-3000:]
        status = json.loads(client.stdout.strip().splitlines()[-1])
        assert node.proc.poll() is None, node.output()
    finally:
        node.stop()
    assert status["state"] == "open" and status["decisions"] == 1
    assert status["dropped"] == {"not_finite": 3, "outside_arena": 1, "stale": 3, "out_of_order": 1,
                                 "no_odometry": 0}
    output = node.output()
    for reason in ("not_finite", "outside_arena", "stale", "out_of_order"):
        assert f"dropped ({reason}" in output


def test_kill_9_then_restart_continues_the_logged_mission(ros_env, tmp_path) -> None:
    state = tmp_path / "state"
    # The odometry on another topic: a remap for the planner, the topic parameter for the robot.
    planner_args = ("_planner:=greedy", f"_seed:={SEED}", "_alpha:=1e-10", "_reach_tolerance:=1e-6",
                    f"_state_dir:={state}", "state_estimation:=/robot/odom")
    robot = Process(offripp_command("ros-sim-robot", f"_seed:={SEED}", "_mode:=exact", "_real_time:=0",
                                    "_odometry_topic:=/robot/odom"), ros_env, tmp_path / "robot.log")
    node = Process(offripp_command("ros-node", *planner_args), ros_env, tmp_path / "node1.log")
    try:
        mission_id = wait_for(lambda: (lambda m: m[0][0] if m and len(events(state, m[0][0])) >= 15 else None)(
            missions(state)), 120, "15 decisions", node, robot)
        os.killpg(robot.proc.pid, signal.SIGSTOP)  # no more arrivals: the mission cannot end before the kill
        node.stop(signal.SIGKILL)
        before = events(state, mission_id)
        node = Process(offripp_command("ros-node", *planner_args), ros_env, tmp_path / "node2.log")
        os.killpg(robot.proc.pid, signal.SIGCONT)
        found = wait_for(lambda: done_mission(state), 120, "mission done after the restart", node, robot)
    finally:
        node.stop()
        if robot.proc.poll() is None:
            os.killpg(robot.proc.pid, signal.SIGCONT)  # a stopped robot would not see SIGINT
        robot.stop()
    assert [m[0] for m in found] == [mission_id]  # the same mission, continued
    after = events(state, mission_id)
    assert after[:len(before)] == before and len(after) > len(before)
    assert [seq for seq, _, _ in after] == list(range(1, len(after) + 1))
    assert f"resumed mission {mission_id} after {len(before)} logged decisions" in node.output()
    assert replay(found[0][2], after) == [decided(decision) for _, _, decision in after]


def _documented_names(section: str) -> set[str]:
    """Backticked names in the first column of the tables under docs/deploy.md's ``section``."""
    text = (ROOT / "docs/deploy.md").read_text()
    start = text.index(f"## {section}")
    end = text.find("\n## ", start + 1)
    names = set()
    for line in text[start:end if end > 0 else None].splitlines():
        match = re.match(r"\|\s*`([^`]+)`", line)
        if match:
            names.add(match.group(1))
    return names


def _config_fields(class_name: str) -> set[str]:
    tree = ast.parse((ROOT / "offripp/deploy/nodes.py").read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == class_name)
    return {n.target.id for n in cls.body if isinstance(n, ast.AnnAssign)}


def test_documented_topics_services_and_parameters_are_the_nodes(ros_env, tmp_path) -> None:
    launch = roslaunch(ros_env, tmp_path / "launch.log", "planner.launch", planner="greedy",
                       state_dir=str(tmp_path / "state"))
    master = xmlrpc.client.ServerProxy(ros_env["ROS_MASTER_URI"])

    expected = {"~status", "~route", "~planned", "~belief_mean", "~belief_std", "~decision_ms", "~remaining_budget",
                "~start_mission", "~stop_mission", "~get_status", "/state_estimation", "/illuminance", "/way_point"}

    def node_graph():
        _, _, (publishers, subscribers, services) = master.getSystemState("/test")
        mine = [{name for name, nodes in kind if NODE in nodes} for kind in (publishers, subscribers, services)]
        # rospy registers its logger services first, the node's own names follow one by one:
        # wait for every name the node should have (a count of 3 services raced the rest),
        # then check them against the docs below
        names = {name.replace(NODE + "/", "~") for name in set().union(*mine)}
        return mine if expected <= names else None

    try:
        published, subscribed, served = wait_for(node_graph, 60, "node registered", launch)
        _, _, names = master.getParamNames("/test")
    finally:
        launch.stop()
    documented = _documented_names("Deploy with ROS")
    ours = {name for name in published | subscribed | served if name.startswith(NODE) or name in
            ("/state_estimation", "/illuminance", "/way_point")}
    ours = {name.replace(NODE + "/", "~") for name in ours}
    assert ours - {"~get_loggers", "~set_logger_level"} <= documented
    assert expected <= ours
    parameters = {f"~{name}" for name in _config_fields("PlannerNodeConfig")}
    assert parameters <= documented
    assert {name.replace(NODE + "/", "~") for name in names if name.startswith(NODE + "/")} <= parameters
    assert {f"~{name}" for name in _config_fields("SimRobotNodeConfig")} <= _documented_names("Deploy with ROS")
