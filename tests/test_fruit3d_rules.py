"""The fruit3d step-cost rules and the turn-picture rule (Fruit3DEnv decisions 1 and 2),
checked against hand-computed costs; greedy planning's tie-break; datasets keep the rule
they were collected under. Tiny lattices keep the file to seconds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from offripp.config import FRUIT3D_STEP_COSTS, ConfigError, Fruit3DConfig
from offripp.config import CollectConfig
from offripp.collect import collect
from offripp.data.format import DatasetError, read_manifest, write_manifest
from offripp.data.reader import OfflineDataset
from offripp.envs.fruit3d import ActionGraph, Fruit3DEnv
from offripp.envs.fruit3d.graph import NUM_POSITIONS, STEP_COST_RULES
from offripp.planners import GreedyPlanner, make_planner

# 20 positions on the x axis, 0.1 apart: d(slot i, slot j) = 0.1 |i - j|.
LINE = np.column_stack([np.arange(NUM_POSITIONS) * 0.1, np.zeros(NUM_POSITIONS), np.zeros(NUM_POSITIONS)])
# A 3-step route from (slot 0, yaw 0): turn to yaw 2, move to slot 3 keeping yaw 2, move to
# slot 5 turning to yaw 1 (action-node index = 4 slot + yaw).
ROUTE = [(0, 0), (0, 2), (3, 2), (5, 1)]
# By hand, yaw cost 0.05: turn / straight move 0.3 / move 0.2 with a turn.
HAND_COSTS = {"yaw_change": [0.05, 0.30, 0.25], "graph": [0.05, 0.30, 0.20], "always": [0.05, 0.35, 0.25]}


def test_the_config_and_the_env_know_the_same_rules():
    assert FRUIT3D_STEP_COSTS == STEP_COST_RULES
    with pytest.raises(ConfigError, match="step_cost must be one of"):
        Fruit3DConfig(step_cost="distance").validate()
    with pytest.raises(ValueError, match="step_cost must be one of"):
        Fruit3DEnv(lattice_size=4, step_cost="distance")


@pytest.mark.parametrize("rule", STEP_COST_RULES)
def test_each_cost_rule_on_a_three_step_route(rule):
    graph = ActionGraph(LINE, 0, yaw_cost=0.05, step_cost=rule)
    nodes = [4 * slot + yaw for slot, yaw in ROUTE]
    costs = [graph.cost(a, b) for a, b in zip(nodes, nodes[1:])]
    np.testing.assert_allclose(costs, HAND_COSTS[rule], rtol=1e-12, atol=0)
    # The costs of a whole row: the node itself 0 (the 'always' rule charges every step),
    # its own position's other yaws 0.05, slot 19's yaw 0 1.9 (+0.05 under 'always').
    row = graph.cost_from(0)
    assert row[0] == (0.05 if rule == "always" else 0.0)
    np.testing.assert_allclose(row[1:4], 0.05, rtol=1e-12)
    assert row[4 * 19] == pytest.approx(1.9 + (0.05 if rule == "always" else 0.0), rel=1e-12)
    assert row[4 * 19 + 1] == pytest.approx(1.9 + (0.0 if rule == "graph" else 0.05), rel=1e-12)


def hand_cost(rule: str, positions: np.ndarray, source: int, target: int, yaw_cost: float = 0.05) -> float:
    """The three rules written out for one move (module docstring of envs/fruit3d/graph.py)."""
    (slot_a, yaw_a), (slot_b, yaw_b) = divmod(source, 4), divmod(target, 4)
    distance = float(np.linalg.norm(positions[slot_a] - positions[slot_b]))
    if rule == "always":
        return distance + yaw_cost
    if rule == "graph":
        return (yaw_cost if yaw_a != yaw_b else 0.0) if slot_a == slot_b else distance
    return distance + (yaw_cost if yaw_a != yaw_b else 0.0)


@pytest.mark.parametrize("rule", STEP_COST_RULES)
def test_the_env_charges_its_rule_and_masks_by_it(rule):
    env = Fruit3DEnv(lattice_size=4, budget=1.2, step_cost=rule, invalid_action="raise")
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(40):
        row = env.graph.neighbors[env.current_node]
        costs = np.array([hand_cost(rule, env.graph.positions, env.current_node, int(t)) for t in row])
        expected_mask = (env.remaining_budget - costs >= -1e-12) & (row != env.current_node)
        assert np.array_equal(obs["action_mask"] > 0, expected_mask)
        action = int(rng.choice(np.flatnonzero(obs["action_mask"])))
        before = env.remaining_budget
        obs, _, terminated, truncated, _ = env.step(action)
        assert env.remaining_budget == pytest.approx(max(before - costs[action], 0.0), abs=1e-12)
        if terminated or truncated:
            break
    assert terminated, "the budget should run out within 40 steps"


@pytest.mark.parametrize("turn_measures", [True, False])
def test_a_turn_takes_a_picture_only_when_configured(turn_measures):
    env = Fruit3DEnv(lattice_size=4, budget=2.0, turn_measures=turn_measures, invalid_action="raise")
    obs, info = env.reset(seed=1)
    turn = 1  # row slot 1 = the same position with yaw 1
    assert env.graph.neighbors[env.current_node, turn] == env.current_node + 1
    obs, _, _, _, info = env.step(turn)
    assert info["num_measurements"] == (1 if turn_measures else 0)
    assert (info["cov_trace"] < env.belief.initial_trace) == turn_measures


def test_greedy_tie_break():
    # Every std tied (the prior): 'first' takes the first allowed slot, 'random' any of them,
    # reproducibly for a seed and reseeded on reset.
    env = Fruit3DEnv(lattice_size=4, budget=3.0)
    obs, _ = env.reset(seed=0)
    allowed = np.flatnonzero(obs["action_mask"])
    assert np.all(obs["node_features"][:, -1] == obs["node_features"][0, -1])
    assert GreedyPlanner().act(obs) == allowed[0]
    planner = GreedyPlanner(seed=5, tie_break="random")
    planner.reset(obs)
    picks = [planner.act(obs) for _ in range(30)]
    assert set(picks) <= set(allowed) and len(set(picks)) > 5
    planner.reset(obs)
    assert [planner.act(obs) for _ in range(30)] == picks
    assert make_planner("greedy:tie_break=random", seed=5, task="fruit3d").tie_break == "random"
    with pytest.raises(ValueError, match="tie_break must be one of"):
        GreedyPlanner(tie_break="last")


def _play(planner, env: Fruit3DEnv, seed: int) -> dict:
    obs, info = env.reset(seed=seed)
    planner.reset(obs, env)
    while True:
        obs, _, terminated, truncated, info = env.step(planner.act(obs))
        if terminated or truncated:
            return info


def test_under_the_references_rules_first_slot_greedy_never_measures_and_random_ties_do():
    env = Fruit3DEnv(lattice_size=4, budget=1.0, step_cost="graph", turn_measures=False, invalid_action="raise")
    first = _play(GreedyPlanner(), env, seed=2)
    assert first["num_measurements"] == 0 and first["detection_rate"] == 0.0 and first["path_length"] == 0.0
    random_ties = _play(GreedyPlanner(seed=2, tie_break="random"), env, seed=2)
    assert random_ties["num_measurements"] > 0 and random_ties["path_length"] > 0


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    config = CollectConfig(task="fruit3d", behaviour="greedy", episodes=2, episodes_per_shard=2, workers=1,
                           fruit3d=Fruit3DConfig(lattice_size=6, budget_range=(1.0, 1.5)))
    directory = tmp_path_factory.mktemp("fruit3d-rules")
    collect(config, directory, progress=False)
    return config, directory


def test_old_manifests_keep_todays_rule_and_another_rule_is_refused_on_resume(dataset, tmp_path):
    """A dataset holds one rule: its manifest's (today's for one written before the rules were
    config fields); collecting more of it under another rule is refused."""
    config, directory = dataset
    old = tmp_path / "old"
    old.mkdir()
    for path in directory.iterdir():
        if path.is_file():
            (old / path.name).write_bytes(path.read_bytes())
    manifest = read_manifest(old)
    for key in ("step_cost", "turn_measures"):  # a manifest written before the rules were fields
        del manifest["config"]["fruit3d"][key]
    write_manifest(old, manifest)
    # Replayed under the rule the fields default to, today's, which it was collected under.
    assert next(OfflineDataset(old).iter_episodes()).config == config.fruit3d
    assert collect(config, old, progress=False)["complete"]  # resumes: nothing to do
    with pytest.raises(DatasetError, match="another configuration"):
        collect(config.replace(fruit3d=config.fruit3d.replace(step_cost="graph")), old, progress=False)
    json.loads((old / "manifest.json").read_text())  # still intact after the refusal
