"""offripp.deploy.OnlinePlanner: metres <-> unit square, readings, budget, snapping, and
parity with ``offripp evaluate`` when the robot reads the simulated field where the
simulator measures."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from offripp.config import LightConfig
from offripp.deploy import Arena, DeployError, MissionConfig, OnlinePlanner
from offripp.envs.light import GaussianMixtureField, LightIntensityEnv, evaluation_seed
from offripp.envs.light.measurements import place_measurements
from offripp.eval.runner import EvalTask, evaluation_instance, run_episode
from offripp.planners import make_planner

ROOT = Path(__file__).resolve().parents[1]
EXPERT = ROOT / "models/light/catnipp-expert.pt"
SIDE = 1.5  # the paper's arena, metres
SIMULATOR = MissionConfig(alpha=1e-10)  # the evaluation's GP noise


def evaluate_route(method: str, budget: float, episode: int, num_nodes: int) -> tuple[list[int], float]:
    """Route and final Tr(P) of ``offripp evaluate``'s episode (its own runner gives the
    Tr(P); the same loop as its player gives the route)."""
    env_config = LightConfig(num_nodes=num_nodes)
    result = run_episode(EvalTask(method, budget, episode, 0, env_config.to_dict()))
    instance = evaluation_instance(env_config, budget, episode, 0)
    planner = make_planner(method, seed=evaluation_seed(0, episode))
    kwargs = env_config.env_kwargs()
    kwargs.pop("num_nodes"), kwargs.pop("budget_range")
    env = LightIntensityEnv.from_instance(instance, invalid_action="raise",
                                          include_pos_encoding=getattr(planner, "uses_pos_encoding", True), **kwargs)
    obs, _ = env.reset(seed=evaluation_seed(0, episode))
    planner.reset(obs, env)
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(planner.act(obs))
        done = terminated or truncated
    assert math.isclose(info["cov_trace"], result.cov_trace, rel_tol=1e-12)
    return env.route, result.cov_trace


def drive_at_nodes(online: OnlinePlanner, budget: float, episode: int, num_nodes: int,
                   side: float = SIDE) -> tuple[list[int], float]:
    """A perfect robot on a side x side m arena: drives each edge straight, reads the
    instance's field where the simulator measures, reports the node positions."""
    instance = evaluation_instance(LightConfig(num_nodes=num_nodes), budget, episode, 0)
    field = GaussianMixtureField(instance.field_means, instance.field_sigmas)
    decision = online.start(arena=(0.0, 0.0, side, side), start=(0.0, 0.0), destination=(side, side),
                            budget=budget * side, num_nodes=num_nodes, seed=evaluation_seed(0, episode))
    coords = instance.node_coords
    assert np.allclose(online.node_positions() / side, coords, rtol=0, atol=1e-15)
    current, residual, route = 1, 0.0, [1]
    while not decision.done:
        points, residual = place_measurements(coords[current], coords[decision.node], residual, 0.2)
        for point, value in zip(points, field(points)):
            online.observe(point * side, value)
        current = decision.node
        route.append(current)
        decision = online.next_waypoint(coords[current] * side)
        assert decision.snapped_node == current and decision.snap_offset == 0.0
    return route, decision.cov_trace


@pytest.mark.parametrize("method", ["greedy", f"catnipp:{EXPERT}", f"offripp:{ROOT / 'models/offripp/light-expert'}"],
                         ids=["greedy", "catnipp-expert", "offripp-expert-data"])
def test_online_planner_reproduces_evaluate(method: str) -> None:
    expected_route, expected_trace = evaluate_route(method, 8.0, 0, 400)
    route, trace = drive_at_nodes(OnlinePlanner.from_spec(method, seed=evaluation_seed(0, 0), config=SIMULATOR),
                                  8.0, 0, 400)
    assert route == expected_route
    assert len(route) > 10
    assert math.isclose(trace, expected_trace, rel_tol=1e-9)


