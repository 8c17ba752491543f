"""OffRIPP (offripp.algos.offripp): the threshold rule (Eq. 5), the TD target (Eq. 6), the
losses against a slow step-by-step reference, the target-network timing, the pretrain phase,
the planner and the command line end to end. A tiny greedy dataset (8 episodes on 30-node
graphs, ~60 transitions) keeps the whole file to a few seconds of CPU."""

from __future__ import annotations

import csv
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import offripp.algos.offripp as offripp_module
from offripp.algos.offripp import LOG_COLUMNS, OffRIPPConfig, offripp_losses, td_targets, train_offripp
from offripp.nets.offripp import OffRIPPNet, allowed_slots, constrained_argmax
from offripp.planners.offripp import OffRIPPPlanner
from offripp.algos.trainer import ResumeError
from offripp.cli import main
from offripp.data.format import DatasetError
from offripp.data.reader import OfflineDataset
from offripp.data.sequences import EpisodeSequence, dataset_sequences
from offripp.nets.batch import make_sequence_batch
from offripp.envs.light import LightIntensityEnv
from offripp.nets import CatnippNet, observations_to_input
from offripp.nets.checkpoint import load_checkpoint, load_model_state

@pytest.fixture(scope="module")
def dataset_dir(tiny_greedy_dataset) -> Path:
    return tiny_greedy_dataset


@pytest.fixture(scope="module")
def episodes(dataset_dir):
    """All episodes of the tiny dataset, in a fixed order."""
    return list(dataset_sequences(OfflineDataset(dataset_dir), 0, shuffle=False))


