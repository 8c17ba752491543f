"""The ROS nodes' logic without ROS (offripp/deploy/nodes.py): parameters, message
validation, placing readings by stamp, arrival, the mission log and its replay, and the
simulated robot's legs. Runs everywhere; tests/test_ros.py runs the same nodes on a real
ROS master."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offripp.config import ConfigError
from offripp.deploy import DeployError
from offripp.deploy.nodes import (DROP_REASONS, PlannerCore, PlannerNodeConfig, SimRobotCore, SimRobotNodeConfig,
                                  coerce_params)
from offripp.deploy.sim_robot import VALUE_RANGE
from offripp.envs.light import GaussianMixtureField, Instance
from offripp.envs.light.measurements import place_measurements

ROOT = Path(__file__).resolve().parents[1]


class Clock:
    """A hand-driven clock (seconds)."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def make_core(tmp_path: Path, clock: Clock, logs: list[str], **params) -> PlannerCore:
    config = PlannerNodeConfig(planner="greedy", state_dir=str(tmp_path / "state"), num_nodes=60, **params)
    return PlannerCore(config, "/test_planner", clock, logs.append)


def field_value(position) -> float:
    """A made-up light field, raw units."""
    x, y = position
    return 500.0 * (1.0 + math.sin(3.0 * x) * math.cos(2.0 * y))


def drive_leg(core: PlannerCore, clock: Clock, steps: int = 5) -> dict:
    """Drive straight to the waypoint, odometry and a reading at every step, then decide."""
    begin = np.asarray(core.odometry[-1].position)
    end = np.asarray(core.mission.decision.waypoint)
    arrived = False
    for i in range(1, steps + 1):
        clock.now += 0.1
        point = begin + (end - begin) * i / steps
        arrived = core.on_odometry(clock.now, point) or arrived  # within reach_tolerance: maybe before the end
        core.on_reading(clock.now, field_value(point))
    assert arrived
    core.decide()
    return core.status()


def test_parameters_are_coerced_and_typos_refused() -> None:
    config = coerce_params(PlannerNodeConfig, {"planner": "greedy", "reach_tolerance": "1e-6", "arena": [0, 0, 2, 2],
                                               "start": []})
    assert config.reach_tolerance == 1e-6 and config.arena == (0.0, 0.0, 2.0, 2.0) and config.start == ()
    with pytest.raises(ConfigError, match="reach_tolerence"):
        coerce_params(PlannerNodeConfig, {"reach_tolerence": 0.1})
    with pytest.raises(ConfigError, match="~budget"):
        coerce_params(PlannerNodeConfig, {"budget": "twelve"})
    with pytest.raises(Exception, match="square"):
        coerce_params(PlannerNodeConfig, {"arena": [0, 0, 2, 1]})


def test_bad_messages_are_dropped_counted_and_logged_and_never_reach_the_mission(tmp_path) -> None:
    clock, logs = Clock(), []
    core = make_core(tmp_path, clock, logs)
    assert not core.on_odometry(clock.now, (float("nan"), 0.5))
    assert not core.on_odometry(clock.now, (5.0, 5.0))
    assert not core.on_odometry(clock.now - 10.0, (0.5, 0.5))  # older than max_age
    assert core.mission is None
    core.on_odometry(clock.now, (0.0, 0.0))  # autostart
    assert core.status()["state"] == "open"
    clock.now += 0.1
    core.on_odometry(clock.now, (0.01, 0.0))
    core.on_odometry(clock.now - 0.05, (0.02, 0.0))  # older than the previous odometry
    core.on_reading(clock.now, float("nan"))
    core.on_reading(clock.now, 500.0, variance=float("inf"))
    core.on_reading(clock.now - 10.0, 500.0)
    core.on_reading(clock.now - 0.5, 500.0)  # fresh, but from before the mission's first decision
    status = core.status()
    assert status["dropped"] == {"not_finite": 3, "outside_arena": 1, "stale": 3, "out_of_order": 1,
                                 "no_odometry": 0}
    assert set(status["dropped"]) == set(DROP_REASONS)
    assert status["decisions"] == 1 and status["readings"] == 0 and not core.pending and not core.placed
    assert [o.position.tolist() for o in core.odometry] == [[0.0, 0.0], [0.01, 0.0]]
    for reason in ("not_finite", "outside_arena", "stale", "out_of_order"):
        assert any(f"dropped ({reason}" in line for line in logs)


