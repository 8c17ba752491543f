"""RAOr planner: feasibility, determinism, anytime behaviour, scoring equivalences."""

from __future__ import annotations

import time

import numpy as np
import pytest

from offripp.envs.light.env import LightIntensityEnv
from offripp.envs.light.instance import Instance
from offripp.envs.light.measurements import path_measurements
from offripp.planners.base import Planner
from offripp.planners.greedy import GreedyPlanner
from offripp.planners import raor_fill
from offripp.planners.raor import RAOrPlanner, _Scorer, polyline_measurements


def make_env(seed: int, num_nodes: int = 80, budget: float = 3.5) -> LightIntensityEnv:
    inst = Instance.sample(seed, num_nodes, budget=budget, start=(0, 0), destination=(1, 1))
    return LightIntensityEnv.from_instance(inst, invalid_action="raise", include_pos_encoding=False)


class RandomFeasiblePlanner:
    name = "random"

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, obs, env=None) -> None:
        pass

    def act(self, obs) -> int:
        return int(self.rng.choice(np.flatnonzero(obs["action_mask"])))


def run_episode(planner, env) -> tuple[LightIntensityEnv, list[int]]:
    obs, _ = env.reset()
    planner.reset(obs, env)
    while True:
        slot = planner.act(obs)
        assert 0 <= slot < env.k and obs["action_mask"][slot] == 1, "chose a masked slot"
        obs, _, terminated, truncated, _ = env.step(slot)
        assert env.remaining_budget >= 0.0
        if terminated or truncated:
            break
    return env, list(env.route)


def advance(env, steps: int):
    """Reset and take a few greedy steps so the GP is not at its prior."""
    obs, _ = env.reset()
    greedy = GreedyPlanner()
    for _ in range(steps):
        obs, *_ = env.step(greedy.act(obs))
    return obs


def test_protocol_and_arguments():
    planner = RAOrPlanner()
    assert isinstance(planner, Planner) and planner.name == "raor"
    with pytest.raises(ValueError):
        RAOrPlanner(iterations=-1)
    with pytest.raises(ValueError):
        RAOrPlanner(bias="nope")
    env = make_env(3)
    obs, _ = env.reset()
    with pytest.raises(ValueError):
        planner.reset(obs)  # needs the env (the belief)
    with pytest.raises(RuntimeError):
        RAOrPlanner().act(obs)


@pytest.mark.parametrize("seed,num_nodes,budget", [(1, 60, 3.0), (101, 80, 4.0), (201, 100, 3.5),
                                                   (301, 70, 2.0)])
def test_episode_is_feasible_and_reaches_destination(seed, num_nodes, budget):
    env = make_env(seed, num_nodes, budget)
    env, route = run_episode(RAOrPlanner(iterations=3, seed=seed), env)
    assert env.current_node == 0 and route[-1] == 0
    assert 0 not in route[:-1], "passed through the destination before the end"
    assert env.remaining_budget >= 0.0
    # A reasonable planner spends most of its budget collecting information.
    assert env.path_length > 0.8 * budget


def test_deterministic_for_same_seed():
    routes = []
    for _ in range(2):
        env = make_env(11)
        routes.append(run_episode(RAOrPlanner(iterations=3, seed=5), env)[1])
    assert routes[0] == routes[1]
    env = make_env(11)
    other = run_episode(RAOrPlanner(iterations=3, seed=6), env)[1]
    assert other != routes[0]  # overwhelmingly likely on this instance


def test_episode_seed_and_reset_counter():
    env = make_env(21)
    reused = RAOrPlanner(iterations=2, seed=1)
    first = run_episode(reused, env)[1]
    second = run_episode(reused, env)[1]  # reset counter 1: a different episode seed
    fresh = run_episode(RAOrPlanner(iterations=2, seed=1, episode_seed=1), env)[1]
    assert second == fresh
    reused.episode_seed = 0
    assert run_episode(reused, env)[1] == first


def test_more_iterations_never_worse_planned_score_and_cost_more():
    env = make_env(31, 100, 4.0)
    obs = advance(env, 6)
    scores, routes = [], []
    for iterations in (0, 2, 8, 32):
        planner = RAOrPlanner(iterations=iterations, seed=3)
        planner.reset(obs, env)
        planner.act(obs)
        scores.append(planner.last_score)
        routes.append(planner.stats["routes"])
    # Same seed: the first k iterations are identical, so the best can only improve.
    assert all(b <= a + 1e-12 for a, b in zip(scores, scores[1:]))
    assert scores[-1] < scores[0]
    assert all(b > a for a, b in zip(routes, routes[1:]))


