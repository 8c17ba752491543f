import gymnasium as gym
import numpy as np
import pytest

import offripp.envs  # noqa: F401  (registers the Gymnasium id)
from offripp.envs.light import Instance, InstanceError, LightIntensityEnv, PRMGraph

GRID_TH = 0.4


def corner_env(seed=0, num_nodes=40, budget=8.0, **kwargs):
    inst = Instance.sample(seed, num_nodes=num_nodes, budget=budget, start=(0.0, 0.0), destination=(1.0, 1.0))
    return inst, LightIntensityEnv.from_instance(inst, **kwargs)


def independent_trace(ref, inst, route):
    """Tr(P) after driving ``route`` (node ids), from the reference formulas only."""
    grid = ref.grid()
    raw_grid = ref.field(inst.field_means, inst.field_sigmas, grid)
    points = ref.measurements(inst.node_coords[route], 0.2)
    values = ref.field(inst.field_means, inst.field_sigmas, points) / raw_grid.max()
    mean, var = ref.gp(points, values, grid)
    high = mean + np.sqrt(var) >= GRID_TH
    return float(var[high].sum()), points


def allowed_nodes(env, obs):
    nbrs = obs["neighbors"][obs["current_node"]]
    return [int(nbrs[s]) for s in np.flatnonzero(obs["action_mask"])]


def step_to(env, node):
    return env.step(env.graph.slot_of(env.current_node, node))


def test_initial_state(ref):
    inst, env = corner_env(1)
    obs, info = env.reset()
    assert info["cov_trace"] == 900.0 and env.cov_trace == 900.0
    assert obs["current_node"] == 1
    np.testing.assert_array_equal(obs["node_features"][:, :2], inst.node_coords.astype(np.float32))
    np.testing.assert_array_equal(obs["node_features"][:, 2], 0.0)
    np.testing.assert_array_equal(obs["node_features"][:, 3], 1.0)
    sp = ref.floyd_warshall(inst.node_coords, env.graph.neighbors)
    expected = (inst.budget - sp[1] - sp[:, 0]) / 10.0
    np.testing.assert_allclose(obs["budget_feature"][:, 0], expected, rtol=0, atol=1e-5)
    assert obs["action_mask"][0] == 0
    assert info["remaining_budget"] == inst.budget
    assert info["num_measurements"] == 0 and info["success"] is False
    np.testing.assert_array_equal(obs["pos_encoding"], env.graph.positional_encoding.astype(np.float32))
    assert obs["pos_encoding"].shape == (42, 32)
    assert env.observation_space.contains(obs)


def test_first_step_reward_is_relative_trace_drop(ref):
    inst, env = corner_env(2)
    obs, _ = env.reset()
    nbrs = obs["neighbors"][1]
    slots = [s for s in np.flatnonzero(obs["action_mask"]) if nbrs[s] != 0]
    slot = max(slots, key=lambda s: env.graph.edge_lengths[1, s])
    node = int(nbrs[slot])
    assert env.graph.edge_lengths[1, slot] > 0.2  # at least one measurement on the way
    _, reward, terminated, truncated, info = env.step(slot)
    t_new, points = independent_trace(ref, inst, [1, node])
    assert len(points) >= 1 and info["num_measurements"] == len(points)
    assert t_new < 900
    assert info["cov_trace"] == pytest.approx(t_new, abs=1e-7)
    assert reward == pytest.approx((900.0 - t_new) / 900.0, abs=1e-10)
    assert not terminated and not truncated


