"""What ``OnlinePlanner``, ``Arena`` and ``MissionStore`` do with hostile or broken input:
readings against the value range, non-finite beliefs, absurd arenas and budgets, waypoints
on the arena's edge, bounded readings, budget charged by the reported path, one process
per state directory."""

from __future__ import annotations

import itertools
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from offripp.deploy import Arena, DeployError, MissionConfig, OnlinePlanner
from offripp.deploy.store import MissionStore, StateDirInUse

ROOT = Path(__file__).resolve().parents[1]


class CountingPlanner:
    """A planner that records how often it was asked (takes the first allowed slot)."""

    name = "counting"

    def __init__(self) -> None:
        self.calls = 0

    def reset(self, obs, env) -> None:
        pass

    def act(self, obs) -> int:
        self.calls += 1
        return int(np.flatnonzero(obs["action_mask"])[0])


def mission(config: MissionConfig | None = None, planner=None, **start) -> OnlinePlanner:
    online = OnlinePlanner(planner, config=config) if planner else OnlinePlanner.from_spec("greedy", config=config)
    kwargs = {"arena": (0, 0, 1.5, 1.5), "start": (0, 0), "destination": (1.5, 1.5), "budget": 12.0,
              "num_nodes": 60, "seed": 2, **start}
    online.start(**kwargs)
    return online


@pytest.mark.parametrize("value", [1e39, 255.0, -1.0, 1.5 + 1e-9])
def test_readings_far_outside_the_value_range_are_refused(value: float) -> None:
    online = mission()
    with pytest.raises(DeployError, match="^value: .*value_range"):
        online.observe((0.3, 0.3), value)
    assert online.readings_received == 0 and online.reported_path == [(0.0, 0.0)]
    online.observe((0.3, 0.3), 1.5)  # the edge of the default tolerance (half the range) is accepted
    online.observe((0.3, 0.3), -0.5)


def test_clip_policy_clips_and_counts() -> None:
    online = mission(MissionConfig(value_policy="clip", value_tolerance=0.0, reading_policy="all"))
    online.observe((0.3, 0.3), 1e39)
    online.observe((0.6, 0.3), -7.0)
    online.observe((0.9, 0.3), 0.25)
    decision = online.next_waypoint((0.9, 0.3))
    assert decision.values_clipped == 2 and decision.readings_used == 3
    assert online.belief.measurement_values.tolist() == [1.0, 0.0, 0.25]
    assert np.all(np.isfinite(online.belief.node_mean))


def test_a_non_finite_belief_never_reaches_the_planner() -> None:
    planner = CountingPlanner()
    online = mission(planner=planner)
    calls = planner.calls
    online.belief.node_mean[5] = np.nan  # whatever made it NaN, the network must not run on it
    with pytest.raises(DeployError, match="^samples: the belief is not finite"):
        online.next_waypoint((0.0, 0.0))
    assert planner.calls == calls


@pytest.mark.parametrize("start, field", [
    ({"destination": (0.0, 0.0)}, "destination"),
    ({"arena": (-1e308, -1e308, 1e308, 1e308), "destination": (1.0, 1.0)}, "arena"),
    ({"arena": (0, 0, 1e-300, 1e-300), "start": (0, 0), "destination": (1e-300, 1e-300), "budget": 1e10}, "arena"),
    ({"arena": (0, 0, 1e-3, 1e-3), "destination": (1e-3, 1e-3), "budget": 1e10}, "budget"),
    ({"arena": (1e12, 1e12, 1e12 + 1e-3, 1e12 + 1e-3), "start": (1e12, 1e12), "destination": (1e12, 1e12)}, "arena"),
    ({"value_range": (-1e308, 1e308)}, "value_range"),
    ({"value_range": (1e300, 1e300 * (1 + 1e-15))}, "value_range"),
])
def test_absurd_missions_are_refused_naming_the_field(start: dict, field: str) -> None:
    with pytest.raises(DeployError, match=f"^{field}"):
        mission(**start)


ROUND = [0.0, 0.1, 0.3, 1.0, 1.7, 3.3, 12.0, 100.1]
SIDES = [0.1, 0.3, 0.7, 1.1, 1.5, 2.9, 3.3, 10.1, 77.7, 1e3, 1e4]


