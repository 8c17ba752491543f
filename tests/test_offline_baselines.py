"""The offline baselines of paper Sec. V-C: behaviour cloning (offripp.algos.bc) and CAtNIPP's
PPO run on a dataset (offripp.algos.ppo_offline). Hand-checked advantages, returns and LSTM
states of ``batch_as_rollout`` against the network run step by step; BC's NLL against a
step-by-step reference and its decrease under training. Tiny greedy dataset (8 episodes,
30-node graphs); a few seconds of CPU."""

from __future__ import annotations

import csv
import math

import pytest
import torch

from offripp.algos.bc import BCConfig, bc_loss, train_bc
from offripp.algos.ppo import PPOConfig, ppo_preset
from offripp.algos.ppo_offline import batch_as_rollout, train_ppo_offline
from offripp.config import ConfigError
from offripp.data.reader import OfflineDataset
from offripp.data.sequences import EpisodeSequence, dataset_sequences
from offripp.nets.batch import make_sequence_batch
from offripp.nets import CatnippNet, observations_to_input
from offripp.nets.checkpoint import load_checkpoint, load_model_state

@pytest.fixture(scope="module")
def episodes(tiny_greedy_dataset):
    return list(dataset_sequences(OfflineDataset(tiny_greedy_dataset), 0, shuffle=False))


def _prefix(episode: EpisodeSequence, steps: int) -> EpisodeSequence:
    """The first ``steps`` decisions as a truncated episode (its last state is not the destination)."""
    assert steps < len(episode.actions)
    return EpisodeSequence(episode.observations[: steps + 1], episode.actions[:steps], episode.rewards[:steps], False)


@torch.no_grad()
def _step_by_step(net: CatnippNet, observations):
    """(values V(s_0..s_T), pre-step hidden states, pre-step cells, log-probs), LSTM from zeros."""
    hidden, cell = net.initial_state(1)
    values, hiddens, cells, log_probs = [], [], [], []
    for obs in observations:
        x = observations_to_input([obs], hidden, cell)
        lp, value, out = net(x)
        values.append(float(value[0]))
        hiddens.append(hidden[0].clone())
        cells.append(cell[0].clone())
        log_probs.append(lp[0])
        hidden, cell = out.hidden, out.cell
    return values, hiddens, cells, log_probs


# ----------------------------------------------------------------------------- ppo-offline
@pytest.mark.parametrize("gamma, reward_scale", [(1.0, 1.0), (0.9, 1.0), (1.0, 0.01)])
def test_batch_as_rollout_by_hand(episodes, gamma, reward_scale):
    chosen = [episodes[1], _prefix(episodes[6], 4), episodes[7]]  # terminated, truncated, terminated
    batch = make_sequence_batch(chosen)
    torch.manual_seed(3)
    net = CatnippNet()
    with torch.no_grad():
        net.value.bias.fill_(0.7)  # values clearly away from 0: a missing bootstrap would show
    x, actions, advantages, returns = batch_as_rollout(net, batch, gamma, reward_scale)
    row = 0
    for episode in chosen:
        values, hiddens, cells, _ = _step_by_step(net, episode.observations)
        T = len(episode.actions)
        rewards = [reward_scale * float(r) for r in torch.as_tensor(episode.rewards, dtype=torch.float32)]
        for t in range(T):
            last = t == T - 1
            next_value = 0.0 if last and episode.terminated else values[t + 1]
            assert advantages[row].item() == pytest.approx(rewards[t] + gamma * next_value - values[t], abs=1e-5)
            expected_return = sum(gamma ** (j - t) * rewards[j] for j in range(t, T))
            if not episode.terminated:
                expected_return += gamma ** (T - t) * values[T]
            assert returns[row].item() == pytest.approx(expected_return, abs=1e-5)
            assert int(actions[row]) == int(episode.actions[t])
            # the LSTM state *before* decision t, zeros at t = 0
            assert torch.allclose(x.hidden[row], hiddens[t], atol=1e-5)
            assert torch.allclose(x.cell[row], cells[t], atol=1e-5)
            if t == 0:
                assert not x.hidden[row].any() and not x.cell[row].any()
            obs = episode.observations[t]
            assert torch.equal(x.node_features[row], torch.as_tensor(obs["node_features"]))
            assert torch.equal(x.action_mask[row], torch.as_tensor(obs["action_mask"] > 0))
            assert int(x.current[row]) == obs["current_node"]
            row += 1
    assert row == len(actions) == batch.num_transitions
    # one LSTM step from the stored pre-step states reproduces the sequence's values
    with torch.no_grad():
        _, values_again, _ = net(x)
    expected = [v for episode in chosen for v in _step_by_step(net, episode.observations)[0][:-1]]
    assert values_again.tolist() == pytest.approx(expected, abs=1e-5)


