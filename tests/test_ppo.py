"""Online PPO: hand-computed advantages, the rollout, exact resume, log truncation, run-folder
guards, snapshots and divergence handling. Tiny configs (graphs of 32-42 nodes, 8 episodes a
round) keep the whole file to a few seconds of CPU."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import offripp.algos.ppo as ppo
from _helpers import assert_float32_close  # tests/ is on sys.path under pytest
from offripp.algos.ppo import (LOG_COLUMNS, Episode, PPOConfig, TrainingDiverged, advantages_and_returns,
                               batch_input, ppo_preset, ppo_update, round_generators, rollout_round, train_ppo)
from offripp.config import ConfigError
from offripp.envs.light import LightIntensityEnv
from offripp.nets import CatnippNet, observations_to_input
from offripp.nets.checkpoint import load_checkpoint

TIMING_COLUMNS = {"rollout_s", "update_s", "wall_s"}


def tiny(**changes) -> PPOConfig:
    return ppo_preset("quick").replace(total_episodes=16, episodes_per_round=8, nodes_range=(30, 40),
                                       batch_size=32, epochs=1, snapshot_every=8).replace(**changes)


# A little more than the minimum: two epochs of shuffled minibatches, so the resume test also
# covers the per-round generator of the update.
RUN_CONFIG = tiny(epochs=2, minibatch_size=16)


def read_log(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def without_timing(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in rows]


def model_state(path: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path)["model"]


def same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[key], b[key]) for key in a)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> SimpleNamespace:
    """Two rounds straight; one round, a copy of that state, then a resumed second round."""
    root = tmp_path_factory.mktemp("ppo")
    straight, resumed, after_one = root / "straight", root / "resumed", root / "after_one"
    train_ppo(RUN_CONFIG, straight, progress=False)
    train_ppo(RUN_CONFIG, resumed, progress=False, max_rounds=1)
    shutil.copytree(resumed, after_one)
    # The config argument is ignored on resume (config.json is the truth): pass a wrong one.
    train_ppo(PPOConfig(), resumed, resume=True, progress=False)
    return SimpleNamespace(straight=straight, resumed=resumed, after_one=after_one)


def fresh_copy(source: Path, tmp_path: Path) -> Path:
    target = tmp_path / "run"
    shutil.copytree(source, target)
    return target


# ---------------------------------------------------------------- advantages by hand
def make_episode(rewards, values, next_values) -> Episode:
    t = len(rewards)
    zeros = torch.zeros(t)
    return Episode(node_features=torch.zeros(t, 3, 4), budget_feature=torch.zeros(t, 3, 1),
                   pos_encoding=torch.zeros(3, 32), current=zeros.long(), neighbor_slots=torch.zeros(t, 2).long(),
                   action_mask=torch.ones(t, 2, dtype=torch.bool), hidden=torch.zeros(t, 4),
                   cell=torch.zeros(t, 4), action=zeros.long(), logp=zeros,
                   value=torch.tensor(values), reward=torch.tensor(rewards), next_value=torch.tensor(next_values))


REWARDS, VALUES = [1.0, 2.0, 3.0], [0.5, 1.0, 1.5]
TERMINAL = make_episode(REWARDS, VALUES, [1.0, 1.5, 0.0])
TRUNCATED = make_episode(REWARDS, VALUES, [1.0, 1.5, 2.0])  # V(s_T) = 2 bootstraps

# (episode, gamma) -> (one-step TD advantages, value targets = return-to-go (+ bootstrap))
HAND = {
    ("terminal", 1.0): ([1.5, 2.5, 1.5], [6.0, 5.0, 3.0]),
    ("terminal", 0.9): ([1.4, 2.35, 1.5], [5.23, 4.7, 3.0]),
    ("truncated", 1.0): ([1.5, 2.5, 3.5], [8.0, 7.0, 5.0]),
    ("truncated", 0.9): ([1.4, 2.35, 3.3], [6.688, 6.32, 4.8]),
}
EPISODES = {"terminal": TERMINAL, "truncated": TRUNCATED}


def close(a: torch.Tensor, b) -> None:
    torch.testing.assert_close(a, torch.tensor(b, dtype=a.dtype), atol=1e-5, rtol=0)


@pytest.mark.parametrize("kind, gamma", list(HAND))
def test_reference_advantages_by_hand(kind, gamma):
    advantages, targets = advantages_and_returns(EPISODES[kind], gamma, None)
    close(advantages, HAND[kind, gamma][0])
    close(targets, HAND[kind, gamma][1])


@pytest.mark.parametrize("kind, gamma", list(HAND))
def test_gae_limits(kind, gamma):
    deltas, returns = HAND[kind, gamma]
    # lambda = 0: one-step TD; the target is r + gamma V(s').
    advantages, targets = advantages_and_returns(EPISODES[kind], gamma, 0.0)
    close(advantages, deltas)
    close(targets, [d + v for d, v in zip(deltas, VALUES)])
    # lambda = 1: Monte-Carlo return (with bootstrap) minus the value; target = that return.
    advantages, targets = advantages_and_returns(EPISODES[kind], gamma, 1.0)
    close(advantages, [g - v for g, v in zip(returns, VALUES)])
    close(targets, returns)


def test_gae_half_by_hand():
    # gamma 0.9, lambda 0.5, terminal: A3 = 1.5; A2 = 2.35 + 0.45 * 1.5; A1 = 1.4 + 0.45 * A2
    advantages, targets = advantages_and_returns(TERMINAL, 0.9, 0.5)
    a2 = 2.35 + 0.45 * 1.5
    close(advantages, [1.4 + 0.45 * a2, a2, 1.5])
    close(targets, [1.4 + 0.45 * a2 + 0.5, a2 + 1.0, 3.0])


# ---------------------------------------------------------------- rollout
def replay_final_observation(config: PPOConfig, round_index: int, lane: int, episode: Episode):
    """Rebuild a lane's environment from the round seeds and drive the recorded actions."""
    numpy_rng, _ = round_generators(config.seed, round_index)
    num_nodes = int(numpy_rng.integers(config.nodes_range[0], config.nodes_range[1] + 1))
    seeds = numpy_rng.integers(2**31 - 1, size=config.episodes_per_round)
    env = LightIntensityEnv(num_nodes=num_nodes, k=config.k, budget_range=tuple(config.budget_range),
                            max_steps=config.max_steps, invalid_action="raise")
    obs, _ = env.reset(seed=int(seeds[lane]))
    total = 0.0
    for t, action in enumerate(episode.action.tolist()):
        assert np.array_equal(obs["action_mask"] > 0, episode.action_mask[t].numpy())
        obs, reward, terminated, truncated, info = env.step(action)
        total += reward
    return obs, info, total, terminated, truncated