def test_a_reading_is_placed_at_the_latest_odometry_not_newer_than_its_stamp(tmp_path) -> None:
    clock, logs = Clock(), []
    core = make_core(tmp_path, clock, logs, reading_policy="all")
    core.on_odometry(clock.now, (0.0, 0.0))
    start = clock.now
    core.on_odometry(start + 1.0, (0.1, 0.0))
    clock.now = start + 2.0
    core.on_reading(start + 1.5, 100.0)  # between two odometry messages, the second not here yet
    assert core.pending == [(start + 1.5, 100.0)] and core.placed == []
    core.on_odometry(start + 2.0, (0.2, 0.0))
    assert [(s, p.tolist(), v) for s, p, v in core.placed] == [(start + 1.5, [0.1, 0.0], 100.0)]
    # Arrival at the waypoint: a reading stamped later belongs to the next leg.
    waypoint = core.mission.decision.waypoint
    clock.now = start + 3.0
    assert not core.on_odometry(clock.now, (waypoint[0] + 0.05, waypoint[1]))  # 5 cm: not there yet
    clock.now = start + 4.0
    assert core.on_odometry(clock.now, (waypoint[0] + 0.01, waypoint[1]))  # within 3 cm
    core.on_reading(start + 3.5, 200.0)
    core.on_reading(start + 4.5, 300.0)
    clock.now = start + 5.0
    decision = core.decide()
    event = list(core.store.events(core.mission.mission_id))[0]
    assert [(s["position"], s["value"]) for s in event["samples"]] == [([0.1, 0.0], 100.0),
                                                                       ([waypoint[0] + 0.05, waypoint[1]], 200.0)]
    assert event["position"] == [waypoint[0] + 0.01, waypoint[1]]
    path = [(0.0, 0.0), (0.1, 0.0), (0.2, 0.0), (waypoint[0] + 0.05, waypoint[1]), (waypoint[0] + 0.01, waypoint[1])]
    assert event["travelled"] == pytest.approx(sum(math.dist(a, b) for a, b in zip(path, path[1:])), rel=1e-12)
    assert decision.snapped_node == core.mission.online.decisions[0].node  # arrived: snapped to the waypoint
    assert core.pending == [(start + 4.5, 300.0)]
    assert core.decide() is None  # one decision per arrival


def test_a_restarted_core_replays_the_open_mission_and_continues_it(tmp_path) -> None:
    clock, logs = Clock(), []
    core = make_core(tmp_path, clock, logs)
    core.on_odometry(clock.now, (0.0, 0.0))
    for _ in range(4):
        status = drive_leg(core, clock)
    core.close()
    again = make_core(tmp_path, clock, logs)
    assert again.resume() is not None
    resumed = again.status()
    assert resumed["resumed"] and resumed["mission_id"] == status["mission_id"]
    for key in ("waypoint", "route", "cov_trace", "remaining_budget", "decisions", "readings"):
        assert resumed[key] == status[key], key
    again.on_odometry(clock.now + 0.1, core.odometry[-1].position)
    clock.now += 0.1
    after = drive_leg(again, clock)
    assert after["logged_decisions"] == status["logged_decisions"] + 1


