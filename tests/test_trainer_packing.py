"""Packing (only real observations through the encoder, see CatnippTrunk.forward_sequence)
gives the losses and gradients of the padded batch to float32 rounding, for OffRIPP's two
phases, BC and offline PPO's rollout."""

from __future__ import annotations

import copy

import pytest
import torch

from offripp.algos.bc import bc_loss
from offripp.algos.offripp import OffRIPPConfig, offripp_losses
from offripp.nets.offripp import OffRIPPNet
from offripp.algos.ppo_offline import batch_as_rollout
from offripp.data.reader import OfflineDataset
from offripp.data.sequences import dataset_sequences
from offripp.nets.batch import make_sequence_batch
from offripp.nets import CatnippNet

RTOL = 1e-5


@pytest.fixture(scope="module")
def episodes(tiny_greedy_dataset):
    chosen = list(dataset_sequences(OfflineDataset(tiny_greedy_dataset), 0, shuffle=False))[:4]
    assert len({len(e.actions) for e in chosen}) > 1, "the batch must have padding"
    return chosen


def _close(a: torch.Tensor, b: torch.Tensor) -> bool:
    return torch.allclose(a, b, rtol=RTOL, atol=1e-6)


def test_packing_encodes_each_real_observation_once(episodes):
    batch = make_sequence_batch(episodes)
    lengths = [len(e.actions) for e in episodes]
    assert len(batch.encoded_rows) == sum(t + 1 for t in lengths) < len(episodes) * (max(lengths) + 1)
    # every row points at its own observation (padding: the episode's last one)
    x = batch.x
    packed = x.node_features[batch.encoded_rows][batch.encoded_index]
    assert torch.equal(packed, x.node_features)


@pytest.mark.parametrize("policy_learning", [False, True])
def test_offripp_losses_and_gradients_match_the_padded_batch(episodes, policy_learning):
    torch.manual_seed(0)
    net = OffRIPPNet()
    target = copy.deepcopy(net)
    with torch.no_grad():  # a target that differs from the online network
        for p in target.parameters():
            p.add_(0.01 * torch.randn_like(p))
    config = OffRIPPConfig(gamma=0.9)
    results = []
    for pack in (False, True):
        net.zero_grad()
        losses = offripp_losses(net, target, config, make_sequence_batch(episodes, pack=pack), policy_learning)
        losses["loss"].backward()
        results.append(({k: v.detach() for k, v in losses.items()},
                        {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}))
    (padded, grads_padded), (packed, grads_packed) = results
    assert padded.keys() == packed.keys()
    for name in padded:
        assert _close(padded[name], packed[name]), name
    assert grads_padded.keys() == grads_packed.keys()
    for name in grads_padded:
        assert _close(grads_padded[name], grads_packed[name]), name


def test_bc_loss_and_ppo_rollout_match_the_padded_batch(episodes):
    torch.manual_seed(1)
    net = CatnippNet()
    padded, packed = make_sequence_batch(episodes, pack=False), make_sequence_batch(episodes)
    assert _close(bc_loss(net, padded), bc_loss(net, packed))
    (x_a, *rest_a), (x_b, *rest_b) = batch_as_rollout(net, padded, 0.95), batch_as_rollout(net, packed, 0.95)
    assert _close(x_a.hidden, x_b.hidden) and _close(x_a.cell, x_b.cell)
    for a, b in zip(rest_a, rest_b):
        assert _close(a, b)


@pytest.mark.parametrize("algo", ["offripp", "bc"])
def test_micro_batches_accumulate_the_whole_batch_gradient_and_losses(episodes, algo):
    from offripp.algos.bc import BC, BCConfig
    from offripp.algos.offripp import OffRIPP
    from offripp.algos.trainer import Parallel, Progress

    parallel = Parallel(1, 0, torch.device("cpu"), False)
    results = []
    for micro in (None, 1):
        # lr 0 and no clipping: the update leaves its accumulated gradient in .grad
        algorithm = (OffRIPP(OffRIPPConfig(lr=0.0, grad_clip=1e9, pretrain_steps=0)) if algo == "offripp"
                     else BC(BCConfig(lr=0.0, grad_clip=1e9)))
        torch.manual_seed(0)
        algorithm.build(parallel)
        batches, normalizer = parallel.batches(episodes, micro)
        assert len(batches) == (1 if micro is None else len(episodes))
        values = algorithm.update(batches, normalizer, Progress(step=1, seen=0, budget=1, epoch=0))
        grads = {n: p.grad.clone() for n, p in algorithm.network().named_parameters() if p.grad is not None}
        results.append((values, grads))
    (whole, grads_whole), (micro, grads_micro) = results
    for name in whole:
        if name != "phase":
            assert micro[name] == pytest.approx(whole[name], rel=RTOL), name
    assert grads_whole.keys() == grads_micro.keys()
    for name in grads_whole:
        assert _close(grads_whole[name], grads_micro[name]), name