def test_rollout_actions_are_allowed_and_deterministic():
    config = tiny()
    torch.manual_seed(0)
    net = CatnippNet()
    episodes = rollout_round(net, config, 0)
    assert len(episodes) == config.episodes_per_round
    for episode in episodes:
        steps = len(episode)
        assert 1 <= steps <= config.max_steps
        assert episode.action_mask.gather(1, episode.action[:, None]).all(), "a masked action was taken"
        assert not episode.action_mask[:, 0].any() and (episode.action != 0).all()
        assert torch.isfinite(episode.logp).all() and (episode.logp <= 0).all()
        assert episode.hidden.shape == (steps, 128) and torch.equal(episode.hidden[0], torch.zeros(128))
        assert episode.success and float(episode.next_value[-1]) == 0.0  # all reach the destination here
        torch.testing.assert_close(episode.next_value[:-1], episode.value[1:])
    again = rollout_round(net, config, 0)
    assert [e.action.tolist() for e in again] == [e.action.tolist() for e in episodes]
    other = rollout_round(net, config, 1)
    assert [e.action.tolist() for e in other] != [e.action.tolist() for e in episodes]


def test_rollout_matches_replayed_environment_and_bootstraps_truncation():
    config = tiny(max_steps=3)
    torch.manual_seed(0)
    net = CatnippNet().eval()
    episodes = rollout_round(net, config, 2)
    truncated_lanes = [i for i, e in enumerate(episodes) if not e.success]
    assert truncated_lanes, "max_steps = 3 should truncate some episodes"
    for lane, episode in enumerate(episodes):
        assert len(episode) <= 3
        obs, info, total, terminated, truncated = replay_final_observation(config, 2, lane, episode)
        assert episode.final_cov_trace == pytest.approx(info["cov_trace"])
        assert float(episode.reward.sum()) == pytest.approx(total, abs=1e-5)
        assert episode.success == terminated and truncated == (not terminated)
        if truncated:
            # The bootstrap is V(s_T) with the LSTM state after the last decision.
            with torch.no_grad():
                last = batch_input([episode], [(0, len(episode) - 1)])
                out = net(last)[2]
                value = net(observations_to_input([obs], out.hidden, out.cell))[1]
            assert float(episode.next_value[-1]) == pytest.approx(float(value), abs=1e-5)
            assert float(episode.next_value[-1]) != 0.0
        else:
            assert float(episode.next_value[-1]) == 0.0