def read_log(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


# ----------------------------------------------------------------------------- threshold rule
def _log(probs) -> torch.Tensor:
    return torch.log(torch.tensor(probs, dtype=torch.float64))


def test_absolute_rule_keeps_slots_above_tau_and_never_masked_ones():
    probs = [[0.50, 0.25, 0.15, 0.06, 0.04],  # slot 0 is the most likely but masked
             [0.05, 0.45, 0.35, 0.10, 0.05]]
    mask = torch.tensor([[False, True, True, True, True],
                         [True, True, True, True, False]])
    allowed = allowed_slots(_log(probs), mask, threshold=0.12, rule="absolute")
    assert allowed.tolist() == [[False, True, True, False, False],
                                [False, True, True, False, False]]


def test_relative_rule_compares_with_the_most_likely_feasible_slot():
    probs = [[0.40, 0.30, 0.15, 0.10, 0.05],  # ratios 1, .75, .375, .25 (slot 4 masked)
             [0.60, 0.20, 0.10, 0.07, 0.03]]  # slot 0 masked: the max is 0.20, ratios 1, .5, .35, .15
    mask = torch.tensor([[True, True, True, True, False],
                         [False, True, True, True, True]])
    allowed = allowed_slots(_log(probs), mask, threshold=0.3, rule="relative")
    assert allowed.tolist() == [[True, True, True, False, False],
                                [False, True, True, True, False]]
    allowed = allowed_slots(_log(probs), mask, threshold=0.4, rule="relative")
    assert allowed.tolist() == [[True, True, False, False, False],
                                [False, True, True, False, False]]
    # a masked slot is never allowed, whatever its probability and tau
    for rule in ("absolute", "relative"):
        for tau in (0.01, 0.3, 0.9):
            assert not (allowed_slots(_log(probs), mask, tau, rule) & ~mask).any()


def test_fallback_is_the_most_likely_feasible_slot_when_nothing_passes():
    flat = [[0.2] * 5, [0.1, 0.1, 0.3, 0.3, 0.2]]
    mask = torch.tensor([[False, True, True, True, True],
                         [True, True, False, True, True]])
    allowed = allowed_slots(_log(flat), mask, threshold=0.9, rule="absolute")
    # exactly one slot per row: the arg-max of pi_beta among the feasible slots
    assert allowed.tolist() == [[False, True, False, False, False],
                                [False, False, False, True, False]]
    # relative: the arg-max always passes (ratio 1 > tau), so there is no fallback needed
    relative = allowed_slots(_log(flat), mask, threshold=0.9, rule="relative")
    assert relative.tolist() == [[False, True, True, True, True],
                                 [False, False, False, True, False]]


def test_tau_limits_greedy_q_learning_and_imitation():
    probs = [[0.05, 0.45, 0.30, 0.20]]
    mask = torch.tensor([[True, True, True, True]])
    for rule in ("absolute", "relative"):
        assert allowed_slots(_log(probs), mask, 1e-6, rule).all()
        assert allowed_slots(_log(probs), mask, 1 - 1e-6, rule).tolist() == [[False, True, False, False]]


def test_constrained_argmax_picks_the_best_allowed_q_not_the_global_best():
    q = torch.tensor([[10.0, 1.0, 5.0, 3.0], [0.0, -2.0, -1.0, 7.0]])
    allowed = torch.tensor([[False, True, False, True], [True, True, True, False]])
    assert constrained_argmax(q, allowed).tolist() == [3, 0]
    assert q.argmax(dim=-1).tolist() == [0, 3]  # the unconstrained choice differs


# ----------------------------------------------------------------------------- TD target
@pytest.mark.parametrize("gamma", [1.0, 0.9])
@pytest.mark.parametrize("terminated", [True, False])
def test_td_target_of_a_two_step_episode_by_hand(gamma, terminated):
    rewards = torch.tensor([0.3, -0.2])
    # Q_target(s_1, .) and Q_target(s_2, .); the largest values sit on slots that are not allowed
    next_q = torch.tensor([[9.0, 2.0, 1.5, -1.0], [8.0, -0.5, 0.7, 0.4]])
    next_allowed = torch.tensor([[False, True, True, False], [False, True, False, True]])
    last_step = torch.tensor([False, True])
    done = torch.tensor([terminated, terminated])
    targets = td_targets(rewards, next_q, next_allowed, last_step, done, gamma)
    expected0 = 0.3 + gamma * 2.0
    expected1 = -0.2 if terminated else -0.2 + gamma * 0.4
    assert targets.tolist() == pytest.approx([expected0, expected1], abs=1e-6)


def test_double_q_target_values_the_online_choice_with_the_target_network():
    rewards = torch.tensor([0.3, -0.2])
    next_target = torch.tensor([[9.0, 2.0, 1.5, -1.0], [8.0, -0.5, 0.7, 0.4]])
    # The online Q prefers slot 2 of s_1 (allowed) and slot 0 of s_2 (not allowed: slot 1 wins)
    next_online = torch.tensor([[0.0, 1.0, 3.0, 9.0], [7.0, 0.2, 5.0, 0.1]])
    next_allowed = torch.tensor([[False, True, True, False], [False, True, False, True]])
    last_step, done = torch.tensor([False, False]), torch.tensor([False, False])
    targets = td_targets(rewards, next_target, next_allowed, last_step, done, 1.0, next_online)
    assert targets.tolist() == pytest.approx([0.3 + 1.5, -0.2 - 0.5], abs=1e-6)
    # never above Eq. 6's max over the same allowed slots
    plain = td_targets(rewards, next_target, next_allowed, last_step, done, 1.0)
    assert torch.all(targets <= plain)
    nothing = td_targets(torch.tensor([1.0]), torch.tensor([[5.0, 6.0]]), torch.tensor([[False, False]]),
                         torch.tensor([False]), torch.tensor([False]), 1.0, torch.tensor([[1.0, 2.0]]))
    assert nothing.tolist() == [1.0]


def test_td_target_with_no_allowed_next_slot_does_not_bootstrap():
    targets = td_targets(torch.tensor([1.0]), torch.tensor([[5.0, 6.0]]), torch.tensor([[False, False]]),
                         torch.tensor([True]), torch.tensor([False]), 1.0)
    assert targets.tolist() == [1.0]


# ----------------------------------------------------------------------------- losses vs reference
def _reference_allowed(probs: list[float], mask: list[bool], tau: float, rule: str) -> list[bool]:
    feasible = [p if m else 0.0 for p, m in zip(probs, mask)]
    top = max(feasible)
    if rule == "absolute":
        allowed = [m and p > tau for p, m in zip(feasible, mask)]
    else:
        allowed = [m and p > tau * top for p, m in zip(feasible, mask)]
    if not any(allowed):
        best = max(range(len(feasible)), key=lambda j: (feasible[j], -j))
        allowed = [j == best and mask[j] for j in range(len(feasible))]
    return allowed


def _step_by_step(net: OffRIPPNet, observations):
    """log pi_beta and Q of every observation of one episode, LSTM state carried from zeros."""
    hidden, cell = net.initial_state(1)
    log_betas, qs = [], []
    for obs in observations:
        x = observations_to_input([obs], hidden, cell)
        out = net.trunk(x)
        log_betas.append(net.behaviour(out.decision, out.slots, x.action_mask)[0])
        qs.append(net.q(out.decision, out.slots)[0])
        hidden, cell = out.hidden, out.cell
    return log_betas, qs


def _reference_losses(net, target, config, episodes, terminated):
    nll_terms, td_terms = [], []
    for episode, done in zip(episodes, terminated):
        log_betas, qs = _step_by_step(net, episode.observations)
        with torch.no_grad():
            _, target_qs = _step_by_step(target, episode.observations)
        T = len(episode.actions)
        for t in range(T):
            a = int(episode.actions[t])
            nll_terms.append(-log_betas[t][a])
            if t == T - 1 and done:
                bootstrap = 0.0
            else:
                mask = [bool(m) for m in episode.observations[t + 1]["action_mask"]]
                probs = [float(p) for p in log_betas[t + 1].detach().exp()]
                allowed = _reference_allowed(probs, mask, config.threshold, config.threshold_rule)
                values = [float(target_qs[t + 1][j]) for j in range(len(mask)) if allowed[j]]
                if config.target_action == "online":
                    online = {j: float(qs[t + 1][j]) for j in range(len(mask)) if allowed[j]}
                    best = max(online, key=lambda j: (online[j], -j)) if online else None
                    bootstrap = float(target_qs[t + 1][best]) if best is not None else 0.0
                else:
                    bootstrap = max(values) if values else 0.0
            y = float(episode.rewards[t]) + config.gamma * bootstrap
            error = qs[t][a] - y
            if config.td_loss == "huber":
                td_terms.append(0.5 * error ** 2 if abs(float(error.detach())) < 1.0 else error.abs() - 0.5)
            else:
                td_terms.append(error ** 2)
    return sum(nll_terms) / len(nll_terms), sum(td_terms) / len(td_terms)


def _prefix(episode: EpisodeSequence, steps: int, terminated: bool) -> EpisodeSequence:
    assert steps < len(episode.actions)
    return EpisodeSequence(episode.observations[: steps + 1], episode.actions[:steps], episode.rewards[:steps],
                           terminated)


def _nets(seed: int = 0) -> tuple[OffRIPPNet, OffRIPPNet]:
    torch.manual_seed(seed)
    net = OffRIPPNet()
    target = OffRIPPNet()  # different weights: the target must really be the one used
    with torch.no_grad():
        target.q.mlp[-1].bias.add_(0.5)
        net.q.mlp[-1].weight.mul_(20.0)  # Q errors beyond 1, so both Huber branches occur
    return net, target


@pytest.mark.parametrize("rule,tau,gamma,td_loss,target_action", [("relative", 0.3, 1.0, "huber", "target"),
                                                                  ("absolute", 0.08, 0.9, "huber", "target"),
                                                                  ("relative", 0.6, 0.9, "mse", "target"),
                                                                  ("relative", 0.1, 1.0, "huber", "online")])
def test_losses_match_a_step_by_step_reference(episodes, rule, tau, gamma, td_loss, target_action):
    # A whole episode (its last state is the destination, nothing allowed there), and two
    # prefixes whose last state still has feasible slots: one truncated (must bootstrap), one
    # marked terminated (must not). Lengths differ, so the padding is exercised too.
    chosen = [episodes[1], _prefix(episodes[6], 5, terminated=False), _prefix(episodes[2], 3, terminated=True)]
    terminated = [True, False, True]
    batch = make_sequence_batch(chosen)
    assert batch.terminated.tolist() == terminated
    config = OffRIPPConfig(threshold=tau, threshold_rule=rule, gamma=gamma, td_loss=td_loss, target_action=target_action)
    net, target = _nets()
    losses = offripp_losses(net, target, config, batch, policy_learning=True)
    nll, td = (value.item() for value in _reference_losses(net, target, config, chosen, terminated))
    assert losses["nll"].item() == pytest.approx(nll, abs=1e-4)
    assert losses["td"].item() == pytest.approx(td, abs=1e-4)
    assert losses["loss"].item() == pytest.approx(td + nll, abs=1e-4)
    if target_action == "online":  # the two target rules really differ on this batch
        plain = offripp_losses(net, target, config.replace(target_action="target"), batch, policy_learning=True)
        assert abs(plain["td"].item() - losses["td"].item()) > 1e-3
    pretrain = offripp_losses(net, target, config, batch, policy_learning=False)
    assert set(pretrain) == {"nll", "loss"}
    assert pretrain["loss"].item() == pytest.approx(nll, abs=1e-4)


def _td_grads(net, target, config, batch):
    td = offripp_losses(net, target, config, batch, policy_learning=True)["td"]
    modules = {"trunk": net.trunk, "behaviour": net.behaviour, "q": net.q}
    grads = {}
    for name, module in modules.items():
        params = list(module.parameters())
        got = torch.autograd.grad(td, params, retain_graph=True, allow_unused=True)
        grads[name] = sum(0.0 if g is None else float(g.abs().sum()) for g in got)
    return grads


def test_td_through_trunk_false_leaves_the_trunk_without_td_gradient(episodes):
    batch = make_sequence_batch(episodes[:3])
    net, target = _nets()
    detached = _td_grads(net, target, OffRIPPConfig(td_through_trunk=False), batch)
    assert detached["trunk"] == 0.0 and detached["behaviour"] == 0.0
    assert detached["q"] > 0.0
    through = _td_grads(net, target, OffRIPPConfig(td_through_trunk=True), batch)
    assert through["trunk"] > 0.0 and through["behaviour"] == 0.0 and through["q"] > 0.0


# ----------------------------------------------------------------------------- training loop
def _states_equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[key], b[key]) for key in a)