def test_more_iterations_not_worse_on_average():
    finals = {1: [], 12: []}
    for seed in (41, 141, 241):
        for iterations in finals:
            env = make_env(seed, 80, 4.0)
            finals[iterations].append(run_episode(RAOrPlanner(iterations=iterations, seed=0), env)[0].cov_trace)
    # Generous slack: final Tr(P) is noisy; the search itself is checked exactly above.
    assert np.mean(finals[12]) <= 1.1 * np.mean(finals[1])


def test_beats_random_feasible_planner():
    raor, rand = [], []
    for seed in (51, 151, 251):
        raor.append(run_episode(RAOrPlanner(iterations=3, seed=0), make_env(seed, 80, 4.0))[0].cov_trace)
        rand.append(run_episode(RandomFeasiblePlanner(seed), make_env(seed, 80, 4.0))[0].cov_trace)
    assert np.mean(raor) < np.mean(rand)


def test_time_limit_caps_decision_time():
    env = make_env(61, 100, 4.0)
    obs, _ = env.reset()
    warm = RAOrPlanner(iterations=1)  # the compiled fill's first call compiles it (seconds on a cold cache)
    warm.reset(obs, env)
    warm.act(obs)
    planner = RAOrPlanner(iterations=100000, time_limit=0.05)
    planner.reset(obs, env)
    start = time.perf_counter()
    planner.act(obs)
    assert time.perf_counter() - start < 2.0


def test_polyline_measurements_match_the_environment_rule():
    rng = np.random.default_rng(0)
    for _ in range(200):
        coords = rng.random((int(rng.integers(2, 12)), 2))
        residual = float(rng.uniform(0.0, 0.2))
        expected, _ = path_measurements(coords, residual, 0.2)
        got = polyline_measurements(coords, residual, 0.2)
        assert got.shape == expected.shape
        np.testing.assert_allclose(got, expected, atol=1e-9)
    assert polyline_measurements(np.zeros((1, 2)), 0.0, 0.2).shape == (0, 2)


def test_fast_scorer_matches_gp_fantasized_variance():
    env = make_env(71, 100, 4.0)
    advance(env, 8)
    target_index = env.num_nodes + np.flatnonzero(env.high_info)
    assert len(target_index) > 0
    fast = _Scorer(env.gp, target_index, fast=True)
    slow = _Scorer(env.gp, target_index, fast=False)
    assert fast.fast and not slow.fast
    rng = np.random.default_rng(1)
    for size in (0, 1, 5, 30):
        points = rng.random((size, 2))
        reference = float(env.gp.fantasized_variance(points, target_index).sum())
        assert fast(points) == pytest.approx(reference, rel=1e-9, abs=1e-9)
        assert slow(points) == pytest.approx(reference, rel=1e-12, abs=1e-12)
    # Bias weights: the single-point Tr(P) drop.
    xy = rng.random((6, 2))
    gains = fast.single_point_gain(xy)
    expected = [fast.base_sum - float(env.gp.fantasized_variance(p[None, :], target_index).sum()) for p in xy]
    np.testing.assert_allclose(gains, expected, rtol=1e-6, atol=1e-8)


def test_planned_route_is_feasible_and_avoids_destination():
    env = make_env(81, 100, 4.0)
    obs = advance(env, 4)
    planner = RAOrPlanner(iterations=6, seed=2)
    planner.reset(obs, env)
    slot = planner.act(obs)
    route = planner.plan
    assert route[0] == env.current_node and route[-1] == 0
    assert planner._length(route) <= env.remaining_budget
    nodes = planner._expand(route)
    assert 0 not in nodes[:-1]
    assert env.graph.neighbors[env.current_node, slot] == nodes[1]
    # Each leg of the expansion is a chain of roadmap edges.
    for a, b in zip(nodes[:-1], nodes[1:]):
        assert b in env.graph.neighbors[a, 1:]


def test_fallback_slot_moves_toward_destination():
    env = make_env(91, 80, 3.0)
    obs, _ = env.reset()
    planner = RAOrPlanner()
    planner.reset(obs, env)
    slot = planner._fallback_slot(obs)
    cur = env.current_node
    assert obs["action_mask"][slot] == 1
    progress = env.graph.edge_lengths[cur] + env.graph.shortest[env.graph.neighbors[cur], 0]
    assert progress[slot] == pytest.approx(np.min(progress[obs["action_mask"] == 1]))


@pytest.mark.parametrize("bias", ["std", "uniform"])
def test_other_biases_and_horizon_run(bias):
    env = make_env(95, 60, 3.0)
    env, route = run_episode(RAOrPlanner(iterations=2, bias=bias, horizon=1.0, seed=1), env)
    assert env.current_node == 0


