"""Data-parallel OffRIPP (torchrun + DistributedDataParallel): lazy episode sequences, the
share of a batch each process trains on, the normalised losses whose DDP average is the
one-process gradient, and end to end: ``torchrun --nproc_per_node 2`` gives the model one
process gives, up to floating-point reduction order. The tiny greedy dataset of
test_offripp.py keeps the whole file well under a minute of CPU."""

from __future__ import annotations

import copy
import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist

from offripp.algos.offripp import OffRIPPConfig, offripp_losses
from offripp.nets.offripp import OffRIPPNet
from offripp.algos.trainer import rank_share, rank_shares
from offripp.data.reader import OfflineDataset
from offripp.data.sequences import EpisodeSequence, dataset_sequences
from offripp.nets.batch import episode_groups, make_sequence_batch

# Small batches (1 to 3 episodes, so a process is sometimes left without an episode of its
# own), both phases and target refreshes within the 9 steps of two epochs; the default lr.
TRAIN = {"kind": "OffRIPPConfig", "batch_transitions": 10, "pretrain_steps": 3, "target_update_every": 2}
EPOCHS = 2

needs_gloo = pytest.mark.skipif(not (dist.is_available() and dist.is_gloo_available()),
                                reason="torch.distributed with the gloo backend is not available")


@pytest.fixture(scope="module")
def dataset_dir(tiny_greedy_dataset) -> Path:
    return tiny_greedy_dataset


@pytest.fixture(scope="module")
def episodes(dataset_dir) -> list[EpisodeSequence]:
    return list(dataset_sequences(OfflineDataset(dataset_dir), 0, shuffle=False, lazy=False))


# ----------------------------------------------------------------------------- lazy sequences
def _counting(observations):
    calls = []

    def rebuild():
        calls.append(1)
        return observations

    return rebuild, calls


def test_a_lazy_sequence_rebuilds_once_on_first_use(episodes):
    eager = episodes[0]
    rebuild, calls = _counting(eager.observations)
    lazy = EpisodeSequence(rebuild, eager.actions, eager.rewards, eager.terminated)
    assert not lazy.built and len(lazy.actions) == len(eager.actions) and calls == []
    first = lazy.observations
    assert len(first) == len(eager.observations) and all(a is b for a, b in zip(first, eager.observations))
    assert lazy.observations is first and lazy.built and calls == [1]  # kept, not rebuilt again
    a, b = make_sequence_batch([lazy, episodes[1]]), make_sequence_batch([eager, episodes[1]])
    assert torch.equal(a.x.node_features, b.x.node_features) and torch.equal(a.actions, b.actions)


def test_dataset_sequences_lazy_and_eager_agree(dataset_dir, monkeypatch):
    data = OfflineDataset(dataset_dir)
    lazy = list(dataset_sequences(data, 1, seed=2, lazy=True))
    assert not any(seq.built for seq in lazy)
    eager = list(dataset_sequences(data, 1, seed=2, lazy=False))
    assert all(seq.built for seq in eager)
    for a, b in zip(lazy, eager, strict=True):
        assert np.array_equal(a.actions, b.actions) and a.terminated == b.terminated
        assert len(a.observations) == len(b.observations)
        for x, y in zip(a.observations, b.observations):
            assert x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)
    # the default: lazy under torchrun (WORLD_SIZE > 1), eager in a single process
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert not next(iter(dataset_sequences(data, 0))).built
    monkeypatch.setenv("WORLD_SIZE", "1")
    assert next(iter(dataset_sequences(data, 0))).built


def test_each_rank_rebuilds_only_its_share(episodes):
    world = 2
    for rank in range(world):
        lazies = [EpisodeSequence(_counting(ep.observations)[0], ep.actions, ep.rewards, ep.terminated)
                  for ep in episodes]
        groups = list(episode_groups(lazies, 10))
        assert not any(seq.built for seq in lazies)  # grouping uses the lengths only
        assert {len(group) for group in groups} >= {1, 2}
        for group in groups:
            share, normalizer = rank_share(group, rank, world)
            make_sequence_batch(share)
            owned = rank_shares(group, world)[rank]
            if owned:
                assert share == owned and normalizer == sum(len(s.actions) for s in group) / world
            else:  # borrows the shortest episode, at zero weight
                assert share == [min(group, key=lambda s: len(s.actions))] and normalizer == float("inf")
            assert [seq.built for seq in group] == [any(seq is s for s in share) for seq in group]