def test_log_records_round_statistics(runs):
    """Round 1 of training is the rollout of the seeded initial network: its logged
    statistics (mean final Tr(P) included) match a rollout computed here."""
    torch.manual_seed(RUN_CONFIG.seed)
    episodes = rollout_round(CatnippNet(), RUN_CONFIG, 0)
    rows = read_log(runs.straight / "log.csv")
    assert list(rows[0]) == LOG_COLUMNS
    first = rows[0]
    assert float(first["mean_final_cov_trace"]) == pytest.approx(np.mean([e.final_cov_trace for e in episodes]))
    assert 0 < float(first["mean_final_cov_trace"]) < 900
    assert float(first["success_rate"]) == pytest.approx(np.mean([e.success for e in episodes]))
    assert float(first["mean_length"]) == pytest.approx(np.mean([len(e) for e in episodes]))
    assert int(first["transitions"]) == sum(len(e) for e in episodes)
    assert int(first["updates"]) == sum(len(e) for e in episodes) // RUN_CONFIG.batch_size >= 1
    assert [int(r["round"]) for r in rows] == [1, 2] and [int(r["episodes"]) for r in rows] == [8, 16]
    for row in rows:
        assert all(np.isfinite(float(row[key])) for key in ("policy_loss", "value_loss", "entropy", "lr"))


# ---------------------------------------------------------------- run folder and resume
def test_exact_resume(runs):
    """Guarantee checked: bit-identity between an uninterrupted run and a stopped-and-resumed
    one made in this process (same kernels, one thread): weights, Adam moments, counters and
    the log. It holds on any CPU because nothing recorded elsewhere is compared."""
    straight, resumed = load_checkpoint(runs.straight / "last.pt"), load_checkpoint(runs.resumed / "last.pt")
    assert same_weights(straight["model"], resumed["model"])
    assert not same_weights(straight["model"], model_state(runs.after_one / "last.pt")), "round 2 trained nothing"
    for key in ("round", "episodes", "updates"):
        assert straight[key] == resumed[key]
    assert straight["round"] == 2 and straight["episodes"] == 16
    assert straight["scheduler"] == resumed["scheduler"]
    a, b = straight["optimizer"]["state"], resumed["optimizer"]["state"]
    assert a.keys() == b.keys() and all(torch.equal(a[i]["exp_avg"], b[i]["exp_avg"]) for i in a)
    assert without_timing(read_log(runs.straight / "log.csv")) == without_timing(read_log(runs.resumed / "log.csv"))