def test_target_network_is_refreshed_exactly_every_target_update_every_steps(episodes, tmp_path, monkeypatch):
    seen: list[bool] = []
    real = offripp_module.offripp_losses

    def spy(net, target, config, batch, policy_learning, normalizer=None):
        # called before gradient step len(seen) + 1, i.e. right after step len(seen)
        seen.append(_states_equal(net.state_dict(), target.state_dict()))
        return real(net, target, config, batch, policy_learning, normalizer)

    monkeypatch.setattr(offripp_module, "offripp_losses", spy)
    config = OffRIPPConfig(epochs=2.0, batch_transitions=1, lr=1e-3, pretrain_steps=2, target_update_every=3)
    total = sum(len(e.actions) for e in episodes)
    train_offripp(config, lambda epoch: episodes, tmp_path / "run", total, progress=False)
    assert len(seen) == 2 * len(episodes) == 16  # one episode per batch, two epochs
    # after step s the target equals the online network iff s is a multiple of 3 (s = 0: the copy)
    assert seen == [s % 3 == 0 for s in range(len(seen))]


def test_pretrain_rows_then_policy_rows(episodes, tmp_path):
    config = OffRIPPConfig(epochs=1.0, batch_transitions=1, lr=1e-3, pretrain_steps=3, target_update_every=2)
    total = sum(len(e.actions) for e in episodes)
    path = train_offripp(config, lambda epoch: episodes, tmp_path / "run", total, progress=False)
    rows = read_log(tmp_path / "run" / "log.csv")
    assert list(rows[0]) == LOG_COLUMNS
    assert [int(r["step"]) for r in rows] == list(range(1, 9))
    assert [r["phase"] for r in rows] == ["pretrain"] * 3 + ["policy"] * 5
    assert all(math.isnan(float(r["td"])) and math.isnan(float(r["q_mean"])) for r in rows[:3])
    assert all(math.isfinite(float(r["td"])) for r in rows[3:])
    assert all(math.isfinite(float(r["nll"])) for r in rows)
    assert int(rows[-1]["transitions"]) == total
    payload = load_checkpoint(path, OffRIPPNet.architecture)
    assert payload["steps"] == 8 and payload["transitions"] == total and payload["algo"] == "offripp"
    assert payload["config"]["pretrain_steps"] == 3


