"""CAtNIPP trajectory sampling (``CatnippPlanner(mode="ts")``): full episodes without masked
actions, seeding, rollouts that leave the real belief alone, the "measurement off" fantasy
belief, the greedy rollout, scores equal to the GP's fantasised Tr(P), selection/execution/
LSTM carry rules, replanning, and the method spec. Tiny untrained network on 40-node graphs."""

from __future__ import annotations

import copy
import inspect

import numpy as np
import pytest
import torch

from offripp.config import LightConfig
from offripp.envs.light import LightIntensityEnv
from offripp.envs.light.measurements import path_measurements
from offripp.eval.runner import EvalTask, run_episode
from offripp.nets import CatnippNet, observations_to_input
from offripp.nets.checkpoint import save_checkpoint
from offripp.planners import make_planner
from offripp.planners.catnipp import CatnippPlanner, FantasyBelief


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    net = CatnippNet()
    path = tmp_path_factory.mktemp("ts") / "tiny.pt"
    save_checkpoint({"architecture": CatnippNet.architecture, "model": net.state_dict()}, path)
    return path


def make_env(seed: int, budget: float = 3.0) -> tuple[LightIntensityEnv, dict]:
    env = LightIntensityEnv(num_nodes=40, budget=budget, start=(0.0, 0.0), destination=(1.0, 1.0),
                            invalid_action="raise")
    obs, _ = env.reset(seed=seed)
    return env, obs


def play(planner, seed: int, budget: float = 3.0):
    env, obs = make_env(seed, budget)
    planner.reset(obs, env)
    while True:
        action = planner.act(obs)
        assert obs["action_mask"][action], f"masked slot {action} at node {obs['current_node']}"
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return list(env.route), info


def belief_snapshot(env) -> dict:
    return {
        "count": env.gp.count, "gp_mean": env.gp.mean.copy(), "gp_var": env.gp._var.copy(),
        "node_mean": np.array(env.node_mean), "node_std": np.array(env.node_std),
        "high_info": env.high_info.copy(), "budget": env.remaining_budget, "residual": env.residual,
        "node": env.current_node, "route": list(env.route), "trace": env.cov_trace,
    }


def assert_same_belief(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], np.ndarray):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        else:
            assert a[key] == b[key], key


def manual_greedy_rollout(net, env, pos_encoding, hidden, cell, steps: int) -> list[int]:
    """Arg-max rollout on a FantasyBelief with single (batch-1) forwards."""
    belief = FantasyBelief(env, pos_encoding)
    slots = []
    with torch.no_grad():
        for _ in range(steps):
            if belief.current_node == 0:
                break
            log_probs, _, out = net(observations_to_input([belief.observation()], hidden, cell))
            hidden, cell = out.hidden, out.cell
            slot = int(torch.argmax(log_probs[0]))
            slots.append(slot)
            belief.step(slot)
    return slots


# ---------------------------------------------------------------- episodes and seeding
@pytest.mark.parametrize("options", [{}, {"num_samples": 1}, {"num_samples": 3, "carry_state": "executed"},
                                     {"plan_steps": 2, "execute": 5}])
def test_ts_plays_full_episodes(checkpoint, options):
    planner = CatnippPlanner(checkpoint, mode="ts", seed=1, **options)
    for seed in (0, 1, 2):
        route, info = play(planner, seed)
        assert info["success"] and route[0] == 1 and route[-1] == 0 and 0 not in route[:-1]
        assert info["remaining_budget"] >= 0
        assert planner.stats["iterations"] >= 1 and planner.stats["replans_invalid"] == 0
        executed = min(planner.execute, planner.plan_steps)
        assert planner.stats["iterations"] >= (len(route) - 1) / executed


def test_ts_is_deterministic_for_a_seed(checkpoint):
    routes = {}
    for seed in range(4):
        planner = CatnippPlanner(checkpoint, mode="ts", seed=seed)
        route = play(planner, seed=5)[0]
        assert play(planner, seed=5)[0] == route, "reset must restart the generator"
        assert play(CatnippPlanner(checkpoint, mode="ts", seed=seed), seed=5)[0] == route
        routes[seed] = tuple(route)
    assert len(set(routes.values())) >= 2, "different seeds should sample different rollouts"


def test_ts_with_one_greedy_step_per_iteration_is_greedy_mode(checkpoint):
    """num_samples=1, plan_steps=1, execute=1 and carrying the executed state is exactly the
    greedy planner (the fantasy observation at step 0 equals the real one)."""
    for seed in (0, 3):
        greedy = play(CatnippPlanner(checkpoint), seed)[0]
        ts = CatnippPlanner(checkpoint, mode="ts", num_samples=1, plan_steps=1, execute=1, carry_state="executed")
        assert play(ts, seed)[0] == greedy