def test_shares_split_each_group_longest_first_into_balanced_disjoint_parts():
    def episode(steps: int) -> EpisodeSequence:
        return EpisodeSequence([{}] * (steps + 1), np.zeros(steps, np.int64), np.zeros(steps, np.float32), True)

    group = [episode(n) for n in (100, 95, 90, 10, 5)]
    shares = rank_shares(group, 2)
    # longest first to the lighter process: 100 -> 0, 95 -> 1, 90 -> 1, 10 -> 0, 5 -> 0: 115 and 185
    # decisions, where the round-robin split group[rank::2] gave 195 and 105
    assert [[len(e.actions) for e in share] for share in shares] == [[100, 10, 5], [95, 90]]
    assert sorted(map(id, shares[0] + shares[1])) == sorted(map(id, group))
    assert rank_shares(group[:1], 2) == [[group[0]], []]


# ----------------------------------------------------------------------------- normalised losses
def _grads(net):
    return {name: p.grad.clone() for name, p in net.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("policy_learning", [False, True])
def test_the_average_of_the_shares_gradients_is_the_whole_batch_gradient(episodes, policy_learning):
    torch.manual_seed(0)
    net = OffRIPPNet()
    target = copy.deepcopy(net)
    with torch.no_grad():
        target.q.mlp[-1].bias.add_(0.5)
    config = OffRIPPConfig()
    for group in (episodes[:3], episodes[3:4]):  # three episodes; one (rank 1 has none)
        world = 2
        net.zero_grad()
        whole = offripp_losses(net, target, config, make_sequence_batch(group), policy_learning)
        whole["loss"].backward()
        expected = _grads(net)
        net.zero_grad()
        parts = []
        for rank in range(world):
            share, normalizer = rank_share(group, rank, world)
            losses = offripp_losses(net, target, config, make_sequence_batch(share), policy_learning, normalizer)
            (losses["loss"] / world).backward()  # what DDP's gradient average does
            parts.append(losses)
        got = _grads(net)
        assert got.keys() == expected.keys()  # the Q head gets no gradient while pre-training
        assert (not policy_learning) == all(not name.startswith("q.") for name in got)
        for name in expected:
            torch.testing.assert_close(got[name], expected[name], atol=1e-7, rtol=1e-4)
        for key in whole:
            total = sum(part[key] for part in parts) / world
            assert total.item() == pytest.approx(whole[key].item(), rel=1e-5, abs=1e-7)


def test_normalizer_none_is_the_plain_mean(episodes):
    torch.manual_seed(1)
    net = OffRIPPNet()
    batch = make_sequence_batch(episodes[:2])
    plain = offripp_losses(net, net, OffRIPPConfig(), batch, True)
    summed = offripp_losses(net, net, OffRIPPConfig(), batch, True, normalizer=batch.num_transitions)
    for key in plain:
        assert summed[key].item() == pytest.approx(plain[key].item(), rel=1e-5, abs=1e-7)


# ----------------------------------------------------------------------------- end to end
def _read_log(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


@needs_gloo
def test_torchrun_two_processes_match_one_process(dataset_dir, tmp_path, run_clean):
    config = tmp_path / "offripp.json"
    config.write_text(json.dumps(TRAIN))
    # the batches cover the cases: one episode (a rank borrows one at zero weight), two, three
    data = OfflineDataset(dataset_dir)
    sizes = {len(group) for epoch in range(EPOCHS)
             for group in episode_groups(dataset_sequences(data, epoch, 0, lazy=True), TRAIN["batch_transitions"])}
    assert {1, 2, 3} <= sizes
    train = ["-m", "offripp.cli", "train", "--algo", "offripp", "--dataset", str(dataset_dir), "--config", str(config),
             "--epochs", str(EPOCHS), "--threads", "1", "--quiet"]
    one, two = tmp_path / "A", tmp_path / "B"
    run_clean([sys.executable, *train, "--out", str(one)], tmp_path)
    run_clean([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
          *train, "--out", str(two)], tmp_path)

    for run in (one, two):
        assert sorted(p.name for p in run.iterdir()) == ["config.json", "log.csv", "model.pt"]
    assert json.loads((one / "config.json").read_text()) == json.loads((two / "config.json").read_text())
    a = torch.load(one / "model.pt", weights_only=True)
    b = torch.load(two / "model.pt", weights_only=True)
    assert a["steps"] == b["steps"] == 9 and a["transitions"] == b["transitions"]
    assert a["model"].keys() == b["model"].keys()
    for name in a["model"]:
        assert torch.allclose(a["model"][name], b["model"][name], atol=1e-5, rtol=1e-4), name
    rows_a, rows_b = _read_log(one / "log.csv"), _read_log(two / "log.csv")
    assert len(rows_a) == len(rows_b) == 9
    for ra, rb in zip(rows_a, rows_b):
        for key in ("step", "epoch", "phase", "transitions"):
            assert ra[key] == rb[key]
        for key in ("nll", "td", "q_mean"):
            x, y = float(ra[key]), float(rb[key])
            assert (np.isnan(x) and np.isnan(y)) or y == pytest.approx(x, rel=1e-4, abs=1e-6), (key, ra, rb)
    assert [r["phase"] for r in rows_b] == ["pretrain"] * 3 + ["policy"] * 6