def test_planner_never_returns_a_masked_slot(episodes, tmp_path):
    config = OffRIPPConfig(epochs=1.0, batch_transitions=16, lr=1e-3, pretrain_steps=1, target_update_every=2)
    run = tmp_path / "run"
    train_offripp(config, lambda epoch: episodes, run, sum(len(e.actions) for e in episodes), progress=False)
    for tau, rule in ((None, None), (0.9, "absolute"), (0.01, "absolute"), (0.01, "relative"), (0.99, "relative")):
        planner = OffRIPPPlanner(run, threshold=tau, threshold_rule=rule)
        real_heads = planner.net.heads

        def adversarial(decision, slots, mask, detach_q=False):
            # pi_beta and Q both strongly prefer the masked slots: they must still never be picked
            log_beta, q = real_heads(decision, slots, mask, detach_q)
            log_beta = torch.log_softmax(log_beta + 50.0 * (~mask), dim=-1)
            return log_beta, torch.where(mask, q, torch.full_like(q, 1e6))

        planner.net.heads = adversarial
        for seed in range(2):
            env = LightIntensityEnv(num_nodes=30, budget_range=(2.0, 2.5), invalid_action="raise")
            obs, _ = env.reset(seed=seed)
            planner.reset(obs, env)
            while True:
                action = planner.act(obs)
                assert obs["action_mask"][action] == 1
                obs, _, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    break
            assert info["success"]