def test_snapshots_at_expected_episode_counts(runs):
    for run in (runs.straight, runs.resumed):
        assert sorted(p.name for p in (run / "snapshots").iterdir()) == ["ep000008.pt", "ep000016.pt"]
    assert sorted(p.name for p in (runs.after_one / "snapshots").iterdir()) == ["ep000008.pt"]
    snapshot = load_checkpoint(runs.straight / "snapshots" / "ep000016.pt", CatnippNet.architecture)
    assert snapshot["episodes"] == 16 and "optimizer" not in snapshot
    assert same_weights(snapshot["model"], model_state(runs.straight / "last.pt"))
    assert same_weights(model_state(runs.straight / "snapshots" / "ep000008.pt"),
                        model_state(runs.after_one / "last.pt"))
    with pytest.raises(ConfigError, match="snapshot_every"):
        tiny(snapshot_every=12)


def test_resume_truncates_log_rows_after_checkpoint(runs, tmp_path):
    run = fresh_copy(runs.after_one, tmp_path)
    log = run / "log.csv"
    rows = read_log(log)
    assert [r["round"] for r in rows] == ["1"]
    # A run killed after logging rounds 2 and 3 but before checkpointing them.
    with log.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=LOG_COLUMNS)
        for fake_round in (2, 3):
            writer.writerow({**rows[0], "round": fake_round, "episodes": 8 * fake_round, "mean_final_cov_trace": -1})
    train_ppo(PPOConfig(), run, resume=True, progress=False)
    resumed_rows = read_log(log)
    assert [r["round"] for r in resumed_rows] == ["1", "2"]
    assert all(float(r["mean_final_cov_trace"]) > 0 for r in resumed_rows)
    assert without_timing(resumed_rows) == without_timing(read_log(runs.straight / "log.csv"))


def test_new_run_into_existing_run_is_refused(runs, tmp_path):
    run = fresh_copy(runs.after_one, tmp_path)
    before = {name: (run / name).read_bytes() for name in ("last.pt", "config.json", "log.csv")}
    with pytest.raises(ConfigError, match="already holds a run.*--resume"):
        train_ppo(tiny(seed=5), run, progress=False)
    assert {name: (run / name).read_bytes() for name in before} == before
    with pytest.raises(ConfigError, match="nothing to resume"):
        train_ppo(tiny(), tmp_path / "empty", resume=True, progress=False)


def test_resume_of_finished_run_is_a_no_op(runs, tmp_path):
    run = fresh_copy(runs.straight, tmp_path)
    before = (run / "last.pt").read_bytes()
    assert train_ppo(PPOConfig(), run, resume=True, progress=False) == run / "last.pt"
    assert (run / "last.pt").read_bytes() == before
    assert len(read_log(run / "log.csv")) == 2


def test_init_from_starts_a_new_run_from_the_checkpoints_weights(runs, tmp_path):
    """Fine-tuning: round 1 of a run initialised from a checkpoint is played by that checkpoint's
    network (its logged Tr(P) equals a rollout computed here); lr 0 keeps the weights exactly."""
    start = runs.after_one / "snapshots" / "ep000008.pt"
    config = RUN_CONFIG.replace(init_from=str(start), lr=0.0, total_episodes=8)
    train_ppo(config, tmp_path / "tuned", progress=False)
    net = CatnippNet()
    net.load_state_dict(model_state(start))
    episodes = rollout_round(net, config, 0)
    first = read_log(tmp_path / "tuned" / "log.csv")[0]
    assert float(first["mean_final_cov_trace"]) == pytest.approx(np.mean([e.final_cov_trace for e in episodes]))
    fresh = read_log(runs.straight / "log.csv")[0]  # the same instances played by the seeded initial network
    assert first["mean_final_cov_trace"] != fresh["mean_final_cov_trace"]
    assert same_weights(model_state(tmp_path / "tuned" / "last.pt"), model_state(start))
    assert PPOConfig.load(tmp_path / "tuned" / "config.json").init_from == str(start)


