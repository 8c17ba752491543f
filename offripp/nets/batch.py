"""Turn environment observations into network input tensors: one batch of states (padding
mixed graph sizes), a batch of whole episodes for recurrent training, or a transition batch.

Whole-episode batches: an episode with T decisions has T + 1 observations s_0..s_T. A batch
of B episodes is padded in time to L = max T + 1 by repeating each episode's last
observation; ``step_valid[b, t]`` marks real decisions (t < T_b). The network input holds
the B * L observations row-major, so ``CatnippTrunk.forward_sequence(x, L)`` computes every
state's embedding, starting from a zero LSTM state at each episode's start. An episode is
anything with ``observations`` (T + 1 dicts), ``actions``, ``rewards`` and ``terminated``,
e.g. :class:`offripp.data.sequences.EpisodeSequence`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, is_dataclass, replace
from typing import Any, Iterable, Iterator, Protocol, Sequence

import numpy as np
import torch

from offripp.nets.catnipp import EMBEDDING_DIM, NetInput


def observations_to_input(observations: Sequence[dict[str, Any]], hidden: torch.Tensor, cell: torch.Tensor,
                          device: torch.device | str = "cpu") -> NetInput:
    """Batch a list of observation dicts with LSTM states.

    Light observations (``LightIntensityEnv``: 4 node features, ``pos_encoding``) and fruit3d
    ones (``Fruit3DEnv``: 6 node features, no ``pos_encoding``, so ``NetInput.pos_encoding``
    is None) alike; every observation brings its own neighbour table, of which the current
    node's row is taken, so per-step graphs (fruit3d) need nothing special. Graphs of
    different sizes are zero-padded to the largest; padded nodes are excluded from the
    encoder's attention through ``node_valid``.
    """
    sizes = [len(obs["node_features"]) for obs in observations]
    n = max(sizes)
    batch = len(observations)
    same = all(size == n for size in sizes)
    with_pos = "pos_encoding" in observations[0]
    if any(("pos_encoding" in obs) != with_pos for obs in observations):
        raise ValueError("cannot batch observations with and without 'pos_encoding'")
    pos_encoding = None
    if same:
        node_features = np.stack([obs["node_features"] for obs in observations])
        if with_pos:
            pos_encoding = np.stack([obs["pos_encoding"] for obs in observations])
        budget = np.stack([obs["budget_feature"] for obs in observations])
    else:
        node_features = np.zeros((batch, n, observations[0]["node_features"].shape[1]), np.float32)
        if with_pos:
            pos_encoding = np.zeros((batch, n, observations[0]["pos_encoding"].shape[1]), np.float32)
        budget = np.zeros((batch, n, 1), np.float32)
        for i, obs in enumerate(observations):
            size = sizes[i]
            node_features[i, :size] = obs["node_features"]
            if with_pos:
                pos_encoding[i, :size] = obs["pos_encoding"]
            budget[i, :size] = obs["budget_feature"]
    current = np.array([int(obs["current_node"]) for obs in observations], dtype=np.int64)
    slots = np.stack([obs["neighbors"][c] for obs, c in zip(observations, current)])
    mask = np.stack([obs["action_mask"] for obs in observations]) > 0
    valid = None
    if not same:
        valid = torch.as_tensor(np.arange(n)[None, :] < np.asarray(sizes)[:, None], device=device)
    return NetInput(
        node_features=torch.as_tensor(node_features, device=device),
        pos_encoding=None if pos_encoding is None else torch.as_tensor(pos_encoding, device=device),
        budget_feature=torch.as_tensor(budget, device=device),
        current=torch.as_tensor(current, device=device),
        neighbor_slots=torch.as_tensor(slots, device=device),
        action_mask=torch.as_tensor(mask, device=device),
        hidden=hidden.to(device), cell=cell.to(device), node_valid=valid)

class Episode(Protocol):
    """What a whole-episode batch needs of an episode (:class:`offripp.data.sequences.EpisodeSequence` has it)."""

    actions: Any  # (T,) slots
    rewards: Any  # (T,)
    terminated: bool
    # optional: target_probs (T, k) soft targets (read with getattr; None or absent: none)

    @property
    def observations(self) -> list[dict[str, Any]]: ...


@dataclass
class SequenceBatch:
    x: NetInput  # B * L rows
    steps: int  # L
    actions: torch.Tensor  # (B, L) long, 0 where padded
    rewards: torch.Tensor  # (B, L)
    step_valid: torch.Tensor  # (B, L) bool: a real decision
    terminated: torch.Tensor  # (B,) bool
    lengths: torch.Tensor  # (B,) T per episode
    # Packing (see CatnippTrunk.forward_sequence): the rows of x that are real observations
    # (t <= T_b; the rest repeat s_T), and for each of the B * L rows its position among them.
    # None: the encoder runs on every row.
    encoded_rows: torch.Tensor | None = None
    encoded_index: torch.Tensor | None = None
    # (B, L, k) soft targets of the decisions (a solver's scores, offripp.data.sequences.score_targets;
    # the one-hot action for episodes without them, zeros where padded), or None when no
    # episode of the batch has them.
    target_probs: torch.Tensor | None = None

    @property
    def num_transitions(self) -> int:
        return int(self.step_valid.sum())

    def to(self, device: torch.device | str) -> "SequenceBatch":
        """The batch with every tensor (the network input's too) on ``device``."""
        return _to_device(self, torch.device(device))


def _to_device(value: Any, device: torch.device) -> Any:
    if isinstance(value, torch.Tensor):
        return value.to(device)
    if is_dataclass(value) and not isinstance(value, type):
        return replace(value, **{f.name: _to_device(getattr(value, f.name), device) for f in fields(value)
                                 if f.init})
    return value


def make_sequence_batch(episodes: Sequence[Episode], dim: int = 128, pack: bool = True) -> SequenceBatch:
    """Whole episodes as one batch (see the module docs). ``pack``: record which rows are
    real observations, so that the encoder skips the padding (22-27% of the rows at 256
    decisions per batch; the losses agree to float32 rounding, tested)."""
    lengths = [len(ep.actions) for ep in episodes]
    steps = max(lengths) + 1
    flat: list[dict[str, Any]] = []
    actions = np.zeros((len(episodes), steps), dtype=np.int64)
    rewards = np.zeros((len(episodes), steps), dtype=np.float32)
    for b, ep in enumerate(episodes):
        if len(ep.observations) != len(ep.actions) + 1:
            raise ValueError("an episode needs one more observation than actions")
        flat.extend(ep.observations)
        flat.extend([ep.observations[-1]] * (steps - len(ep.observations)))
        actions[b, : lengths[b]] = ep.actions
        rewards[b, : lengths[b]] = ep.rewards
    zeros = torch.zeros(len(episodes), dim)
    x = observations_to_input(flat, zeros, zeros.clone())
    target_probs = None
    if any(getattr(ep, "target_probs", None) is not None for ep in episodes):
        k = x.action_mask.shape[-1]
        soft = np.zeros((len(episodes), steps, k), dtype=np.float32)
        for b, ep in enumerate(episodes):
            given = getattr(ep, "target_probs", None)
            if given is not None:
                soft[b, : lengths[b]] = given
            else:
                soft[b, np.arange(lengths[b]), np.asarray(ep.actions)] = 1.0
        target_probs = torch.as_tensor(soft)
    length = torch.tensor(lengths)
    valid = torch.arange(steps)[None, :] < length[:, None]
    encoded_rows = encoded_index = None
    if pack:
        # Episode b's observations s_0..s_T are rows b * L + t, t <= T_b; padding row (b, t)
        # repeats s_T and so takes encoded row offset_b + T_b.
        t = torch.arange(steps)[None, :]
        observed = t <= length[:, None]
        encoded_rows = torch.nonzero(observed.reshape(-1))[:, 0]
        offsets = torch.cumsum(length + 1, 0) - (length + 1)
        encoded_index = (offsets[:, None] + torch.minimum(t, length[:, None])).reshape(-1)
    return SequenceBatch(x=x, steps=steps, actions=torch.as_tensor(actions), rewards=torch.as_tensor(rewards),
                         step_valid=valid, terminated=torch.tensor([ep.terminated for ep in episodes]),
                         lengths=length, encoded_rows=encoded_rows, encoded_index=encoded_index,
                         target_probs=target_probs)


def episode_groups(episodes: Iterable[Episode], batch_transitions: int) -> Iterator[list[Episode]]:
    """Group episodes into lists of about ``batch_transitions`` decisions (episodes are added
    until a list holds at least that many). Only the episode lengths are used: lazy
    sequences are not rebuilt."""
    pending: list[Episode] = []
    count = 0
    for episode in episodes:
        pending.append(episode)
        count += len(episode.actions)
        if count >= batch_transitions:
            yield pending
            pending, count = [], 0
    if pending:
        yield pending


def episode_batches(episodes: Iterable[Episode], batch_transitions: int) -> Iterator[SequenceBatch]:
    """Group episodes into batches of about ``batch_transitions`` decisions."""
    for group in episode_groups(episodes, batch_transitions):
        yield make_sequence_batch(group)


def transition_tensors(batch: dict[str, Any]) -> dict[str, Any]:
    """A transition batch of :meth:`offripp.data.reader.OfflineDataset.iter_transitions`
    (numpy arrays) as torch tensors, sharing memory with the arrays; an array that several
    keys share (the positional encoding, ``node_valid``) becomes one shared tensor."""
    out: dict[str, Any] = {}
    converted: dict[int, Any] = {}
    for key, value in batch.items():
        if value is None or isinstance(value, torch.Tensor):
            out[key] = value
        elif id(value) in converted:
            out[key] = converted[id(value)]
        else:
            out[key] = converted[id(value)] = torch.from_numpy(np.ascontiguousarray(value))
    return out


def transition_input(batch: dict[str, Any], hidden: torch.Tensor | None = None, cell: torch.Tensor | None = None,
                     next_state: bool = False) -> NetInput:
    """:class:`~offripp.nets.NetInput` for s_t (``next_state=True``: s_{t+1}) of a transition
    batch (numpy arrays or :func:`transition_tensors`). ``hidden``/``cell`` default to zeros
    (the dataset holds no LSTM state)."""
    batch = transition_tensors(batch)
    prefix = "next_" if next_state else ""
    size = len(batch["action"])
    if hidden is None:
        hidden = torch.zeros(size, EMBEDDING_DIM)
    if cell is None:
        cell = torch.zeros(size, EMBEDDING_DIM)
    return NetInput(node_features=batch[prefix + "node_features"], pos_encoding=batch[prefix + "pos_encoding"],
                    budget_feature=batch[prefix + "budget_feature"], current=batch[prefix + "current"],
                    neighbor_slots=batch[prefix + "neighbor_slots"], action_mask=batch[prefix + "action_mask"],
                    hidden=hidden, cell=cell, node_valid=batch[prefix + "node_valid"])