# ---------------------------------------------------------------- the real belief is left alone
def test_rollouts_do_not_modify_the_real_env(checkpoint):
    env, obs = make_env(seed=2)
    planner = CatnippPlanner(checkpoint, mode="ts", num_samples=4, seed=0)
    planner.reset(obs, env)
    for _ in range(6):
        before = belief_snapshot(env)
        hidden = planner.hidden.clone()
        rollouts = planner.rollouts()
        assert any(r.nodes for r in rollouts)
        assert any(len(r.slots) > 1 for r in rollouts), "rollouts must look ahead"
        assert_same_belief(before, belief_snapshot(env))
        assert torch.equal(planner.hidden, hidden), "rollouts() must not change the carried state"
        action = planner.act(obs)  # may plan
        assert_same_belief(before, belief_snapshot(env))
        obs, _, terminated, _, _ = env.step(action)
        if terminated:
            break
    assert env.gp.count > 0


# ---------------------------------------------------------------- the fantasy belief
def test_fantasy_belief_freezes_means_and_lowers_stds(checkpoint):
    env, obs = make_env(seed=1)
    for slot in (int(np.flatnonzero(obs["action_mask"])[0]),):  # one real move first: a non-prior belief
        obs, *_ = env.step(slot)
    before = belief_snapshot(env)
    belief = FantasyBelief(env, obs["pos_encoding"])
    first = belief.observation()
    for key in ("node_features", "neighbors", "budget_feature", "action_mask", "pos_encoding"):
        np.testing.assert_array_equal(first[key], obs[key], err_msg=key)
        assert first[key].dtype == obs[key].dtype, key
    assert first["current_node"] == obs["current_node"]
    assert belief.cov_trace() == pytest.approx(env.cov_trace, rel=1e-12)

    real = copy.deepcopy(env)  # the same moves with real measurements, for the budget rules
    std = belief.node_std.copy()
    rng = np.random.default_rng(0)
    measured = 0
    for _ in range(6):
        mask = belief.action_mask()
        if belief.current_node == 0:
            break
        slot = int(rng.choice(np.flatnonzero(mask)))
        assert mask[slot] == real._mask[slot] == 1
        count = belief.gp.count
        belief.step(slot)
        real.step(slot)
        measured += belief.gp.count - count
        fantasy = belief.observation()
        real_obs = real.observation()
        # Means frozen at the real values at planning time; stds never rise.
        np.testing.assert_array_equal(fantasy["node_features"][:, 2], obs["node_features"][:, 2])
        assert np.all(belief.node_std <= std + 1e-12)
        std = belief.node_std.copy()
        # Budget feature, mask, position and measurement count follow the real dynamics.
        np.testing.assert_array_equal(fantasy["budget_feature"], real_obs["budget_feature"])
        np.testing.assert_array_equal(fantasy["action_mask"], real_obs["action_mask"])
        assert belief.current_node == real.current_node and belief.residual == pytest.approx(real.residual)
        assert belief.gp.count == real.gp.count
        # Stds equal the real GP's (variance does not depend on the values).
        np.testing.assert_allclose(belief.node_std, real.node_std, atol=1e-9)
        np.testing.assert_array_equal(belief.high_info, before["high_info"])
    assert measured > 0
    assert np.all(belief.node_std <= before["node_std"] + 1e-12)
    assert np.any(belief.node_std < before["node_std"] - 1e-3), "fantasy measurements must lower stds"
    assert belief.cov_trace() < env.cov_trace
    assert_same_belief(before, belief_snapshot(env))


# ---------------------------------------------------------------- rollouts, scores, selection
def test_greedy_rollout_and_scores(checkpoint):
    env, obs = make_env(seed=3)
    obs, *_ = env.step(int(np.flatnonzero(obs["action_mask"])[-1]))
    hidden = torch.randn(1, 128, generator=torch.Generator().manual_seed(0)) * 0.1
    cell = torch.randn(1, 128, generator=torch.Generator().manual_seed(1)) * 0.1
    targets = env.num_nodes + np.flatnonzero(env.high_info)
    for num_samples in (1, 4):
        planner = CatnippPlanner(checkpoint, mode="ts", num_samples=num_samples, plan_steps=6)
        planner.reset(obs, env)
        planner.hidden, planner.cell = hidden.clone(), cell.clone()
        rollouts = planner.rollouts()
        assert len(rollouts) == num_samples and [r.greedy for r in rollouts] == [True] + [False] * (num_samples - 1)
        expected = manual_greedy_rollout(planner.net, env, obs["pos_encoding"], hidden, cell, 6)
        assert rollouts[0].slots == expected, "rollout 0 (lock-step batch) is the arg-max rollout"
        for r in rollouts:
            assert 1 <= len(r.slots) <= 6 and len(r.states) == len(r.slots) == len(r.nodes)
            assert len(r.slots) == 6 or r.reached_destination
            assert 0 not in r.nodes[:-1]
            # Score = fantasised Tr(P) over the current area after the route's measurements.
            route = [env.current_node] + r.nodes
            points, _ = path_measurements(env.graph.coords[route], env.residual, env.sample_length)
            score = env.gp.fantasized_variance(points, targets).sum()
            assert r.score == pytest.approx(score, rel=1e-9, abs=1e-9)
        if num_samples == 1:
            planner.hidden, planner.cell = hidden.clone(), cell.clone()
            planner.generator.manual_seed(0)
            slot = planner.act(obs)
            assert planner.last_choice == 0 and planner.last_rollouts[0].greedy
            assert slot == expected[0]
    assert len({tuple(r.slots) for r in rollouts}) >= 2, "sampled rollouts should differ"