def test_dataset_sequences_use_the_stored_positional_encoding(dataset_dir, monkeypatch):
    """Training must not depend on recomputing the Laplacian eigenvectors (LAPACK may round
    them differently on another machine): the stored encoding is used."""
    from offripp.data import reader

    calls = []
    real = reader.EpisodeData.observations

    def spy(self, verify_encoding=True):
        calls.append(verify_encoding)
        return real(self, verify_encoding)

    monkeypatch.setattr(reader.EpisodeData, "observations", spy)
    data = OfflineDataset(dataset_dir)
    sequences = list(dataset_sequences(data, 0, shuffle=False))
    assert calls and not any(calls)
    stored = next(data.iter_episodes()).pos_encoding.astype(np.float32)
    assert np.array_equal(sequences[0].observations[0]["pos_encoding"], stored)


def test_dataset_sequences_shuffle_per_epoch_and_cover_everything(dataset_dir):
    data = OfflineDataset(dataset_dir)
    key = lambda seq: [(len(e.actions), float(e.rewards.sum())) for e in seq]  # noqa: E731
    first, again, other = (key(dataset_sequences(data, epoch, seed=3)) for epoch in (0, 0, 1))
    assert first == again
    assert sorted(first) == sorted(other) == sorted(key(dataset_sequences(data, 0, shuffle=False)))


