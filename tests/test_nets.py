"""The CAtNIPP network and its checkpoints.

Network: shapes and the policy distribution on real observations of two graph sizes (the
padding path), padding never leaking into a sample's output, fused vs plain attention, a
loop-over-heads reference attention, the tanh clip of the pointer, the LSTM state, the Q
head and the parameter count of docs/design/catnipp-reference.md §5.

Checkpoints: round trip, clear ``CheckpointError`` (naming the file) for every kind of bad
file, atomic writes.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

from _helpers import lstm_states, perturb_layer_norms, random_walk  # tests/ is on sys.path under pytest
from offripp.envs.light import LightIntensityEnv
from offripp.nets import Catnipp3DNet, CatnippNet, MultiHeadAttention, QHead, observations_to_input
from offripp.nets.offripp import OffRIPPNet
from offripp.nets.catnipp import LOGIT_CLIP
from offripp.nets.checkpoint import (CHECKPOINT_FORMAT, CheckpointError, load_checkpoint, load_model_state,
                                     save_checkpoint)

D, K = 128, 20


# ---------------------------------------------------------------- fixtures
def _episode_observations(num_nodes: int, seed: int, steps: int, budget: float | None = None) -> list[dict]:
    """Observations along a random feasible walk (each one a different decision)."""
    kwargs = {"budget": budget, "start": (0.0, 0.0), "destination": (1.0, 1.0)} if budget else {}
    env = LightIntensityEnv(num_nodes=num_nodes, k=K, budget_range=(2.0, 3.0), invalid_action="raise", **kwargs)
    return random_walk(env, seed, steps)


@pytest.fixture(scope="module")
def observations() -> list[dict]:
    """Six observations from graphs of 32 and 42 nodes; the tight-budget episode has masked
    neighbour slots besides slot 0."""
    obs = _episode_observations(30, seed=1, steps=2)[:3]
    obs += _episode_observations(40, seed=2, steps=2, budget=1.75)[:3]
    sizes = {len(o["node_features"]) for o in obs}
    assert sizes == {32, 42}
    assert any(o["action_mask"][1:].min() == 0 for o in obs), "want some budget-masked slots"
    return obs


@pytest.fixture(scope="module")
def net() -> CatnippNet:
    """A network whose LayerNorms are not at their (identical) defaults, so that swapping
    one for another would show."""
    torch.manual_seed(0)
    return perturb_layer_norms(CatnippNet().eval())


def _states(batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    return lstm_states(batch, D, seed)


# ---------------------------------------------------------------- policy outputs
def test_output_shapes_and_policy_on_padded_batch(net, observations):
    hidden, cell = _states(len(observations))
    x = observations_to_input(observations, hidden, cell)
    assert x.node_features.shape == (6, 42, 4) and x.pos_encoding.shape == (6, 42, 32)
    assert x.node_valid is not None and x.node_valid.sum(1).tolist() == [32, 32, 32, 42, 42, 42]
    with torch.no_grad():
        log_probs, value, out = net(x)
    assert log_probs.shape == (6, K) and value.shape == (6,)
    assert out.decision.shape == (6, D) and out.slots.shape == (6, K, D)
    assert out.hidden.shape == (6, D) and out.cell.shape == (6, D)
    probs = log_probs.exp()
    torch.testing.assert_close(probs.sum(-1), torch.ones(6), atol=1e-5, rtol=0)
    mask = torch.as_tensor(np.stack([o["action_mask"] for o in observations]) > 0)
    assert torch.equal(x.action_mask, mask)
    assert not mask[:, 0].any(), "slot 0 (the node itself) must always be masked"
    assert (probs[~mask] < 1e-3).all()
    assert (probs[:, 0] < 1e-3).all()
    draws = torch.multinomial(probs, 2000, replacement=True, generator=torch.Generator().manual_seed(0))
    assert mask.gather(1, draws).all(), "a masked slot was sampled"


def test_padding_does_not_leak(net, observations):
    """Each sample of a padded mixed-size batch equals that sample run alone (no padding)."""
    hidden, cell = _states(len(observations), seed=1)
    with torch.no_grad():
        log_probs, value, out = net(observations_to_input(observations, hidden, cell))
        for i, obs in enumerate(observations):
            alone = observations_to_input([obs], hidden[i:i + 1], cell[i:i + 1])
            assert alone.node_valid is None
            lp, v, o = net(alone)
            torch.testing.assert_close(lp[0], log_probs[i], atol=1e-5, rtol=0)
            torch.testing.assert_close(v[0], value[i], atol=1e-5, rtol=0)
            torch.testing.assert_close(o.decision[0], out.decision[i], atol=1e-5, rtol=0)
            torch.testing.assert_close(o.hidden[0], out.hidden[i], atol=1e-5, rtol=0)


def test_padding_values_are_ignored(net, observations):
    """Garbage in the padded rows of the small graphs changes nothing."""
    hidden, cell = _states(len(observations), seed=2)
    x = observations_to_input(observations, hidden, cell)
    with torch.no_grad():
        reference = net(x)[0]
        pad = ~x.node_valid
        x.node_features[pad] = 1e3
        x.pos_encoding[pad] = -7.0
        x.budget_feature[pad] = 5.0
        torch.testing.assert_close(net(x)[0], reference, atol=1e-5, rtol=0)


def test_masked_slots_do_not_influence_the_decision(net, observations):
    """The decoder attends only to allowed slots: re-pointing masked slots (slot 0 always,
    plus the budget-masked ones) at other nodes changes neither the decision embedding nor
    the policy."""
    hidden, cell = _states(len(observations), seed=6)
    x = observations_to_input(observations, hidden, cell)
    with torch.no_grad():
        log_probs, value, out = net(x)
        sizes = x.node_valid.sum(1)
        g = torch.Generator().manual_seed(0)
        other = (torch.rand(x.neighbor_slots.shape, generator=g) * sizes[:, None]).long()
        x.neighbor_slots = torch.where(x.action_mask, x.neighbor_slots, other)
        assert (x.neighbor_slots[:, 0] != x.current).any()
        log_probs2, value2, out2 = net(x)
    torch.testing.assert_close(out2.decision, out.decision, atol=1e-5, rtol=0)
    torch.testing.assert_close(log_probs2, log_probs, atol=1e-5, rtol=0)
    torch.testing.assert_close(value2, value, atol=1e-5, rtol=0)


def test_fused_and_plain_network_agree(net, observations):
    plain = CatnippNet(fused=False).eval()
    plain.load_state_dict(net.state_dict())
    hidden, cell = _states(len(observations), seed=3)
    x = observations_to_input(observations, hidden, cell)
    with torch.no_grad():
        a, b = net(x), plain(x)
    torch.testing.assert_close(a[0], b[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(a[1], b[1], atol=1e-5, rtol=0)
    torch.testing.assert_close(a[2].decision, b[2].decision, atol=1e-5, rtol=0)


# ---------------------------------------------------------------- attention
def reference_attention(mha: MultiHeadAttention, query, memory, key_mask=None) -> torch.Tensor:
    """Textbook multi-head attention with an explicit loop over heads; masked weights zeroed."""
    batch, lq, _ = query.shape
    out = torch.zeros(batch, lq, mha.dim, dtype=torch.float64)
    for h in range(mha.heads):
        q = query.double() @ mha.w_query[h].double()
        k = memory.double() @ mha.w_key[h].double()
        v = memory.double() @ mha.w_value[h].double()
        scores = q @ k.transpose(1, 2) / math.sqrt(mha.head_dim)
        if key_mask is not None:
            m = key_mask[:, None, :] if key_mask.dim() == 2 else key_mask
            m = m.expand_as(scores)
            scores = scores.masked_fill(~m, float("-inf"))
        weights = torch.softmax(scores, dim=-1)
        if key_mask is not None:
            weights = torch.where(m, weights, torch.zeros_like(weights))
        out += (weights @ v) @ mha.w_out[h].double()
    return out.to(query.dtype)


def reference_forward(net: CatnippNet, obs: dict, hidden: torch.Tensor, cell: torch.Tensor):
    """Design notes section 5, steps 1-10, written out for one observation in float64."""
    t = net.trunk
    f64 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)  # noqa: E731

    def linear(m, v):
        return v @ m.weight.double().T + m.bias.double()

    def layer_norm(m, v):
        mu, var = v.mean(-1, keepdim=True), v.var(-1, unbiased=False, keepdim=True)
        return (v - mu) / torch.sqrt(var + m.eps) * m.weight.double() + m.bias.double()

    def ffn(seq, v):
        return linear(seq[2], torch.relu(linear(seq[0], v)))

    features = f64(obs["node_features"])
    x = torch.cat([linear(t.destination_embedding, features[:1]), linear(t.node_embedding, features[1:])])
    x = x + linear(t.pos_embedding, f64(obs["pos_encoding"]))                                  # 1-2
    normed = layer_norm(t.encoder.norm1, x)
    h = x + reference_attention(t.encoder.attention, normed[None], normed[None])[0]            # 3
    enc = h + ffn(t.encoder.feed_forward, layer_norm(t.encoder.norm2, h))
    budget = f64(obs["budget_feature"])
    e = linear(t.budget_fusion, torch.cat([enc, budget, torch.full_like(budget, 0.4)], dim=1))  # 4
    current = int(obs["current_node"])
    memory = e[torch.as_tensor(obs["neighbors"][current])]                                     # 5
    lstm = t.lstm                                                                              # 6
    gates = (e[current] @ lstm.weight_ih.double().T + lstm.bias_ih.double()
             + hidden.double()[0] @ lstm.weight_hh.double().T + lstm.bias_hh.double())
    i, f, g, o = gates.chunk(4)
    c_new = torch.sigmoid(f) * cell.double()[0] + torch.sigmoid(i) * torch.tanh(g)
    h_new = torch.sigmoid(o) * torch.tanh(c_new)
    q = linear(t.query, torch.cat([h_new, e[0]]))                                              # 7
    mask = torch.as_tensor(obs["action_mask"] > 0)
    norm1 = t.decoder.norm1                                                                    # 8
    q1 = q + reference_attention(t.decoder.attention, layer_norm(norm1, q)[None, None],
                                 layer_norm(norm1, memory)[None], mask[None])[0, 0]
    q2 = q1 + ffn(t.decoder.feed_forward, layer_norm(t.decoder.norm2, q1))
    p = net.pointer                                                                            # 9
    u = 10 * torch.tanh((q2 @ p.w_query.double()) @ (memory @ p.w_key.double()).T / math.sqrt(D))
    log_probs = torch.log_softmax(u.masked_fill(~mask, -1e4), dim=0)
    value = linear(net.value, q2)[0]                                                           # 10
    return log_probs, value, h_new, c_new


def test_network_matches_reference_forward(net, observations):
    hidden, cell = _states(len(observations), seed=8)
    with torch.no_grad():
        log_probs, value, out = net(observations_to_input(observations, hidden, cell))
        for i, obs in enumerate(observations):
            ref_lp, ref_v, ref_h, ref_c = reference_forward(net, obs, hidden[i:i + 1], cell[i:i + 1])
            allowed = torch.as_tensor(obs["action_mask"] > 0)  # masked: ~-1e4, float32 spacing 1e-3
            torch.testing.assert_close(log_probs[i][allowed].double(), ref_lp[allowed], atol=1e-4, rtol=0)
            assert (log_probs[i][~allowed] < -1e3).all() and (ref_lp[~allowed] < -1e3).all()
            torch.testing.assert_close(value[i].double(), ref_v, atol=1e-4, rtol=0)
            torch.testing.assert_close(out.hidden[i].double(), ref_h, atol=1e-5, rtol=0)
            torch.testing.assert_close(out.cell[i].double(), ref_c, atol=1e-5, rtol=0)


@pytest.fixture(scope="module")
def attention_case():
    g = torch.Generator().manual_seed(7)
    query = torch.randn(3, 5, D, generator=g)
    memory = torch.randn(3, 9, D, generator=g)
    mask3 = torch.rand(3, 5, 9, generator=g) > 0.5
    mask3[0, 2] = False  # a fully masked query row
    mask3[1, 0] = True
    mask2 = torch.rand(3, 9, generator=g) > 0.4
    mask2[:, 0] = True
    return query, memory, mask2, mask3


@pytest.mark.parametrize("which", ["none", "2d", "3d"])
def test_attention_fused_plain_and_reference_agree(attention_case, which):
    query, memory, mask2, mask3 = attention_case
    mask = {"none": None, "2d": mask2, "3d": mask3}[which]
    torch.manual_seed(1)
    fused = MultiHeadAttention(fused=True)
    plain = MultiHeadAttention(fused=False)
    plain.load_state_dict(fused.state_dict())
    with torch.no_grad():
        a, b = fused(query, memory, mask), plain(query, memory, mask)
        ref = reference_attention(fused, query, memory, mask)
    assert a.shape == (3, 5, D)
    assert torch.isfinite(a).all() and torch.isfinite(b).all()
    torch.testing.assert_close(a, b, atol=1e-5, rtol=0)
    torch.testing.assert_close(a, ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(b, ref, atol=1e-5, rtol=0)
    if which == "3d":
        assert torch.equal(a[0, 2], torch.zeros(D)) and torch.equal(b[0, 2], torch.zeros(D))


def test_attention_init_and_validation():
    mha = MultiHeadAttention()
    assert mha.w_query.shape == (4, D, 32) and mha.w_out.shape == (4, 32, D)
    assert mha.w_query.abs().max() <= 1 / math.sqrt(32) and mha.w_out.abs().max() <= 1 / math.sqrt(D)
    with pytest.raises(ValueError, match="divisible"):
        MultiHeadAttention(dim=130, heads=4)


# ---------------------------------------------------------------- pointer, LSTM, Q head
def test_pointer_logits_clipped(net, observations):
    hidden, cell = _states(len(observations), seed=4)
    x = observations_to_input(observations, hidden, cell)
    with torch.no_grad():
        log_probs, _, out = net(x)
        p = net.pointer
        raw = torch.einsum("bd,bkd->bk", out.decision @ p.w_query, out.slots @ p.w_key) / math.sqrt(D)
        logits = LOGIT_CLIP * torch.tanh(raw)
        # Recomputed logits reproduce the policy, and they lie in [-10, 10].
        masked = logits.masked_fill(~x.action_mask, -1e4)
        torch.testing.assert_close(torch.log_softmax(masked, -1), log_probs, atol=1e-5, rtol=0)
        assert (logits[x.action_mask].abs() <= LOGIT_CLIP).all()
        # With huge pointer weights the raw scores explode but the clip holds: allowed
        # log-probabilities differ by at most 2 * 10.
        big = CatnippNet().eval()
        big.load_state_dict(net.state_dict())
        big.pointer.w_query.mul_(1e3)
        big_lp = big(x)[0]
    assert raw.abs().max() * 1e3 > 100
    assert torch.isfinite(big_lp).all()
    for row, mask in zip(big_lp, x.action_mask):
        allowed = row[mask]
        assert float(allowed.max() - allowed.min()) <= 2 * LOGIT_CLIP + 1e-4
        assert torch.isclose(allowed.exp().sum(), torch.tensor(1.0), atol=1e-5)


def test_lstm_state(net, observations):
    h0, c0 = net.initial_state(2)
    assert h0.shape == c0.shape == (2, D)
    assert torch.equal(h0, torch.zeros(2, D)) and torch.equal(c0, torch.zeros(2, D))
    assert h0.data_ptr() != c0.data_ptr()
    walk = observations[:3]  # three consecutive decisions of one episode
    hidden, cell = net.initial_state(1)
    seen = [hidden]
    with torch.no_grad():
        first_lp = None
        for obs in walk:
            lp, _, out = net(observations_to_input([obs], hidden, cell))
            first_lp = lp if first_lp is None else first_lp
            assert not torch.allclose(out.hidden, hidden) and not torch.allclose(out.cell, cell)
            hidden, cell = out.hidden, out.cell
            seen.append(hidden)
        # The state carries information: the first observation with a later state differs.
        later = net(observations_to_input([walk[0]], hidden, cell))[0]
    assert not torch.allclose(later, first_lp)
    for a in range(len(seen)):
        for b in range(a + 1, len(seen)):
            assert not torch.allclose(seen[a], seen[b])


def test_q_head_shape(net, observations):
    hidden, cell = _states(len(observations))
    with torch.no_grad():
        out = net.trunk(observations_to_input(observations, hidden, cell))
        q = QHead()(out.decision, out.slots)
    assert q.shape == (len(observations), K) and torch.isfinite(q).all()
    assert sum(p.numel() for p in QHead().parameters()) == (2 * D * 128 + 128) + (128 + 1)


def test_parameter_count_matches_design_notes():
    mha = 4 * D * D  # Q, K, V, out projections, no biases
    ffn = D * 512 + 512 + 512 * D + D
    layer_norms = 2 * (2 * D)
    layer = mha + ffn + layer_norms
    expected = {
        "destination_embedding": 4 * D + D,
        "node_embedding": 4 * D + D,
        "pos_embedding": 32 * D + D,
        "encoder": layer,
        "budget_fusion": (D + 2) * D + D,
        "lstm": 2 * (4 * D * D) + 2 * (4 * D),
        "query": 2 * D * D + D,
        "decoder": layer,
    }
    model = CatnippNet()
    for name, count in expected.items():
        assert sum(p.numel() for p in getattr(model.trunk, name).parameters()) == count, name
    assert sum(p.numel() for p in model.trunk.encoder.attention.parameters()) == mha
    assert sum(p.numel() for p in model.trunk.encoder.feed_forward.parameters()) == ffn
    assert sum(p.numel() for p in model.pointer.parameters()) == 2 * D * D
    assert sum(p.numel() for p in model.value.parameters()) == D + 1
    total = sum(expected.values()) + 2 * D * D + D + 1
    assert total == 615_681
    assert sum(p.numel() for p in model.parameters()) == total


# ---------------------------------------------------------------- checkpoints
def _payload(model: torch.nn.Module, architecture: str = CatnippNet.architecture) -> dict:
    return {"architecture": architecture, "model": model.state_dict(), "algo": "test"}


def test_checkpoint_round_trip(tmp_path, net, observations):
    path = save_checkpoint(_payload(net), tmp_path / "sub" / "model.pt")
    assert path.is_file() and not (tmp_path / "sub" / "model.pt.tmp").exists()
    payload = load_checkpoint(path, CatnippNet.architecture)
    assert payload["format"] == CHECKPOINT_FORMAT and payload["algo"] == "test"
    torch.manual_seed(123)
    other = CatnippNet().eval()
    load_model_state(other, payload, path)
    hidden, cell = _states(len(observations), seed=5)
    x = observations_to_input(observations, hidden, cell)
    with torch.no_grad():
        a, b = net(x), other(x)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    for key, value in net.state_dict().items():
        assert torch.equal(value, other.state_dict()[key])


def _bad_files(tmp_path, net) -> dict[str, tuple]:
    good = save_checkpoint(_payload(net), tmp_path / "good.pt")
    data = good.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    noise = tmp_path / "noise.pt"
    noise.write_bytes(np.random.default_rng(0).bytes(4096))
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    tensor_file = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), tensor_file)
    foreign = tmp_path / "foreign.pt"
    torch.save({"model": net.state_dict()}, foreign)  # a plain torch state file, no format
    wrong_arch = save_checkpoint(_payload(net, "offripp-q-v9"), tmp_path / "wrong_arch.pt")
    small = save_checkpoint(_payload(CatnippNet(dim=64)), tmp_path / "small.pt")
    state = net.state_dict()
    state.pop("value.bias")
    missing = save_checkpoint({"architecture": CatnippNet.architecture, "model": state}, tmp_path / "missing.pt")
    not_dict = save_checkpoint({"architecture": CatnippNet.architecture, "model": "weights"}, tmp_path / "str.pt")
    return {
        "missing file": (tmp_path / "nope.pt", "not found"),
        "truncated": (truncated, "not a readable checkpoint"),
        "random bytes": (noise, "not a readable checkpoint"),
        "empty": (empty, "not a readable checkpoint"),
        "tensor file": (tensor_file, "not an offripp checkpoint"),
        "foreign dict": (foreign, "not an offripp checkpoint"),
        "directory": (tmp_path, "not found"),
        "wrong architecture": (wrong_arch, "offripp-q-v9"),
        "mismatched weights": (small, "do not fit"),
        "missing key": (missing, "do not fit"),
        "model not a dict": (not_dict, "do not fit"),
    }


def test_bad_checkpoints_raise_checkpoint_error_naming_file(tmp_path, net):
    for case, (path, message) in _bad_files(tmp_path, net).items():
        with pytest.raises(CheckpointError) as err:
            payload = load_checkpoint(path, CatnippNet.architecture)
            load_model_state(CatnippNet(), payload, path)
        text = str(err.value)
        assert str(path) in text, (case, text)
        assert message in text, (case, text)
        assert isinstance(err.value, ValueError)  # the CLI shows ValueErrors without a traceback


def test_load_checkpoint_without_architecture_check(tmp_path, net):
    path = save_checkpoint(_payload(net, "offripp-q-v9"), tmp_path / "any.pt")
    assert load_checkpoint(path)["architecture"] == "offripp-q-v9"


def test_save_is_atomic(tmp_path, net, monkeypatch):
    path = tmp_path / "last.pt"
    save_checkpoint({**_payload(net), "round": 1}, path)
    before = path.read_bytes()
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]

    def failing_save(obj, handle, *args, **kwargs):
        handle.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", failing_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint({**_payload(net), "round": 2}, path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert load_checkpoint(path, CatnippNet.architecture)["round"] == 1
    assert not (tmp_path / "last.pt.tmp").exists(), "a failed save left its temporary file behind"
    # A later save overwrites cleanly.
    save_checkpoint({**_payload(net), "round": 3}, path)
    assert load_checkpoint(path)["round"] == 3
    assert sorted(os.listdir(tmp_path)) == ["last.pt"]


def test_forward_sequence_equals_step_by_step():
    """forward_sequence (encoder/decoder batched over time, LSTM stepped) == forward per step."""
    from offripp.envs.light import LightIntensityEnv
    from offripp.nets import CatnippNet, NetInput, observations_to_input

    torch.manual_seed(3)
    net = CatnippNet().eval()
    steps, batch = 4, 2
    sequences = []
    for b in range(batch):
        env = LightIntensityEnv(num_nodes=30, budget_range=(3.0, 3.0))
        obs, _ = env.reset(seed=b)
        seq = [obs]
        for _ in range(steps - 1):
            obs, *_ = env.step(int(np.flatnonzero(obs["action_mask"])[0]))
            seq.append(obs)
        sequences.append(seq)
    with torch.no_grad():
        expected = []
        for seq in sequences:
            hidden, cell = net.initial_state(1)
            for obs in seq:
                out = net.trunk(observations_to_input([obs], hidden, cell))
                hidden, cell = out.hidden, out.cell
                expected.append(out.decision[0])
        flat = [obs for seq in sequences for obs in seq]
        x = observations_to_input(flat, *net.initial_state(len(flat)))
        x = NetInput(**{**vars(x), "hidden": torch.zeros(batch, 128), "cell": torch.zeros(batch, 128)})
        got = net.trunk.forward_sequence(x, steps).decision
    torch.testing.assert_close(got, torch.stack(expected), atol=1e-5, rtol=1e-5)


# ---------------------------------------------------------------- rows needed
@pytest.mark.parametrize("kind", ["catnipp", "offripp"])
def test_rows_needed_equals_all_nodes(kind, observations):
    """The trunk computes the encoder past its keys and values only for the rows a decision
    reads (destination, current node, k slots): outputs and every parameter's gradient
    agree with the all-nodes encoder (the network as specified), on a padded batch of two
    graph sizes. 42 nodes > 22 rows, so the restricted path runs."""
    torch.manual_seed(5)
    model = perturb_layer_norms(CatnippNet() if kind == "catnipp" else OffRIPPNet())
    x = observations_to_input(observations, *_states(len(observations), seed=2))
    assert x.current.shape[0] == 6 and model.trunk.decision_rows(x).shape == (6, K + 2)
    results = {}
    for rows_needed in (True, False):
        model.trunk.rows_needed = rows_needed
        model.zero_grad()
        first, second, out = model(x)
        finite = torch.isfinite(second)  # OffRIPP's Q is -inf at masked slots
        loss = first.sum() + second[finite].square().sum() + out.hidden.sum() + out.cell.square().sum()
        loss.backward()
        results[rows_needed] = ([first, second.masked_fill(~finite, 0.0), out.decision, out.hidden, out.cell],
                                {name: p.grad.clone() for name, p in model.named_parameters()})
    model.trunk.rows_needed = True
    for fast, full in zip(results[True][0], results[False][0]):
        torch.testing.assert_close(fast, full, atol=1e-5, rtol=1e-5)
    gradients_fast, gradients_full = results[True][1], results[False][1]
    assert gradients_fast.keys() == gradients_full.keys()
    for name in gradients_fast:
        torch.testing.assert_close(gradients_fast[name], gradients_full[name], atol=1e-4, rtol=1e-4, msg=name)
    # The encoder's feed-forward gets a gradient from the needed rows only, and it is not zero.
    assert gradients_fast["trunk.encoder.feed_forward.0.weight"].abs().sum() > 0


def test_decision_rows_are_destination_current_and_slots(observations):
    net = CatnippNet()
    x = observations_to_input(observations, *_states(len(observations)))
    rows = net.trunk.decision_rows(x)
    assert rows[:, 0].eq(0).all()
    assert torch.equal(rows[:, 1], x.current) and torch.equal(rows[:, 2:], x.neighbor_slots)
    # fruit3d has no destination node: [current, slots]
    assert Catnipp3DNet().trunk.decision_rows(x).shape == (6, K + 1)