def test_parity_holds_with_every_reading_used_and_on_the_unit_square() -> None:
    expected_route, expected_trace = evaluate_route("greedy", 6.0, 1, 120)
    config = MissionConfig(alpha=1e-10, reading_policy="all")
    route, trace = drive_at_nodes(OnlinePlanner.from_spec("greedy", config=config), 6.0, 1, 120, side=1.0)
    assert route == expected_route
    assert trace == pytest.approx(expected_trace, rel=1e-12)


def test_arena_maps_lengths_by_one_over_side_and_refuses_non_square() -> None:
    arena = Arena(2.0, -1.0, 5.0, 2.0)
    assert arena.side == 3.0
    assert np.allclose(arena.to_unit([[2.0, -1.0], [5.0, 2.0], [3.5, 0.5]]), [[0, 0], [1, 1], [0.5, 0.5]])
    assert np.allclose(arena.to_metres(arena.to_unit([[4.2, 1.1]])), [[4.2, 1.1]])
    with pytest.raises(DeployError, match="arena: must be square"):
        Arena(0.0, 0.0, 2.0, 1.0)
    with pytest.raises(DeployError, match="arena"):
        Arena(0.0, 0.0, 0.0, 0.0)
    online = OnlinePlanner.from_spec("greedy")
    online.start(arena=(2.0, -1.0, 5.0, 2.0), start=(2.5, -0.5), destination=(4.5, 1.5), budget=21.0, num_nodes=60)
    # 21 m on a 3 m arena is the simulator's budget 7; the start is node 1 at (1/6, 1/6).
    assert online.belief.total_budget == pytest.approx(7.0)
    assert np.allclose(online.belief.graph.coords[:2], [[5 / 6, 5 / 6], [1 / 6, 1 / 6]])


def start_mission(spec: str = "greedy", **config) -> tuple[OnlinePlanner, object]:
    online = OnlinePlanner.from_spec(spec, config=MissionConfig(**config))
    decision = online.start(arena=(0.0, 0.0, SIDE, SIDE), start=(0.1, 0.1), destination=(1.4, 1.4), budget=12.0,
                            num_nodes=80, seed=7, value_range=(10.0, 20.0))
    return online, decision


@pytest.mark.parametrize("position, value, field", [
    ((0.5, 0.5), float("nan"), "value"), ((0.5, 0.5), float("inf"), "value"), ((0.5, 0.5), "bright", "value"),
    ((float("nan"), 0.5), 1.0, "position"), ((0.5, float("-inf")), 1.0, "position"),
    ((1.6, 0.5), 1.0, "position"), ((0.5, -0.01), 1.0, "position"), ((0.5,), 1.0, "position"),
])
def test_bad_readings_are_refused_and_never_reach_the_belief(position, value, field) -> None:
    online, _ = start_mission(reading_policy="all")
    with pytest.raises(DeployError, match=field):
        online.observe(position, value)
    online.next_waypoint(online.position)
    assert online.belief.gp.count == 0
    assert online.readings_received == 0


def test_readings_are_normalised_by_value_range() -> None:
    online, _ = start_mission(reading_policy="all")
    online.observe((0.3, 0.3), 15.0)
    online.observe((0.6, 0.3), 20.0)
    online.next_waypoint((0.6, 0.3))
    assert online.belief.gp.values.tolist() == [0.5, 1.0]
    assert np.allclose(online.belief.gp.points, [[0.2, 0.2], [0.4, 0.2]])


def test_spacing_policy_keeps_one_reading_per_sample_length() -> None:
    # 0.2 units = 0.3 m of path on the 1.5 m arena; readings every 0.1 m along x from (0.1, 0.1).
    online, _ = start_mission()
    for i in range(1, 10):
        online.observe((0.1 + 0.1 * i, 0.1), 12.0)
    online.next_waypoint((1.0, 0.1))
    assert online.readings_received == 9
    assert np.allclose(online.belief.gp.points[:, 0] * SIDE, [0.4, 0.7, 1.0])