# ----------------------------------------------------------------------------- command line
def test_train_evaluate_end_to_end(dataset_dir, tmp_path, capsys):
    runs = {algo: tmp_path / algo for algo in ("offripp", "bc", "ppo-offline")}
    for algo, run in runs.items():
        code = main(["train", "--algo", algo, "--dataset", str(dataset_dir), "--out", str(run), "--epochs", "1",
                     "--threads", "1", "--quiet"])
        assert code == 0, capsys.readouterr().err
        assert (run / "model.pt").is_file() and (run / "config.json").is_file() and (run / "log.csv").is_file()
    torch.set_num_threads(1)
    offripp_payload = load_checkpoint(runs["offripp"] / "model.pt", OffRIPPNet.architecture)
    load_model_state(OffRIPPNet(), offripp_payload, runs["offripp"] / "model.pt")
    assert offripp_payload["dataset"]["episodes"] == 8 and offripp_payload["dataset"]["behaviour"] == "greedy"
    for algo in ("bc", "ppo-offline"):
        payload = load_checkpoint(runs[algo] / "model.pt", CatnippNet.architecture)
        load_model_state(CatnippNet(), payload, runs[algo] / "model.pt")
        assert payload["algo"] == algo
    out = tmp_path / "eval"
    methods = ["greedy", f"offripp:{runs['offripp']}", f"bc:{runs['bc']}", f"catnipp:{runs['ppo-offline']}/model.pt"]
    code = main(["evaluate", "--methods", *methods, "--nodes", "30", "--budgets", "2.5", "--episodes", "2",
                 "--workers", "1", "--no-pictures", "--out", str(out), "--quiet"])
    assert code == 0, capsys.readouterr().err
    rows = read_log(out / "results.csv")
    assert len(rows) == 8
    assert {r["method"] for r in rows} == set(methods)
    assert all(r["success"] == "True" for r in rows)