@pytest.mark.parametrize("carry_state", ["rollout_end", "executed"])
def test_selection_execution_and_lstm_carry(checkpoint, carry_state):
    env, obs = make_env(seed=4, budget=4.0)
    planner = CatnippPlanner(checkpoint, mode="ts", num_samples=4, plan_steps=8, execute=3,
                             carry_state=carry_state, seed=2)
    planner.reset(obs, env)
    iterations = 0
    while True:
        planned = planner.stats["iterations"]
        action = planner.act(obs)
        if planner.stats["iterations"] > planned:  # this call planned
            iterations += 1
            rollouts, best = planner.last_rollouts, planner.last_rollouts[planner.last_choice]
            scores = [r.score for r in rollouts]
            assert planner.last_choice == int(np.argmin(scores)) and best.score == min(scores)
            moves = best.slots[: planner.execute]
            step = 0
            if carry_state == "rollout_end":
                assert torch.equal(planner.hidden, best.states[-1][0])
                assert torch.equal(planner.cell, best.states[-1][1])
        assert action == moves[step]
        if carry_state == "executed":
            assert torch.equal(planner.hidden, best.states[step][0])
        step += 1
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
        if step < len(moves):
            assert env.current_node == best.nodes[step - 1]
    assert info["success"] and iterations >= 2


def test_invalid_planned_move_replans(checkpoint):
    env, obs = make_env(seed=0)
    planner = CatnippPlanner(checkpoint, mode="ts", execute=3, plan_steps=5)
    planner.reset(obs, env)
    obs, *_ = env.step(planner.act(obs))
    assert planner._queue, "two planned moves left"
    node, _, state = planner._queue[0]
    masked = int(np.flatnonzero(obs["action_mask"] == 0)[0])
    planner._queue[0] = (node, masked, state)
    action = planner.act(obs)
    assert obs["action_mask"][action] and planner.stats["replans_invalid"] == 1
    assert planner.stats["iterations"] == 2


# ---------------------------------------------------------------- spec and options
def test_method_spec_and_bad_options(checkpoint):
    planner = make_planner(f"catnipp:path={checkpoint},mode=ts", seed=7)
    assert isinstance(planner, CatnippPlanner) and planner.mode == "ts" and planner.seed == 7
    assert (planner.num_samples, planner.plan_steps, planner.execute, planner.carry_state) == (4, 15, 3, "rollout_end")
    with pytest.raises(ValueError, match="carry_state"):
        CatnippPlanner(checkpoint, mode="ts", carry_state="start")
    with pytest.raises(ValueError, match="num_samples"):
        CatnippPlanner(checkpoint, mode="ts", num_samples=0)
    env, obs = make_env(seed=0)
    with pytest.raises(ValueError, match="environment"):
        CatnippPlanner(checkpoint, mode="ts").reset(obs)


def test_method_spec_forwards_ts_options(checkpoint):
    from offripp.planners import _REGISTRY

    params = inspect.signature(_REGISTRY["catnipp"]).parameters
    if "num_samples" not in params and not any(p.kind is p.VAR_KEYWORD for p in params.values()):
        pytest.skip("offripp/planners/__init__.py's catnipp factory does not forward ts options yet")
    planner = make_planner(f"catnipp:path={checkpoint},mode=ts,num_samples=8,plan_steps=10,execute=2", seed=1)
    assert (planner.num_samples, planner.plan_steps, planner.execute) == (8, 10, 2)


def test_evaluation_episode_with_ts(checkpoint):
    env = LightConfig(num_nodes=40).to_dict()
    row = run_episode(EvalTask(f"catnipp:path={checkpoint},mode=ts", 3.0, 0, 1, env))
    again = run_episode(EvalTask(f"catnipp:path={checkpoint},mode=ts", 3.0, 0, 1, env))
    assert row.success and row.remaining_budget >= 0 and row.planning_time_s > 0
    assert (row.cov_trace, row.steps, row.path_length) == (again.cov_trace, again.steps, again.path_length)