def test_ppo_offline_trains_and_writes_a_catnipp_checkpoint(episodes, tmp_path):
    config = ppo_preset("quick").replace(batch_size=32, epochs=2)
    total = sum(len(e.actions) for e in episodes)
    path = train_ppo_offline(config, lambda epoch: episodes, tmp_path / "run", total, epochs=1.0, progress=False)
    payload = load_checkpoint(path, CatnippNet.architecture)
    load_model_state(CatnippNet(), payload, path)
    assert payload["algo"] == "ppo-offline" and payload["transitions"] == total
    with (tmp_path / "run" / "log.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert rows and int(rows[-1]["transitions"]) == total
    assert all(float(r["policy_loss"]) == float(r["policy_loss"]) for r in rows)  # no NaN


def test_ppo_offline_refuses_behaviour_old_logp(episodes, tmp_path):
    """The dataset batches carry no behaviour log-probabilities: 'behaviour' would silently
    use zeros (probability 1) as the old policy."""
    config = PPOConfig(old_logp="behaviour")
    with pytest.raises(ConfigError, match="old_logp"):
        train_ppo_offline(config, lambda epoch: episodes, tmp_path / "run", 10, progress=False)


# ----------------------------------------------------------------------------- BC
def test_bc_loss_matches_a_step_by_step_reference(episodes):
    chosen = episodes[:3]
    torch.manual_seed(1)
    net = CatnippNet()
    loss = bc_loss(net, make_sequence_batch(chosen))
    terms = []
    for episode in chosen:
        _, _, _, log_probs = _step_by_step(net, episode.observations)
        terms.extend(-float(log_probs[t][int(a)]) for t, a in enumerate(episode.actions))
    assert loss.item() == pytest.approx(sum(terms) / len(terms), abs=1e-5)


def test_bc_reduces_its_nll_on_a_fixed_batch(episodes):
    batch = make_sequence_batch(episodes[:4])
    torch.manual_seed(0)
    net = CatnippNet()
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    initial = bc_loss(net, batch).item()
    for _ in range(20):
        loss = bc_loss(net, batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    final = bc_loss(net, batch).item()
    assert final < initial
    assert final < 0.9 * initial  # a clear decrease, not noise


def test_train_bc_writes_log_and_checkpoint(episodes, tmp_path):
    total = sum(len(e.actions) for e in episodes)
    path = train_bc(BCConfig(epochs=2.0, batch_transitions=20, lr=1e-3), lambda epoch: episodes, tmp_path / "run",
                    total, progress=False)
    payload = load_checkpoint(path, CatnippNet.architecture)
    assert payload["algo"] == "bc" and payload["transitions"] == 2 * total
    with (tmp_path / "run" / "log.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r["step"]) for r in rows] == list(range(1, len(rows) + 1))
    assert int(rows[-1]["transitions"]) == 2 * total
    assert {int(r["epoch"]) for r in rows} == {0, 1}


def test_bc_weight_average_is_the_moving_average_of_the_trained_weights(episodes, tmp_path):
    """With weight_average d the model after update n is A_n = d A_{n-1} + (1 - d) W_n from the
    starting weights A_0 = W_0, where W_n are the weights of the same training without the
    average (kept as a snapshot after every update): the average never feeds back into the
    training, whose logged NLLs are the plain run's."""
    from offripp.algos.trainer import FitOptions, seed_everything

    total = sum(len(e.actions) for e in episodes)
    plain = BCConfig(epochs=1.0, batch_transitions=20, lr=1e-3, threads=1)
    averaged = plain.replace(weight_average=0.75)
    every_step = FitOptions(progress=False, snapshot_every_steps=1)
    train_bc(plain, lambda epoch: episodes, tmp_path / "plain", total, options=every_step)
    path = train_bc(averaged, lambda epoch: episodes, tmp_path / "averaged", total, options=every_step)

    seed_everything(plain.seed)  # what the fit loop does before building the network
    start = {name: value.double() for name, value in CatnippNet().state_dict().items()}
    snapshots = sorted((tmp_path / "plain" / "snapshots").glob("step*.pt"))
    assert len(snapshots) >= 3
    expected = dict(start)
    for snapshot in snapshots:
        trained = load_checkpoint(snapshot)["model"]
        expected = {name: 0.75 * expected[name] + 0.25 * trained[name].double() for name in expected}
    model = load_checkpoint(path)["model"]
    last_plain = load_checkpoint(snapshots[-1])["model"]
    for name, value in model.items():
        torch.testing.assert_close(value.double(), expected[name], rtol=0, atol=1e-6)
    moved = [name for name in model if not torch.equal(start[name].float(), last_plain[name])]
    assert moved and any(not torch.allclose(model[name], last_plain[name], atol=1e-6) for name in moved)
    with (tmp_path / "plain" / "log.csv").open() as a, (tmp_path / "averaged" / "log.csv").open() as b:
        assert [r["nll"] for r in csv.DictReader(a)] == [r["nll"] for r in csv.DictReader(b)]
    with pytest.raises(ConfigError, match="weight_average"):
        BCConfig(weight_average=1.0).validate()


def test_bc_losses_offset_and_saturation_by_hand():
    """bc_losses on a stub network whose decision and slot embeddings are given: the pointer
    scores are (q . k_j) / sqrt(2) with identity weights, checked against numbers by hand."""
    from types import SimpleNamespace

    from offripp.algos.bc import bc_losses
    from offripp.nets.catnipp import PointerHead

    pointer = PointerHead(dim=2)
    with torch.no_grad():
        pointer.w_query.copy_(torch.eye(2))
        pointer.w_key.copy_(torch.eye(2))
    root2 = math.sqrt(2.0)
    # Decision 0: scores (1, 0, 4) / sqrt(2) on slots (allowed, allowed, masked); decision 1:
    # scores (3, 4) (allowed, allowed) and a masked 0; decision 2 is padding.
    decision = torch.tensor([[1.0, 0.0], [root2, 0.0], [5.0, 5.0]])
    slots = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [4.0, 0.0]],
                          [[3.0, 0.0], [4.0, 0.0], [0.0, 0.0]],
                          [[1.0, 1.0], [1.0, 1.0], [1.0, 1.0]]])
    mask = torch.tensor([[True, True, False], [True, True, False], [True, True, True]])
    trunk = SimpleNamespace(forward_sequence=lambda *args: SimpleNamespace(decision=decision, slots=slots))
    net = SimpleNamespace(trunk=trunk, pointer=pointer)
    batch = SimpleNamespace(x=SimpleNamespace(action_mask=mask), steps=3, encoded_rows=None, encoded_index=None,
                            step_valid=torch.tensor([[True, True, False]]), target_probs=None,
                            actions=torch.tensor([[0, 1, 0]]))
    terms = bc_losses(net, batch, offset_penalty=0.5)
    # offsets: ((1/sqrt2 + 0) / 2)^2 = 1/8 and ((3 + 4) / 2)^2 = 12.25; mean 6.1875
    assert terms["offset"].item() == pytest.approx((0.125 + 12.25) / 2)
    # saturated (|score| > 2 among allowed): none of decision 0, both of decision 1
    assert terms["saturated"].item() == pytest.approx(0.5)

    def nll(scores, action):
        logits = [10 * math.tanh(s) for s in scores]
        return -(logits[action] - math.log(sum(math.exp(v) for v in logits)))

    expected = (nll([1 / root2, 0.0], 0) + nll([3.0, 4.0], 1)) / 2
    assert terms["nll"].item() == pytest.approx(expected, rel=1e-5)
    assert terms["loss"].item() == pytest.approx(expected + 0.5 * 6.1875, rel=1e-5)
    assert bc_losses(net, batch)["loss"].item() == pytest.approx(expected, rel=1e-5)  # no penalty: the NLL
    # the same sums divided by a normalizer (data-parallel ranks)
    assert bc_losses(net, batch, normalizer=4.0)["offset"].item() == pytest.approx((0.125 + 12.25) / 4)