def test_budget_is_charged_by_the_reported_path() -> None:
    online, first = start_mission()
    assert first.remaining_budget == 12.0
    # A detour: (0.1, 0.1) -> (0.1, 0.9) -> (0.7, 0.9): 0.8 + 0.6 = 1.4 m.
    online.observe((0.1, 0.9), 12.0)
    decision = online.next_waypoint((0.7, 0.9))
    assert decision.remaining_budget == pytest.approx(12.0 - 1.4, abs=1e-12)
    # The odometer's distance replaces the polyline: 2 m although the straight line is 0.3 m.
    decision = online.next_waypoint((0.7, 1.2), travelled=2.0)
    assert decision.remaining_budget == pytest.approx(12.0 - 3.4, abs=1e-12)
    with pytest.raises(DeployError, match="travelled"):
        online.next_waypoint((0.7, 1.2), travelled=-1.0)


def test_drifted_robot_gets_valid_waypoints_that_keep_the_destination_reachable() -> None:
    online, decision = start_mission()
    rng = np.random.default_rng(3)
    nodes = online.node_positions()
    home = online.belief.graph.to_destination * SIDE
    steps = arrivals = 0
    assert decision.planned and decision.destination_reachable
    while not decision.done:
        target = np.asarray(decision.waypoint)
        # Stops short (10-100% of the way) or drifts up to 4 cm off the waypoint.
        here = online.position
        reached = here + rng.uniform(0.1, 1.0) * (target - here) if steps % 3 == 0 else target
        reached = np.clip(reached + rng.normal(0.0, 0.02, 2), 0.0, SIDE)
        decision = online.next_waypoint(reached)
        # The snapped node is the waypoint if the robot is within 3 cm of it (0.02 units),
        # else the nearest node; the snap offset is its distance.
        offsets = np.hypot(*(nodes - reached).T)
        arrived = np.hypot(*(target - reached)) <= 0.02 * SIDE
        expected = online.decisions[-2].node if arrived else int(np.argmin(offsets))
        assert decision.snapped_node == expected
        assert decision.snap_offset == pytest.approx(offsets[expected], abs=1e-9)
        arrivals += arrived
        if decision.planned:
            # Allowed move: a neighbour of the snapped node, and driving straight there
            # and home on the roadmap fits in the budget left.
            assert decision.node in online.belief.graph.neighbors[decision.snapped_node, 1:]
            straight = np.hypot(*(np.asarray(decision.waypoint) - reached))
            assert straight + home[decision.node] < decision.remaining_budget + 1e-9
        elif not decision.done:
            # No allowed move (a robot that stops short can end up where the budget is
            # tight): the next node on the shortest path home, and the answer says
            # whether that path still fits.
            graph = online.belief.graph
            assert decision.node == graph.shortest_path(decision.snapped_node, 0)[1]
            fits = home[decision.snapped_node] <= decision.remaining_budget - decision.snap_offset + 1e-9
            assert decision.destination_reachable == fits
        steps += 1
        assert steps < 200
    assert decision.waypoint == pytest.approx((1.4, 1.4))
    assert 0 < arrivals < steps  # both rules were exercised


def test_spent_budget_sends_the_robot_home_and_says_the_destination_is_out_of_reach() -> None:
    online, _ = start_mission()
    decision = online.next_waypoint((0.2, 0.2), travelled=11.5)
    graph = online.belief.graph
    assert not decision.planned and not decision.destination_reachable and not decision.done
    assert decision.node == graph.shortest_path(decision.snapped_node, 0)[1]
    assert decision.remaining_budget == pytest.approx(0.5)


def test_arriving_at_the_destination_ends_the_mission() -> None:
    online, _ = start_mission()
    decision = online.next_waypoint((1.4, 1.4))
    assert decision.done and decision.node == 0 and decision.destination_reachable
    assert online.next_waypoint((1.4, 1.4)).done