def test_route_to_destination_rewards_and_terminal_term(ref):
    inst, env = corner_env(3)
    env.reset()
    path = env.graph.shortest_path(1, 0)
    assert len(path) >= 3
    t_prev = 900.0
    for i, node in enumerate(path[1:], start=2):
        _, reward, terminated, truncated, info = step_to(env, node)
        t_new, _ = independent_trace(ref, inst, path[:i])
        assert info["cov_trace"] == pytest.approx(t_new, abs=1e-7)
        info_term = (t_prev - t_new) / t_prev if t_new < t_prev else 0.0
        if node == 0:
            assert reward == pytest.approx(info_term - t_new / 900.0, abs=1e-9)
            assert terminated and not truncated and info["success"] is True
        else:
            assert reward == pytest.approx(info_term, abs=1e-9)
            assert not terminated
        t_prev = t_new
    with pytest.raises(RuntimeError):
        env.step(1)


def find_mutual_pair(env, obs):
    g = env.graph
    for a in allowed_nodes(env, obs):
        if a in (0, 1):
            continue
        for b in g.neighbors[a, 1:]:
            if b not in (0, 1) and a in g.neighbors[b, 1:]:
                return a, int(b)
    raise AssertionError("no mutual pair found")


def test_revisit_penalty_for_stepping_back():
    _, env = corner_env(4, budget=20.0)
    obs, _ = env.reset()
    a, b = find_mutual_pair(env, obs)
    step_to(env, a)
    step_to(env, b)
    _, reward, *_ = step_to(env, a)  # back to the node just left
    assert reward == -0.1
    _, reward, *_ = step_to(env, b)  # and again
    assert reward == -0.1


def test_start_node_is_not_in_the_visit_list():
    _, env = corner_env(5, budget=20.0)
    obs, _ = env.reset()
    a = next(n for n in allowed_nodes(env, obs) if n != 0 and 1 in env.graph.neighbors[n, 1:])
    step_to(env, a)
    _, reward, *_ = step_to(env, 1)  # reference rule: no penalty for returning to the start
    assert reward >= 0.0


def random_episode(env, seed, ref, rng):
    obs, info = env.reset(seed=seed)
    g = env.graph
    sp = ref.floyd_warshall(g.coords, g.neighbors)
    np.testing.assert_allclose(g.shortest, sp, rtol=0, atol=1e-10)
    assert sp[1, 0] < env.total_budget
    visited, route, total = [], [1], 0.0
    t_prev = info["cov_trace"]
    assert t_prev == 900.0
    while True:
        cur, remaining = obs["current_node"], info["remaining_budget"]
        mask = obs["action_mask"]
        assert mask[0] == 0 and mask.dtype == np.int8
        nbrs = g.neighbors[cur]
        for s in range(1, env.k):
            feasible = remaining - sp[cur, nbrs[s]] - sp[nbrs[s], 0] > 0
            assert bool(mask[s]) == feasible, (cur, s)
        np.testing.assert_allclose(obs["budget_feature"][:, 0], (remaining - sp[cur] - sp[:, 0]) / 10, atol=1e-5)
        assert mask.any(), "a non-terminal state must have a feasible move"
        slot = int(rng.choice(np.flatnonzero(mask)))
        node = int(nbrs[slot])
        length = float(np.hypot(*(g.coords[node] - g.coords[cur])))
        obs, reward, terminated, truncated, info = env.step(slot)
        total += length
        route.append(node)
        assert info["remaining_budget"] >= 0.0
        assert info["remaining_budget"] == pytest.approx(remaining - length, abs=1e-12)
        assert remaining - length >= sp[node, 0] - 1e-9 and sp[node, 0] < 1000  # still reachable
        assert info["path_length"] == pytest.approx(total, abs=1e-12)
        assert total <= env.total_budget + 1e-9
        t_new = info["cov_trace"]
        expected = -0.1 if node in visited[-2:] else max(0.0, (t_prev - t_new) / t_prev)
        if node == 0:
            expected -= t_new / 900.0
        assert reward == pytest.approx(expected, abs=1e-12)
        visited.append(node)
        t_prev = t_new
        assert terminated == (node == 0) and info["success"] == (node == 0)
        if terminated or truncated:
            break
    assert env.route == route
    np.testing.assert_allclose(env.measurement_points, ref.measurements(g.coords[route]), rtol=0, atol=1e-9)
    return terminated, truncated