def test_start_and_stop_through_the_services_keep_one_open_mission(tmp_path) -> None:
    clock, logs = Clock(), []
    core = make_core(tmp_path, clock, logs, autostart=False)
    core.on_odometry(clock.now, (0.3, 0.3))
    assert core.mission is None  # no autostart
    first = core.start_mission(core.config, core.odometry[-1].position)
    assert first.request["start"] == [0.3, 0.3]
    with pytest.raises(DeployError, match="budget"):
        core.start_mission(core.config.replace(budget=-1.0), (0.3, 0.3))
    assert core.mission is first and first.status == "open"  # a refused start leaves it
    second = core.start_mission(core.config.replace(start=(0.0, 0.0), planner=""))  # empty planner: the default
    assert second.request["planner"] == "greedy" and first.status == "deleted"
    assert core.stop_mission() == second.mission_id and core.stop_mission() is None
    assert core.status()["state"] == "stopped"
    assert [core.store.mission(m.mission_id)["status"] for m in (first, second)] == ["deleted", "deleted"]
    assert core.store.owned(core.token) == []  # a stopped mission is not resumed
    # The missions' owner token is secret (the store may be shared with offripp serve).
    token_file = tmp_path / "state" / "ros-node.test_planner.token"
    assert token_file.read_text() == core.token and len(core.token) >= 32
    assert token_file.stat().st_mode & 0o077 == 0


def test_exact_sim_robot_reads_the_field_where_the_simulator_measures() -> None:
    config = SimRobotNodeConfig(mode="exact", seed=7, side=1.5)
    robot = SimRobotCore(config)
    instance = Instance.sample(7, 1, budget=1.0, start=(0.0, 0.0), destination=(1.0, 1.0))
    field = GaussianMixtureField(instance.field_means, instance.field_sigmas)
    legs = [(0.6, 0.0), (0.6, 0.9), (1.5, 1.5)]
    position, residual = np.zeros(2), 0.0
    for waypoint in legs:
        steps = robot.drive(waypoint)
        points, residual = place_measurements(position / 1.5, np.asarray(waypoint) / 1.5, residual, 0.2)
        readings = [s for s in steps if s.reading is not None]
        assert np.allclose([s.position for s in readings], points * 1.5, rtol=0, atol=1e-12)
        low, high = VALUE_RANGE
        assert np.allclose([s.reading for s in readings], low + (high - low) * field(points), rtol=1e-12)
        assert steps[-1].position == waypoint and steps[-1].reading is None
        # Stamps follow the path at the robot's speed.
        assert sum(s.wait for s in steps) == pytest.approx(math.dist(position, waypoint) / config.speed, rel=1e-9)
        position = np.asarray(waypoint)
    assert robot.here().position == (1.5, 1.5)


def test_unicycle_sim_robot_publishes_every_step_and_every_reading() -> None:
    robot = SimRobotCore(SimRobotNodeConfig(noise=0.05, drift=0.02, seed=3))
    steps = robot.drive((0.5, 0.4))
    sim = robot.sim
    assert len(steps) == len(sim.estimated_path) - 1 and all(s.wait == robot.robot.dt for s in steps)
    readings = [s for s in steps if s.reading is not None]
    # 5 readings per second of driving, each at the reported position of its step.
    assert len(readings) == int(len(steps) * robot.robot.dt * robot.robot.reading_rate + 1e-9)
    assert steps[-1].position == tuple(sim.reported())
    assert math.dist(steps[-1].position, (0.5, 0.4)) < 0.01  # the odometry's estimate is at the waypoint


@pytest.mark.parametrize("folder_setup, message", [
    ("missing", "rospy not found"),
    ("other-python", "built for another Python"),
])
def test_the_rospy_bridge_refuses_with_the_reason(tmp_path, folder_setup, message) -> None:
    folder = tmp_path / "dist-packages"
    if folder_setup == "other-python":
        (folder / "rospy").mkdir(parents=True)
        (folder / "rospy" / "__init__.py").write_text("")
        (folder / "netifaces.cpython-39-x86_64-linux-gnu.so").write_bytes(b"")
    code = ("import importlib.util, sys\n"
            "if importlib.util.find_spec('rospy'): print('rospy importable'); sys.exit(0)\n"
            "import offripp.deploy.ros\n")
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                            env={"PATH": "/usr/bin:/bin", "OFFRIPP_ROS_PYTHONPATH": str(folder),
                                 "PYTHONPATH": str(ROOT)})
    if result.stdout.strip() == "rospy importable":
        pytest.skip("rospy is importable without the bridge here")
    assert result.returncode != 0 and message in result.stderr, result.stderr[-2000:]
