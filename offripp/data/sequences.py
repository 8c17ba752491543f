"""Whole-episode batches for offline training (the LSTM state is recomputed, never stored).

An episode with T decisions has T + 1 observations s_0..s_T. A batch of B episodes is padded
in time to L = max T + 1 by repeating each episode's last observation; ``step_valid[b, t]``
marks real decisions (t < T_b). The network input holds the B * L observations row-major,
so ``CatnippTrunk.forward_sequence(x, L)`` computes every state's embedding, starting from a
zero LSTM state at each episode's start.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch

from offripp.nets import NetInput, observations_to_input


@dataclass
class EpisodeSequence:
    """What offline training needs of one episode (built from a dataset episode)."""

    observations: list[dict[str, Any]]  # T + 1 observation dicts
    actions: np.ndarray  # (T,) slots
    rewards: np.ndarray  # (T,)
    terminated: bool  # ended at the destination (False: truncated at the step cap)


@dataclass
class SequenceBatch:
    x: NetInput  # B * L rows
    steps: int  # L
    actions: torch.Tensor  # (B, L) long, 0 where padded
    rewards: torch.Tensor  # (B, L)
    step_valid: torch.Tensor  # (B, L) bool: a real decision
    terminated: torch.Tensor  # (B,) bool
    lengths: torch.Tensor  # (B,) T per episode

    @property
    def num_transitions(self) -> int:
        return int(self.step_valid.sum())


def make_sequence_batch(episodes: Sequence[EpisodeSequence], dim: int = 128) -> SequenceBatch:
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
    valid = torch.arange(steps)[None, :] < torch.tensor(lengths)[:, None]
    return SequenceBatch(x=x, steps=steps, actions=torch.as_tensor(actions), rewards=torch.as_tensor(rewards),
                         step_valid=valid, terminated=torch.tensor([ep.terminated for ep in episodes]),
                         lengths=torch.tensor(lengths))


def dataset_sequences(dataset: Any, epoch: int, seed: int = 0, shuffle: bool = True):
    """Episodes of an :class:`~offripp.data.reader.OfflineDataset` as EpisodeSequence, with
    exactly rebuilt observations; shuffled per epoch (shard order, then episodes within a
    shard) from (seed, epoch), streaming one shard at a time."""
    rng = np.random.default_rng([int(seed), int(epoch)])
    shards = list(range(len(dataset.shards)))
    if shuffle:
        shards = [shards[i] for i in rng.permutation(len(shards))]
    for shard in shards:
        episodes = list(dataset.iter_episodes(shards=[shard]))
        order = rng.permutation(len(episodes)) if shuffle else range(len(episodes))
        for i in order:
            episode = episodes[i]
            # The stored positional encoding, as the reader's training iterators use: no
            # eigen-decomposition per episode, and no DatasetError on a machine whose LAPACK
            # rounds an eigenvector differently from the collecting one.
            yield EpisodeSequence(episode.observations(verify_encoding=False), episode.action.astype(np.int64),
                                  episode.reward,
                                  bool(episode.terminated))