def test_random_masked_episodes_respect_budget_and_masks(ref):
    env = LightIntensityEnv(num_nodes=40)
    rng = np.random.RandomState(0)
    outcomes = [random_episode(env, seed, ref, rng) for seed in range(12)]
    assert sum(t for t, _ in outcomes) >= 1  # most random episodes do reach the destination


def test_random_episodes_with_tight_budget(ref):
    env = LightIntensityEnv(num_nodes=30, budget_range=(1.5, 2.0), destination=(0.9, 0.9), start=(0.1, 0.1))
    rng = np.random.RandomState(1)
    for seed in range(8):
        terminated, _ = random_episode(env, 100 + seed, ref, rng)
        assert terminated  # a tight budget forces the robot to the destination


def test_final_trace_matches_independent_computation(ref):
    env = LightIntensityEnv(num_nodes=40)
    rng = np.random.RandomState(2)
    random_episode(env, 7, ref, rng)
    t, points = independent_trace(ref, env.instance, env.route)
    assert env.cov_trace == pytest.approx(t, abs=1e-7)
    assert env.gp.count == len(points)


def run(env, seed, policy_seed, steps=40):
    rng = np.random.RandomState(policy_seed)
    obs, info = env.reset(seed=seed)
    log = [(obs, None, None, None, info)]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(int(rng.choice(np.flatnonzero(obs["action_mask"]))))
        log.append((obs, reward, terminated, truncated, info))
        if terminated or truncated:
            break
    return log


@pytest.mark.parametrize("noise", [0.0, 1e-3])
def test_seeded_runs_are_bit_identical(noise):
    a = run(LightIntensityEnv(num_nodes=40, measurement_noise_std=noise), 123, 9)
    b = run(LightIntensityEnv(num_nodes=40, measurement_noise_std=noise), 123, 9)
    assert len(a) == len(b) and len(a) > 2
    for (oa, ra, ta, ua, ia), (ob, rb, tb, ub, ib) in zip(a, b):
        assert oa.keys() == ob.keys()
        for key in oa:
            np.testing.assert_array_equal(oa[key], ob[key])
        assert (ra, ta, ua) == (rb, tb, ub)
        assert ia.keys() == ib.keys()
        for key in ia:
            np.testing.assert_array_equal(ia[key], ib[key])


def test_reset_seed_draws_different_instances():
    env = LightIntensityEnv(num_nodes=40)
    env.reset(seed=1)
    first = env.instance
    env.reset(seed=2)
    second = env.instance
    assert not np.array_equal(first.node_coords, second.node_coords)
    assert not np.array_equal(first.field_means, second.field_means)
    env.reset(seed=1)
    np.testing.assert_array_equal(env.instance.node_coords, first.node_coords)
    assert env.instance.budget == first.budget
    env.reset()  # unseeded reset continues the RNG stream: a new instance
    assert not np.array_equal(env.instance.node_coords, first.node_coords)


def test_gym_make():
    env = gym.make("offripp/LightIntensity-v0", num_nodes=40)
    obs, info = env.reset(seed=0)
    assert obs["node_features"].shape == (42, 4)
    assert obs["neighbors"].shape == (42, 20)
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = env.step(int(np.flatnonzero(obs["action_mask"])[0]))
    assert np.isfinite(reward)
    env.close()


def test_truncation_at_max_steps():
    _, env = corner_env(6, budget=20.0, max_steps=2)
    obs, _ = env.reset()
    for i in range(2):
        node = next(n for n in allowed_nodes(env, obs) if n != 0)
        obs, reward, terminated, truncated, info = step_to(env, node)
        assert not terminated
        assert truncated == (i == 1)
    assert info["success"] is False and info["steps"] == 2
    with pytest.raises(RuntimeError):
        env.step(int(np.flatnonzero(obs["action_mask"])[0]))
    obs, info = env.reset()  # a fresh episode works again
    assert info["steps"] == 0