def test_init_from_another_architecture_is_refused_naming_the_file(tmp_path):
    from offripp.nets import Catnipp3DNet
    from offripp.nets.checkpoint import CheckpointError, save_checkpoint

    foreign = tmp_path / "fruit3d.pt"
    save_checkpoint({"architecture": Catnipp3DNet.architecture, "model": Catnipp3DNet().state_dict()}, foreign)
    with pytest.raises(CheckpointError, match="fruit3d.pt.*architecture"):
        train_ppo(tiny(init_from=str(foreign)), tmp_path / "run", progress=False)


# ---------------------------------------------------------------- divergence
def test_nan_loss_raises_and_keeps_previous_checkpoint(runs, tmp_path, monkeypatch):
    run = fresh_copy(runs.after_one, tmp_path)
    before = {name: (run / name).read_bytes() for name in ("last.pt", "log.csv")}
    real = ppo.advantages_and_returns

    def nan_advantages(episode, gamma, gae_lambda):
        advantages, returns = real(episode, gamma, gae_lambda)
        return torch.full_like(advantages, float("nan")), returns

    monkeypatch.setattr(ppo, "advantages_and_returns", nan_advantages)
    with pytest.raises(TrainingDiverged, match="nan"):
        train_ppo(PPOConfig(), run, resume=True, progress=False)
    assert {name: (run / name).read_bytes() for name in before} == before
    assert sorted(p.name for p in (run / "snapshots").iterdir()) == ["ep000008.pt"]
    assert not list(run.glob("*.tmp"))


def test_non_finite_gradient_raises_before_the_step():
    """A finite loss with an infinite gradient must not write NaN weights."""
    config = tiny()
    torch.manual_seed(0)
    net = CatnippNet()
    episodes = rollout_round(net, config, 0)
    rows = [(e, t) for e in range(len(episodes)) for t in range(len(episodes[e]))][: config.batch_size]
    x = batch_input(episodes, rows)
    actions = torch.stack([episodes[e].action[t] for e, t in rows])
    behaviour = torch.stack([episodes[e].logp[t] for e, t in rows])
    per_episode = [advantages_and_returns(ep, 1.0, None) for ep in episodes]
    advantages = torch.stack([per_episode[e][0][t] for e, t in rows])
    returns = torch.stack([per_episode[e][1][t] for e, t in rows])
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    # A normal update changes the weights and reports finite losses...
    stats = ppo_update(net, optimizer, config, x, actions, behaviour, advantages, returns, torch.Generator())
    assert all(np.isfinite(v) for v in stats.values())
    assert not same_weights(before, net.state_dict())
    # ...an infinite gradient raises TrainingDiverged and leaves the weights alone.
    before = {k: v.clone() for k, v in net.state_dict().items()}
    handle = net.value.weight.register_hook(lambda grad: torch.full_like(grad, float("inf")))
    try:
        with pytest.raises(TrainingDiverged, match="gradient"):
            ppo_update(net, optimizer, config, x, actions, behaviour, advantages, returns, torch.Generator())
    finally:
        handle.remove()
    assert same_weights(before, net.state_dict())
    assert all(torch.isfinite(v).all() for v in net.state_dict().values())


def test_presets_keep_the_reference_recipe_reachable():
    reference, fast = ppo_preset("reference"), ppo_preset("fast")
    # The CAtNIPP recipe, field by field (docs/design/catnipp-reference.md §6).
    assert (reference.lr, reference.lr_decay, reference.lr_decay_every, reference.gamma, reference.batch_size,
            reference.epochs, reference.clip, reference.value_coef, reference.entropy_coef, reference.grad_clip,
            reference.minibatch_size, reference.gae_lambda) == (1e-4, 0.96, 32, 1.0, 1024, 8, 0.2, 0.5, 0.0, 10.0,
                                                              None, None)
    # "fast" makes the same number of gradient steps per batch at a quarter of the passes.
    steps = lambda c: c.epochs * c.batch_size // (c.minibatch_size or c.batch_size)  # noqa: E731
    assert steps(fast) == steps(reference) and fast.epochs * 4 == reference.epochs
    assert fast.replace(epochs=8, minibatch_size=None, gae_lambda=None, old_logp="learner") == reference
    with pytest.raises(ConfigError):
        ppo_preset("fastest")