def test_waypoints_stay_inside_many_arenas() -> None:
    # 1,408 arenas of round numbers (x, y origin from ROUND, negated or not, side from SIDES):
    # every node and so every waypoint passes the arena's own check, the destination too.
    arenas = 0
    for (x0, y0), side, sign in itertools.product(itertools.product(ROUND, ROUND), SIDES, (1.0, -1.0)):
        xmin, ymin = sign * x0, sign * y0
        if arenas % 13 == 0:  # whole missions on a sample; node positions and corners on all
            online = mission(arena=(xmin, ymin, xmin + side, ymin + side), start=(xmin, ymin),
                             destination=(xmin + side, ymin + side), budget=6 * side, num_nodes=30)
            nodes = online.node_positions()
            for node in nodes:
                online.arena.check(node, "waypoint")
            decision, steps = online.decisions[-1], 0
            while not decision.done and steps < 400:
                online.arena.check(decision.waypoint, "waypoint")
                decision = online.next_waypoint(decision.waypoint)
                steps += 1
            assert decision.done
        arena = Arena(xmin, ymin, xmin + side, ymin + side)
        corners = arena.to_metres(np.array([[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]))
        for corner in corners:
            arena.check(corner)
        arenas += 1
    assert arenas == len(ROUND) ** 2 * len(SIDES) * 2 == 1408


def test_travelled_zero_charges_the_reported_path() -> None:
    online = mission()
    online.observe((0.3, 0.4), 0.5)  # 0.5 m from the start
    decision = online.next_waypoint((0.3, 0.0), travelled=0.0)  # then 0.4 m
    assert decision.remaining_budget == pytest.approx(12.0 - 0.9, abs=1e-12)
    decision = online.next_waypoint((0.3, 0.0), travelled=0.25)  # an odometer's value is taken as it is
    assert decision.remaining_budget == pytest.approx(12.0 - 1.15, abs=1e-12)


def test_readings_are_capped_per_decision_and_per_mission_and_thinned_by_distance() -> None:
    config = MissionConfig(reading_policy="all", max_readings_per_decision=10, max_readings=25)
    online = mission(config, budget=500.0)
    # 2,000 readings along a straight line, denser in its first half: the kept ten are
    # evenly spaced by distance, not by index.
    xs = np.concatenate([np.linspace(0.0, 0.75, 1600), np.linspace(0.75, 1.5, 401)[1:]])
    for x in xs:
        online.observe((x, 0.2), 0.5)
    decision = online.next_waypoint((1.5, 0.2))
    assert decision.readings_used == 10 and decision.readings_capped == 1990
    kept = online.belief.measurement_points[:, 0] * 1.5
    assert np.allclose(np.diff(kept), 1.5 / 9, atol=0.01)
    for step in range(3):
        for x in np.linspace(0.1, 1.4, 30):
            online.observe((x, 0.5 + 0.2 * step), 0.5)
        decision = online.next_waypoint((1.4, 0.5 + 0.2 * step))
    assert online.belief.gp.count == 25  # the mission's cap
    assert decision.readings_used == 0 and decision.readings_capped == 30


def test_a_second_store_on_one_state_dir_is_refused(tmp_path: Path) -> None:
    store = MissionStore(tmp_path)
    with pytest.raises(StateDirInUse, match="in use by another process"):
        MissionStore(tmp_path)
    other = subprocess.run([sys.executable, "-c", "import sys; from offripp.deploy.store import MissionStore; "
                            "MissionStore(sys.argv[1])", str(tmp_path)], cwd=ROOT, capture_output=True, text=True)
    assert other.returncode != 0 and "StateDirInUse" in other.stderr
    store.close()
    MissionStore(tmp_path).close()  # released on close


def test_store_is_durable_and_opens_logs_written_before_the_updated_column(tmp_path: Path) -> None:
    db = sqlite3.connect(tmp_path / "missions.sqlite")
    db.executescript("""
        CREATE TABLE missions (id TEXT PRIMARY KEY, token_sha256 TEXT NOT NULL, request TEXT NOT NULL,
            status TEXT NOT NULL, created REAL NOT NULL);
        CREATE TABLE events (mission_id TEXT NOT NULL, seq INTEGER NOT NULL, request TEXT NOT NULL,
            decision TEXT NOT NULL, PRIMARY KEY (mission_id, seq));
        INSERT INTO missions VALUES ('m1', 'abc', '{}', 'open', 100.0);
    """)
    db.close()
    store = MissionStore(tmp_path)
    assert store._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert store.mission("m1")["updated"] == 100.0
    assert store.expire(idle_before=150.0) == ["m1"] and store.mission("m1")["status"] == "expired"
    store.append("m1", 1, {"position": [0, 0]}, {"waypoint": [1, 1]}, "open")
    assert store.event("m1", 1) == {"request": {"position": [0, 0]}, "decision": {"waypoint": [1, 1]}}
    store.set_status("m1", "deleted")
    store.append("m1", 2, {"position": [0, 0]}, {"waypoint": [1, 1]}, "open")
    assert store.mission("m1")["status"] == "deleted"  # a delete is final
    store.create("m2", "token", {}, "open")
    assert store.purge(ended_before=time.time() + 1) == 1  # ended missions only
    assert store.mission("m1") is None and store.event("m1", 1) is None and store.mission("m2") is not None
    store.close()