@pytest.mark.parametrize("algo", ["offripp", "bc", "ppo-offline"])
def test_offline_algo_without_dataset_exits_2(algo, tmp_path, capsys):
    code = main(["train", "--algo", algo, "--out", str(tmp_path / "run"), "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert f"--algo {algo} needs --dataset" in err
    assert not (tmp_path / "run").exists()


def _corrupt(dataset_dir: Path, target: Path, shard: str = "shard-00001.npz") -> Path:
    shutil.copytree(dataset_dir, target)
    path = target / shard
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 16] = bytes(b ^ 0xFF for b in data[middle:middle + 16])  # same size
    path.write_bytes(bytes(data))
    return target


def test_a_corrupt_shard_fails_training_naming_the_shard(dataset_dir, tmp_path, capsys):
    bad = _corrupt(dataset_dir, tmp_path / "bad")
    data = OfflineDataset(bad)  # only sizes are checked on open
    with pytest.raises(DatasetError, match="shard-00001.npz"):
        train_offripp(OffRIPPConfig(pretrain_steps=1), lambda epoch: dataset_sequences(data, epoch), tmp_path / "run",
                      data.num_transitions, progress=False)
    code = main(["train", "--algo", "offripp", "--dataset", str(bad), "--out", str(tmp_path / "cli"), "--epochs", "1",
                 "--threads", "1", "--quiet"])
    torch.set_num_threads(1)
    assert code == 2
    err = capsys.readouterr().err
    assert "shard-00001.npz" in err and "checksum" in err
    assert not (tmp_path / "cli" / "model.pt").exists()


def test_cli_training_presets(dataset_dir, tmp_path, capsys):
    """--preset picks the offline algorithm's preset; the run saves what it used."""
    from offripp.algos.bc import BCConfig, bc_preset
    from offripp.algos.offripp import offripp_preset

    run = tmp_path / "offripp-quick"
    assert main(["train", "--algo", "offripp", "--preset", "quick", "--dataset", str(dataset_dir), "--out", str(run),
                 "--epochs", "0.5", "--threads", "1", "--quiet"]) == 0
    assert OffRIPPConfig.load(run / "config.json") == offripp_preset("quick").replace(epochs=0.5, threads=1)
    run = tmp_path / "bc-paper"
    assert main(["train", "--algo", "bc", "--dataset", str(dataset_dir), "--out", str(run), "--epochs", "0.5",
                 "--quiet"]) == 0
    assert BCConfig.load(run / "config.json") == bc_preset("paper").replace(epochs=0.5)
    assert main(["train", "--algo", "bc", "--preset", "huge", "--dataset", str(dataset_dir), "--out",
                 str(tmp_path / "x"), "--quiet"]) == 2
    assert "unknown BC preset 'huge'" in capsys.readouterr().err
    # An OffRIPP-only flag on another algorithm is refused before anything is written, not ignored.
    assert main(["train", "--algo", "bc", "--dataset", str(dataset_dir), "--out", str(tmp_path / "y"),
                 "--threshold", "0.2", "--quiet"]) == 2
    assert "--threshold is an option of --algo offripp, not of --algo bc" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()


# ----------------------------------------------------------------------------- unfinished runs
class _Killed(Exception):
    pass


def _killed_after_first_epoch(dataset_dir: Path, run: Path) -> None:
    """Train two epochs, killed when the second epoch asks for its episodes."""
    data = OfflineDataset(dataset_dir)

    def episodes(epoch: int):
        if epoch == 1:
            raise _Killed
        return dataset_sequences(data, epoch)

    with pytest.raises(_Killed):
        train_offripp(OffRIPPConfig(pretrain_steps=1, batch_transitions=10, epochs=2), episodes, run,
                      data.num_transitions, progress=False)


def test_an_epoch_checkpoint_is_marked_unfinished_and_the_planner_says_so(dataset_dir, tmp_path):
    run = tmp_path / "killed"
    _killed_after_first_epoch(dataset_dir, run)
    payload = load_checkpoint(run / "model.pt")
    assert payload["complete"] is False and payload["transitions"] == OfflineDataset(dataset_dir).num_transitions
    with pytest.warns(UserWarning, match="unfinished training"):
        OffRIPPPlanner(run)
    data = OfflineDataset(dataset_dir)
    train_offripp(OffRIPPConfig(pretrain_steps=1, batch_transitions=10, epochs=1),
                  lambda epoch: dataset_sequences(data, epoch), tmp_path / "done", data.num_transitions, progress=False)
    assert load_checkpoint(tmp_path / "done" / "model.pt")["complete"] is True


def test_training_into_a_finished_run_is_refused_unless_overwrite(dataset_dir, tmp_path, capsys):
    from offripp.algos import train_offline

    run = tmp_path / "run"
    args = ["train", "--algo", "bc", "--dataset", str(dataset_dir), "--out", str(run), "--epochs", "0.5", "--quiet"]
    assert main(args) == 0
    trained, config_file = (run / "model.pt").read_bytes(), (run / "config.json").read_bytes()
    assert main([*args[:-3], "--epochs", "1", "--quiet"]) == 2
    assert "already holds a trained model" in capsys.readouterr().err
    assert (run / "model.pt").read_bytes() == trained and (run / "config.json").read_bytes() == config_file
    assert main([*args, "--overwrite"]) == 0
    # the epoch checkpoint of a killed run is no finished model: the same config resumes it,
    # another config is refused naming the field, and overwrite starts it afresh
    killed = tmp_path / "killed"
    _killed_after_first_epoch(dataset_dir, killed)
    other = OffRIPPConfig(pretrain_steps=1, batch_transitions=10, epochs=1)
    with pytest.raises(ResumeError, match="differs in epochs"):
        train_offline("offripp", dataset_dir, killed, other, progress=False)
    same = other.replace(epochs=2.0)
    payload = load_checkpoint(train_offline("offripp", dataset_dir, killed, same, progress=False))
    assert payload["complete"] and "training" not in payload
    assert payload["transitions"] == 2 * OfflineDataset(dataset_dir).num_transitions
    assert load_checkpoint(train_offline("offripp", dataset_dir, killed, other, progress=False,
                                         overwrite=True))["complete"]


# ----------------------------------------------------------------------------- reward scale
@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_td_target_uses_the_rewards_times_reward_scale(gamma):
    # a fruit3d-like episode: a small step reward, then the large negative terminal reward
    rewards = torch.tensor([0.05, -135.0])
    next_q = torch.tensor([[9.0, 2.0, 1.5, -1.0], [8.0, -0.5, 0.7, 0.4]])
    next_allowed = torch.tensor([[False, True, True, False], [False, True, False, True]])
    last_step, done = torch.tensor([False, True]), torch.tensor([True, True])
    targets = td_targets(rewards, next_q, next_allowed, last_step, done, gamma, reward_scale=0.01)
    assert targets.tolist() == pytest.approx([0.0005 + gamma * 2.0, -1.35], abs=1e-6)
    assert rewards.tolist() == pytest.approx([0.05, -135.0])  # the logged rewards are left as they are
    unscaled = td_targets(rewards, next_q, next_allowed, last_step, done, gamma)
    assert unscaled.tolist() == pytest.approx([0.05 + gamma * 2.0, -135.0], abs=1e-4)


def test_losses_see_the_scaled_rewards_and_the_batch_keeps_the_logged_ones(episodes):
    import dataclasses

    batch = make_sequence_batch(episodes[:3])
    logged = batch.rewards.clone()
    net, target = _nets()
    config = OffRIPPConfig(reward_scale=0.25)
    scaled = offripp_losses(net, target, config, batch, policy_learning=True)
    assert torch.equal(batch.rewards, logged)
    by_hand = offripp_losses(net, target, config.replace(reward_scale=1.0),
                             dataclasses.replace(batch, rewards=logged * 0.25), policy_learning=True)
    assert scaled["td"].item() == pytest.approx(by_hand["td"].item(), rel=1e-6)
    plain = offripp_losses(net, target, config.replace(reward_scale=1.0), batch, policy_learning=True)
    assert abs(plain["td"].item() - scaled["td"].item()) > 1e-4


@pytest.mark.parametrize("task", ["light", "fruit3d"])
def test_a_saved_config_without_reward_scale_loads_and_resumes_unscaled(task, tmp_path):
    import json

    from offripp.algos import offline_config
    from offripp.algos.trainer import differing_fields

    saved = OffRIPPConfig(task=task, threads=1).to_dict()
    del saved["reward_scale"]
    saved["tau"] = saved.pop("threshold")  # an old file can also use the former name
    path = tmp_path / "config.json"
    path.write_text(json.dumps({"kind": "OffRIPPConfig", **saved}))
    loaded = OffRIPPConfig.load(path)
    assert loaded.reward_scale == 1.0 and loaded.task == task
    assert offline_config("offripp", path=path, task=task).reward_scale == 1.0
    # the trainer's resume check sees no difference between the old file and the config it loads as
    assert differing_fields(saved, loaded) == []
    assert differing_fields(saved, loaded.replace(reward_scale=0.01)) == ["reward_scale"]


def test_reward_scale_defaults_to_the_rewards_as_logged_on_both_tasks():
    # 0.01 on fruit3d was measured and lost on held-out instances (docs/fruit3d.md).
    from offripp.algos import offline_config
    from offripp.algos.offripp import offripp_preset

    assert OffRIPPConfig().reward_scale == 1.0
    for name in ("paper", "quick"):
        assert offripp_preset(name).reward_scale == 1.0
        fruit3d = offripp_preset(name, "fruit3d")
        assert fruit3d.task == "fruit3d" and fruit3d.reward_scale == 1.0
        assert fruit3d.replace(task="light") == offripp_preset(name)
        assert offline_config("offripp", name, task="fruit3d").reward_scale == 1.0
        assert offline_config("offripp", name, task="light").reward_scale == 1.0
    assert offline_config("offripp", task="fruit3d").reward_scale == 1.0
    # a saved config keeps its value through a round trip
    config = offripp_preset("quick", "fruit3d")
    assert OffRIPPConfig.from_dict(config.to_dict()) == config


@pytest.mark.parametrize("value", [0.0, -0.01, -1.0, math.nan, math.inf])
def test_reward_scale_must_be_a_positive_number(value):
    from offripp.config import ConfigError

    with pytest.raises(ConfigError, match="reward_scale"):
        OffRIPPConfig().replace(reward_scale=value)
    with pytest.raises(ConfigError, match="reward_scale"):
        OffRIPPConfig.from_dict({**OffRIPPConfig().to_dict(), "reward_scale": value})