def test_slot_scores_hold_the_best_scored_route_per_first_move():
    env = make_env(7, num_nodes=80, budget=3.5)
    obs = advance(env, 2)
    planner = RAOrPlanner(iterations=6, seed=3)
    planner.reset(obs, env)
    slot = planner.act(obs)
    scores = planner.last_slot_scores
    mask = obs["action_mask"] > 0
    assert scores.shape == (env.k,)
    assert np.isnan(scores[~mask]).all()  # masked slots are never scored
    # The executed move is the best route's first move, so its entry is the decision's best score,
    # and no other first move had a better route.
    assert scores[slot] == pytest.approx(planner.last_score, rel=0, abs=0)
    assert np.nanmin(scores) == planner.last_score
    # Every finite entry is the score of a route the planner scored whose first move is that slot:
    # recompute it from the cache with the GP's own fantasised variance.
    cur = int(obs["current_node"])
    row = obs["neighbors"][cur]
    for s in np.flatnonzero(np.isfinite(scores)):
        routes = [r for r in planner._cache if planner._leg(r[0], r[1])[1] == row[s]]
        best = min(planner._cache[r] for r in routes)
        assert scores[s] == best
        route = min(routes, key=planner._cache.get)
        points = polyline_measurements(env.graph.coords[planner._expand(list(route))], env.residual,
                                       env.sample_length)
        target = env.num_nodes + np.flatnonzero(env.high_info)
        assert scores[s] == pytest.approx(float(env.gp.fantasized_variance(points, target).sum()), rel=1e-9)


class _NotRecording(RAOrPlanner):
    """RAOr whose scoring records nothing per slot: the planner before the per-slot scores."""

    def _score(self, route):
        key = tuple(route)
        if key not in self._cache:
            coords = self._coords[self._expand(route)]
            points = polyline_measurements(coords, self.env.residual, self.env.sample_length)
            self._cache[key] = self._scorer(points)
        return self._cache[key]


def test_slot_scores_do_not_change_the_routes():
    """Recording the per-slot scores draws nothing: the same seed gives the same route as a
    planner whose scoring records nothing."""
    routes = []
    for planner in (RAOrPlanner(iterations=4, seed=5), _NotRecording(iterations=4, seed=5)):
        env = make_env(11, num_nodes=80, budget=3.0)
        obs, _ = env.reset()
        planner.reset(obs, env)
        while True:
            obs, _, terminated, truncated, _ = env.step(planner.act(obs))
            if terminated or truncated:
                break
        routes.append(list(env.route))
    assert routes[0] == routes[1]


def _episode_trace(engine: str, seed: int, num_nodes: int, budget: float) -> tuple[list[int], list]:
    env = make_env(seed, num_nodes=num_nodes, budget=budget)
    planner = RAOrPlanner(iterations=5, seed=seed, engine=engine)
    obs, _ = env.reset()
    planner.reset(obs, env)
    trace = []
    while True:
        obs, _, terminated, truncated, _ = env.step(planner.act(obs))
        trace.append((planner.last_score, planner.last_slot_scores.copy()))
        if terminated or truncated:
            return list(env.route), trace


@pytest.mark.parametrize("seed,num_nodes,budget", [(0, 80, 3.5), (4, 150, 4.0), (9, 60, 2.5)])
def test_every_engine_gives_the_same_routes_and_scores_bit_for_bit(seed, num_nodes, budget):
    engines = ["reference", "numpy"] + (["compiled"] if raor_fill.COMPILED else [])
    route, trace = _episode_trace("reference", seed, num_nodes, budget)
    for engine in engines[1:]:
        other_route, other_trace = _episode_trace(engine, seed, num_nodes, budget)
        assert other_route == route, engine
        for (score, slots), (other_score, other_slots) in zip(trace, other_trace):
            assert other_score == score and np.array_equal(other_slots, slots, equal_nan=True), engine


@pytest.mark.skipif(not raor_fill.COMPILED, reason="numba is not installed")
def test_compiled_fill_equals_the_numpy_fill_on_random_metrics():
    rng = np.random.default_rng(0)
    for trial in range(200):
        n = int(rng.integers(3, 40))
        points = rng.random((n, 2))
        metric = np.hypot(*(points[:, None, :] - points[None, :, :]).transpose(2, 0, 1))
        if trial % 3 == 0:  # unreachable pairs and exact ties, as the roadmap metric has
            metric[rng.random((n, n)) < 0.1] = np.inf
            np.fill_diagonal(metric, 0.0)
            metric = np.round(metric, 1)
        route = [0, 1] if trial % 2 else [0, 2, 1]
        for a, b in zip(route[:-1], route[1:]):  # a route's own legs are always finite
            metric[a, b] = np.hypot(*(points[a] - points[b]))
        cand = rng.permutation(np.arange(3, n)) if n > 3 else np.empty(0, dtype=np.int64)
        metric_t = np.ascontiguousarray(metric.T)
        total = float(sum(metric[a, b] for a, b in zip(route[:-1], route[1:])))
        budget = total + float(rng.random() * 3.0)
        expected = raor_fill.fill_numpy(metric, metric_t, list(route), cand, total, budget)
        got = raor_fill.fill_compiled(metric, metric_t, list(route), cand, total, budget)
        assert got == expected