def test_bc_logit_mse_by_hand():
    """score_loss="logit_mse" on the stub network of the test above, soft targets given: the
    centred clipped logits against the centred relative log-probabilities, by hand."""
    from types import SimpleNamespace

    from offripp.algos.bc import bc_losses, logit_targets
    from offripp.nets.catnipp import PointerHead

    pointer = PointerHead(dim=2)
    with torch.no_grad():
        pointer.w_query.copy_(torch.eye(2))
        pointer.w_key.copy_(torch.eye(2))
    root2 = math.sqrt(2.0)
    # decision 0: scores (1, 0, -) on (allowed, allowed, masked); decision 1: (0.5, 0, 0), all
    # allowed; decision 2 is padding (junk scores and targets that must not count)
    decision = torch.tensor([[1.0, 0.0], [root2 / 2, 0.0], [3.0, -2.0]])
    slots = torch.tensor([[[root2, 0.0], [0.0, 1.0], [4.0, 0.0]],
                          [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]],
                          [[1.0, 1.0], [2.0, 0.0], [0.0, 3.0]]])
    mask = torch.tensor([[True, True, False], [True, True, True], [True, True, True]])
    # targets: decision 0 gives slot 1 e^-2 of slot 0's weight; decision 1 scores slot 0 and
    # slot 1 at e^-12 of its weight (below the floor: -10) and slot 2 not at all (the floor),
    # so its best slot's probability is below 1 and only the ratio to it counts
    w, tiny = math.exp(-2.0), math.exp(-12.0)
    targets = torch.tensor([[[1 / (1 + w), w / (1 + w), 0.0], [1 / (1 + tiny), tiny / (1 + tiny), 0.0],
                             [0.2, 0.3, 0.5]]])
    trunk = SimpleNamespace(forward_sequence=lambda *args: SimpleNamespace(decision=decision, slots=slots))
    net = SimpleNamespace(trunk=trunk, pointer=pointer)
    batch = SimpleNamespace(x=SimpleNamespace(action_mask=mask), steps=3, encoded_rows=None, encoded_index=None,
                            step_valid=torch.tensor([[True, True, False]]), target_probs=targets,
                            actions=torch.tensor([[0, 0, 2]]))
    # relative log-probabilities (0, -2) -> centred (1, -1); (0, -10, -10) -> (20/3, -10/3, -10/3)
    got = logit_targets(targets[0, :2], mask[:2])
    assert got.flatten().tolist() == pytest.approx([1.0, -1.0, 0.0, 20 / 3, -10 / 3, -10 / 3], rel=1e-5)
    # a best slot well below probability 1 gives the same targets (only ratios count), and
    # the floor applies to a small positive probability as to 0
    halved = torch.tensor([[0.5, 0.5 * tiny, 0.0]])
    assert logit_targets(halved, mask[1:2]).flatten().tolist() == pytest.approx([20 / 3, -10 / 3, -10 / 3],
                                                                                 rel=1e-5)
    terms = bc_losses(net, batch, score_loss="logit_mse")
    # logits 10 tanh(score): decision 0 (10 tanh 1, 0) centred +-5 tanh 1; decision 1 (10 tanh 0.5, 0, 0)
    a = 5 * math.tanh(1.0)
    first = ((a - 1) ** 2 + (-a + 1) ** 2) / 2
    b = 10 * math.tanh(0.5)
    c = [b - b / 3, -b / 3, -b / 3]
    second = sum((x - y) ** 2 for x, y in zip(c, [20 / 3, -10 / 3, -10 / 3])) / 3
    assert terms["logit_mse"].item() == pytest.approx((first + second) / 2, rel=1e-5)
    assert terms["loss"].item() == pytest.approx(terms["logit_mse"].item())
    # summed over the real decisions and divided by a normalizer, as the other terms
    assert bc_losses(net, batch, normalizer=4.0, score_loss="logit_mse")["logit_mse"].item() == pytest.approx(
        (first + second) / 4, rel=1e-5)
    # without soft targets the labels are one-hots: decision 0 as above but (0, -10) -> (5, -5)
    # and decision 1 (0, -10, -10) as above
    hard = SimpleNamespace(**{**vars(batch), "target_probs": None})
    first_hard = ((a - 5) ** 2 + (-a + 5) ** 2) / 2
    assert bc_losses(net, hard, score_loss="logit_mse")["logit_mse"].item() == pytest.approx(
        (first_hard + second) / 2, rel=1e-5)
    assert "logit_mse" not in bc_losses(net, batch)  # the default fits the cross-entropy
    with pytest.raises(ConfigError, match="score_loss"):
        BCConfig(score_loss="hinge").validate()

    # score_loss="good_set": minus the log of the probability summed over the slots whose
    # target is at least e^-1 of the best. Decision 0 with slot 1 at e^-0.5 of slot 0: both
    # allowed slots are good, the set holds all the probability and costs 0. Decision 1 with
    # targets (0.6, 0.3, 0.1): slot 1 is good (1/2 of the best), slot 2 (1/6) is not. Its
    # logits are (10 tanh 0.5, 0, 0).
    v = math.exp(-0.5)
    sets = torch.tensor([[[1 / (1 + v), v / (1 + v), 0.0], [0.6, 0.3, 0.1], [0.2, 0.3, 0.5]]])
    good = bc_losses(net, SimpleNamespace(**{**vars(batch), "target_probs": sets}), score_loss="good_set")
    e = math.exp(b)
    assert good["good_set_nll"].item() == pytest.approx((0.0 - math.log((e + 1) / (e + 2))) / 2, rel=1e-5)
    assert good["loss"].item() == pytest.approx(good["good_set_nll"].item())
    # with hard labels the set is the label: the NLL itself
    hard_good = bc_losses(net, hard, score_loss="good_set")
    assert hard_good["good_set_nll"].item() == pytest.approx(hard_good["nll"].item(), rel=1e-6)
