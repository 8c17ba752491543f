"""Network-guided RAOr: the network only chooses which first moves get a route."""

from __future__ import annotations

import numpy as np

from offripp.envs.light.env import LightIntensityEnv
from offripp.envs.light.instance import Instance
from offripp.planners import make_planner
from offripp.planners.raor import RAOrPlanner
from offripp.shipped import resolve_model_path

EXPERT = str(resolve_model_path("expert"))


def _env(seed: int) -> LightIntensityEnv:
    instance = Instance.sample(seed, 80, budget=3.0, start=(0, 0), destination=(1, 1))
    return LightIntensityEnv.from_instance(instance, invalid_action="raise")


def _route(planner, seed: int) -> tuple[list[int], list[np.ndarray]]:
    env = _env(seed)
    obs, _ = env.reset()
    planner.reset(obs, env)
    scores = []
    while True:
        obs, _, terminated, truncated, _ = env.step(planner.act(obs))
        scores.append(planner.last_slot_scores.copy())
        if terminated or truncated:
            return list(env.route), scores


def test_guided_with_every_move_proposed_is_raor_scoring_every_move():
    guided = make_planner(f"guided:path={EXPERT},moves=20,iterations=2", seed=4)
    route, scores = _route(guided, 5)
    other_route, other_scores = _route(RAOrPlanner(iterations=2, seed=4, score_moves=True), 5)
    assert route == other_route
    assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(scores, other_scores))


def test_guided_scores_the_networks_move_and_follows_the_best_route():
    guided = make_planner(f"guided:path={EXPERT},moves=1", seed=0)
    env = _env(2)
    obs, _ = env.reset()
    guided.reset(obs, env)
    for _ in range(5):
        slot = guided.act(obs)
        proposed = int(np.argmax(np.where(obs["action_mask"] > 0, guided.policy.last_action_probs, -1)))
        row = obs["neighbors"][int(obs["current_node"])]
        scores = guided.last_slot_scores
        if row[proposed] not in (0, int(obs["current_node"])):
            assert np.isfinite(scores[proposed])  # the network's move got its route
        assert scores[slot] == np.nanmin(scores)  # the executed move is the best-scored one
        obs, _, terminated, truncated, _ = env.step(slot)
        if terminated or truncated:
            break
    assert guided.stats["decisions"] >= 1