def test_invalid_action_raise():
    _, env = corner_env(7, invalid_action="raise")
    obs, _ = env.reset()
    for bad in (0, -1, env.k, 99):
        with pytest.raises(ValueError, match="masked"):
            env.step(bad)
    assert env.current_node == 1 and env.steps == 0


def test_invalid_action_penalize():
    _, env = corner_env(8, max_steps=3)
    obs, info0 = env.reset()
    obs, reward, terminated, truncated, info = env.step(0)
    assert info["invalid_action"] is True
    assert reward == -1.0 and not terminated and not truncated
    assert obs["current_node"] == 1 and env.current_node == 1
    assert info["remaining_budget"] == info0["remaining_budget"]
    assert info["num_measurements"] == 0 and info["cov_trace"] == 900.0
    ok = int(np.flatnonzero(obs["action_mask"])[0])
    _, _, _, _, info = env.step(ok)
    assert info["invalid_action"] is False
    _, _, terminated, truncated, info = env.step(0)  # invalid steps count toward max_steps
    assert truncated and info["invalid_action"] is True


def test_from_instance_reproduces_graph_and_field():
    inst, env = corner_env(9)
    env.reset(seed=1)
    expected = PRMGraph(inst.node_coords, 20)
    np.testing.assert_array_equal(env.graph.coords, inst.node_coords)
    np.testing.assert_array_equal(env.graph.neighbors, expected.neighbors)
    np.testing.assert_array_equal(env.graph.shortest, expected.shortest)
    np.testing.assert_array_equal(env.instance.field_means, inst.field_means)
    assert env.total_budget == inst.budget
    neighbors = env.graph.neighbors.copy()
    env.reset(seed=2)  # the seed does not change a fixed instance
    np.testing.assert_array_equal(env.graph.neighbors, neighbors)
    # options={"instance": ...} plays a given instance in a random-instance env
    other = LightIntensityEnv(num_nodes=40)
    obs, _ = other.reset(options={"instance": inst})
    np.testing.assert_array_equal(obs["neighbors"], neighbors)
    wrong = Instance.sample(1, num_nodes=30)
    with pytest.raises(InstanceError, match="nodes"):
        other.reset(options={"instance": wrong})


def test_budget_too_small_raises():
    inst = Instance.sample(10, num_nodes=40, budget=1.0, start=(0.0, 0.0), destination=(1.0, 1.0))
    env = LightIntensityEnv.from_instance(inst)
    with pytest.raises(InstanceError, match="too small") as err:
        env.reset()
    assert isinstance(err.value, ValueError)
    assert "shortest path" in str(err.value)


def test_unreachable_destination_raises():
    rng = np.random.RandomState(4)
    a, b = 0.05 + 0.1 * rng.rand(6, 2), 0.85 + 0.1 * rng.rand(6, 2)
    coords = np.vstack([a[:1], b[:1], a[1:], b[1:]])
    inst = Instance(coords, [[0.5, 0.5]], [[0.01, 0.01]], 50.0)
    with pytest.raises(InstanceError):
        LightIntensityEnv.from_instance(inst, k=4).reset()


@pytest.mark.parametrize("kwargs", [dict(budget=0.0), dict(budget=-3.0), dict(budget_range=(0.0, 5.0)),
                                    dict(budget_range=(5.0, 4.0)), dict(k=50), dict(max_steps=0),
                                    dict(sample_length=0.0), dict(invalid_action="ignore")])
def test_bad_constructor_arguments_raise(kwargs):
    with pytest.raises(ValueError):
        LightIntensityEnv(num_nodes=30, **kwargs)


def test_step_before_reset_raises():
    with pytest.raises(RuntimeError):
        LightIntensityEnv(num_nodes=30).step(1)