def test_rollouts_split_among_worker_processes_play_the_same_episodes():
    """Lanes played in two worker processes are the episodes played here in one lock-step
    batch.

    Guarantees checked: actions, rewards, observations and final Tr(P) bit-identical (the
    environments' float64 arithmetic is per lane and the same code on the same machine in
    both processes; the actions are arg-max/sampled decisions far from ties); log-probs and
    values only up to float32 rounding (16 epsilons of their magnitude), because a batch of
    3 or 2 lanes and one of 5 take different kernel paths (blocking, vector remainders)."""
    from offripp.parallel import TaskPool

    config = tiny(episodes_per_round=5, snapshot_every=5)
    torch.manual_seed(3)
    net = CatnippNet()
    here = rollout_round(net, config, 4)
    with TaskPool(workers=2) as pool:
        assert pool.size == 2
        split = rollout_round(net, config, 4, pool)  # lanes 0-2 in one worker, 3-4 in the other
    assert len(split) == len(here) == 5
    for a, b in zip(here, split):
        assert a.action.tolist() == b.action.tolist()
        assert torch.equal(a.reward, b.reward) and a.final_cov_trace == b.final_cov_trace
        assert torch.equal(a.node_features, b.node_features) and torch.equal(a.action_mask, b.action_mask)
        assert_float32_close(b.logp, a.logp, 16, what="log-probs")
        assert_float32_close(b.value, a.value, 16, what="values")


def test_training_with_rollout_workers_matches_the_in_process_run(runs, tmp_path):
    """Two rounds of PPO with rollouts in worker processes train the same network as with
    rollouts here: episodes and Tr(P) as above; the weights after the updates agree to an
    absolute 1e-4. Absolute on purpose: the last-bit differences of the rollouts' log-probs
    pass through Adam, whose normalised steps move each weight by about lr = 1e-4 at most,
    whatever its magnitude (a bias that starts at 0 has no scale of its own)."""
    train_ppo(RUN_CONFIG, tmp_path / "workers", progress=False, workers=2)
    here, there = read_log(runs.straight / "log.csv"), read_log(tmp_path / "workers" / "log.csv")
    assert len(here) == len(there) == 2
    for a, b in zip(without_timing(here), without_timing(there)):
        assert a["episodes"] == b["episodes"] and a["transitions"] == b["transitions"]
        assert float(a["mean_final_cov_trace"]) == pytest.approx(float(b["mean_final_cov_trace"]), rel=1e-9)
        assert float(a["policy_loss"]) == pytest.approx(float(b["policy_loss"]), abs=1e-4)
    straight = load_checkpoint(runs.straight / "last.pt")["model"]
    workers = load_checkpoint(tmp_path / "workers" / "last.pt")["model"]
    for key in straight:
        torch.testing.assert_close(workers[key], straight[key], rtol=0, atol=1e-4)


def test_training_instances_keep_the_field_order_of_their_config(tmp_path):
    """A PPO config written before the field order was recorded trained on blocked-order
    instances and resumes on them; new configs draw the reference's (interleaved) order."""
    assert ppo_preset("quick").field_order == "interleaved"
    legacy = {key: value for key, value in ppo_preset("quick").to_dict().items() if key != "field_order"}
    old = PPOConfig.from_dict(legacy)
    assert old.field_order == "blocked"
    assert ppo.training_env(old, 40).field_order == "blocked"
    assert ppo.training_env(ppo_preset("quick"), 40).field_order == "interleaved"
    with pytest.raises(ConfigError, match="field_order must be one of"):
        ppo_preset("quick").replace(field_order="random")