def test_bad_mission_arguments_name_the_field() -> None:
    online = OnlinePlanner.from_spec("greedy")
    kwargs = dict(arena=(0.0, 0.0, 1.5, 1.5), start=(0.1, 0.1), destination=(1.4, 1.4), budget=12.0, num_nodes=60)
    for change, field in [({"budget": -1.0}, "budget"), ({"budget": float("nan")}, "budget"),
                          ({"budget": 0.5}, "budget"), ({"start": (2.0, 0.1)}, "start"),
                          ({"destination": (1.4, float("nan"))}, "destination"), ({"num_nodes": 0}, "num_nodes"),
                          ({"value_range": (1.0, 1.0)}, "value_range"), ({"arena": (0, 0, 2, 1)}, "arena")]:
        with pytest.raises(DeployError, match=field):
            online.start(**{**kwargs, **change})
    with pytest.raises(RuntimeError, match="start"):
        OnlinePlanner.from_spec("greedy").next_waypoint((0.1, 0.1))


def test_arena_margin_clips_small_drift_at_the_wall() -> None:
    online, _ = start_mission(arena_margin=0.05)
    online.observe((-0.03, 0.5), 12.0)
    assert online.position.tolist() == [0.0, 0.5]
    with pytest.raises(DeployError, match="position"):
        online.observe((-0.06, 0.5), 12.0)


@pytest.mark.parametrize("spec", ["greedy", "random", "raor:iterations=2", f"catnipp:{EXPERT}",
                                  f"catnipp:path={EXPERT},mode=ts,plan_steps=4,num_samples=2",
                                  "offripp.planners.greedy:GreedyPlanner"])
def test_every_planner_kind_plans_a_whole_mission(spec: str) -> None:
    online, decision = start_mission(spec)
    steps = 0
    while not decision.done:
        decision = online.next_waypoint(decision.waypoint)
        steps += 1
        assert steps < 256
    assert decision.destination_reachable and decision.remaining_budget >= 0
    assert decision.cov_trace == 900.0  # no readings: the prior's trace
    timings = (decision.belief_ms, decision.observation_ms, decision.planner_ms)
    assert all(t >= 0 for t in timings) and decision.decision_ms == pytest.approx(sum(timings))


def test_a_robot_parked_next_to_its_waypoint_is_at_it() -> None:
    # A waypoint with another node closer than 3 cm: parked between them, nearer the other
    # node, the robot is still taken to be at its waypoint (no back-and-forth).
    online = OnlinePlanner.from_spec("greedy", config=MissionConfig(reading_policy="all"))
    decision = online.start(arena=(0.0, 0.0, SIDE, SIDE), start=(0.1, 0.1), destination=(1.4, 1.4), budget=12.0,
                            num_nodes=600, seed=7)
    nodes = online.node_positions()
    for _ in range(100):
        target = np.asarray(decision.waypoint)
        gaps = np.hypot(*(nodes - target).T)
        gaps[decision.node] = np.inf
        other = int(np.argmin(gaps))
        if gaps[other] < 0.02 * SIDE:
            break
        online.observe(target, 0.5)  # a reading moves greedy planning on
        decision = online.next_waypoint(target)
    else:
        pytest.skip("no waypoint with a close neighbour on this roadmap")
    parked = target + 0.6 * (nodes[other] - target)  # nearer the other node, within 3 cm of the waypoint
    answer = online.next_waypoint(parked)
    assert answer.snapped_node == decision.node != other
    assert answer.snap_offset == pytest.approx(np.hypot(*(parked - target)))
    # Beyond 3 cm of the waypoint the nearest node counts.
    far = parked + np.array([0.0, 0.05])
    answer = online.next_waypoint(far)
    assert answer.snapped_node == int(np.argmin(np.hypot(*(nodes - far).T)))