def test_engine_and_flag_arguments_are_checked():
    with pytest.raises(ValueError, match="engine"):
        RAOrPlanner(engine="gpu")
    with pytest.raises(ValueError, match="score_moves must be true or false"):
        RAOrPlanner(score_moves="False")  # a spec's "False" is a string, not a bool


def test_score_moves_scores_every_feasible_first_move_and_executes_the_best():
    env = make_env(3, num_nodes=80, budget=3.5)
    obs = advance(env, 2)
    planner = RAOrPlanner(iterations=3, seed=1, score_moves=True)
    planner.reset(obs, env)
    slot = planner.act(obs)
    scores = planner.last_slot_scores
    cur = int(obs["current_node"])
    row = obs["neighbors"][cur]
    mask = obs["action_mask"] > 0
    movable = mask & (row != cur) & (row != 0)
    assert np.isfinite(scores[movable]).all()  # a score for every feasible move
    assert np.isnan(scores[~mask]).all()
    assert scores[slot] == np.nanmin(scores) == planner.last_score
    # Slots that lead to the same neighbour share its score.
    for s in np.flatnonzero(movable):
        assert np.all(scores[(row == row[s]) & mask] == scores[s])
    plain = RAOrPlanner(iterations=3, seed=1)
    plain.reset(obs, env)
    plain.act(obs)
    assert planner.last_score <= plain.last_score  # the same search plus more routes


def test_common_fill_gives_every_move_one_draw_order():
    """With common_fill, the per-move fills of a decision take their candidates in one shared
    order (the bias weights plus one Gumbel draw): for any two moves, the candidates both
    consider come in the same relative order. Without it each fill draws its own."""
    env = make_env(3, num_nodes=80, budget=3.5)
    obs = advance(env, 2)

    def move_orders(common: bool) -> list[list[int]]:
        planner = RAOrPlanner(iterations=0, seed=1, score_moves=True, common_fill=common, engine="numpy")
        planner.reset(obs, env)
        orders: list[list[int]] = []
        fill, score_every_move = planner._fill_route, planner._score_every_move
        inside = []

        def recording(metric, metric_t, route, cand, total, budget):
            if inside:  # only the per-move fills
                orders.append([int(c) for c in cand])
            return fill(metric, metric_t, route, cand, total, budget)

        def per_move(*args):
            inside.append(True)
            try:
                return score_every_move(*args)
            finally:
                inside.clear()

        planner._fill_route, planner._score_every_move = recording, per_move
        planner.act(obs)
        return orders

    shared, fresh = move_orders(True), move_orders(False)
    assert len(shared) >= 3
    assert all(order == shared[0] for order in shared)  # [v, 0] routes: the same candidate list
    assert any(order != fresh[0] for order in fresh[1:])
    with pytest.raises(ValueError, match="needs score_moves"):
        RAOrPlanner(common_fill=True)
    with pytest.raises(ValueError, match="common_fill must be true or false"):
        RAOrPlanner(score_moves=True, common_fill="true")


def test_move_fills_scores_each_move_by_its_best_of_several_fills():
    """move_fills=M: the first of each move's M fills draws what the single fill draws (the
    iterations before it draw the same), so every slot's score is at most the one-fill score,
    each extra fill is one more route per move, and the executed route is the best of all."""
    env = make_env(3, num_nodes=80, budget=3.5)
    obs = advance(env, 2)
    results = {}
    for fills in (1, 4):
        planner = RAOrPlanner(iterations=2, seed=1, score_moves=True, move_fills=fills, engine="numpy")
        planner.reset(obs, env)
        slot = planner.act(obs)
        results[fills] = (slot, planner.last_slot_scores.copy(), planner.stats["routes"], planner.last_score)
    (_, one, routes_one, _), (slot, four, routes_four, best) = results[1], results[4]
    scored = np.isfinite(one)
    assert np.array_equal(np.isfinite(four), scored)
    assert np.all(four[scored] <= one[scored]) and np.any(four[scored] < one[scored])
    assert routes_four > routes_one
    assert four[slot] == np.nanmin(four) == best
    with pytest.raises(ValueError, match="needs score_moves"):
        RAOrPlanner(move_fills=2)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="move_fills"):
            RAOrPlanner(score_moves=True, move_fills=bad)
