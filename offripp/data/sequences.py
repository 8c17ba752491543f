"""Whole episodes for offline training, with exactly rebuilt observations (numpy only).

An episode with T decisions has T + 1 observations s_0..s_T; :class:`EpisodeSequence` holds
them (or how to rebuild them), its actions, rewards and whether it ended at the
destination. :func:`dataset_sequences` yields a dataset's episodes in a seeded per-epoch
order; :func:`offripp.nets.batch.episode_batches` turns them into the padded torch batches
the networks train on (the LSTM state is recomputed from each episode's start, never stored).
"""

from __future__ import annotations

import functools
import hashlib
import os
from typing import Any, Callable, Iterator

import numpy as np

from offripp.data.cache import has_cache
from offripp.data.codecs import codec


class EpisodeSequence:
    """What offline training needs of one episode (built from a dataset episode).

    ``observations`` is either the list of the T + 1 observation dicts or a zero-argument
    callable that rebuilds it (a *lazy* sequence): the rebuild then runs on the first access
    of :attr:`observations` and its result is kept. ``actions`` (and so the episode length)
    is always at hand, so episodes can be grouped into batches and shared among processes
    before any of them is rebuilt.
    """

    __slots__ = ("_observations", "_rebuild", "actions", "rewards", "terminated", "target_probs")

    def __init__(self, observations: list[dict[str, Any]] | Callable[[], list[dict[str, Any]]],
                 actions: np.ndarray, rewards: np.ndarray, terminated: bool,
                 target_probs: np.ndarray | None = None) -> None:
        if callable(observations):
            self._observations, self._rebuild = None, observations
        else:
            self._observations, self._rebuild = observations, None
        self.actions = actions  # (T,) slots
        self.rewards = rewards  # (T,)
        self.terminated = terminated  # ended at the destination (False: truncated at the step cap)
        self.target_probs = target_probs  # (T, k) soft targets from a solver's scores, or None

    @property
    def observations(self) -> list[dict[str, Any]]:
        """The T + 1 observation dicts (rebuilt now if the sequence is lazy and not yet built)."""
        if self._observations is None:
            self._observations = list(self._rebuild())
            self._rebuild = None
        return self._observations

    @property
    def built(self) -> bool:
        """Whether the observations are at hand (an eager sequence, or a lazy one already rebuilt)."""
        return self._observations is not None

    def __repr__(self) -> str:
        return (f"EpisodeSequence(steps={len(self.actions)}, terminated={self.terminated}, "
                f"{'built' if self.built else 'lazy'})")


def waypoint_indices(steps: int, every: int) -> np.ndarray:
    """The observations a waypoint sequence keeps of an episode of ``steps`` moves: every
    ``every``-th (0, every, 2 every, ...) and the last (index ``steps``) if not among them."""
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    kept = np.arange(0, steps + 1, every)
    return kept if kept[-1] == steps else np.append(kept, steps)


def waypoint_sequence(sequence: EpisodeSequence, every: int) -> EpisodeSequence:
    """An episode as decisions between waypoints: its observations at
    :func:`waypoint_indices` (lazy stays lazy). Decision i's target is the node of kept
    observation i + 1 (the node the trajectory reached ``every`` moves later), which the
    loss reads from the observations themselves, so ``actions`` (one per decision) are
    zeros and ``rewards`` the episode's rewards summed between waypoints."""
    kept = waypoint_indices(len(sequence.actions), every)
    rewards = np.add.reduceat(np.asarray(sequence.rewards, dtype=np.float64), kept[:-1]).astype(np.float32) \
        if len(kept) > 1 else np.zeros(0, dtype=np.float32)

    def rebuild() -> list[dict[str, Any]]:
        observations = sequence.observations
        return [observations[i] for i in kept]

    observations = rebuild if not sequence.built else rebuild()
    return EpisodeSequence(observations, np.zeros(len(kept) - 1, dtype=np.int64), rewards, sequence.terminated)


def as_datasets(dataset: Any) -> list[Any]:
    """One dataset or a sequence of them (the rounds of a growing dataset) as a list."""
    return list(dataset) if isinstance(dataset, (list, tuple)) else [dataset]


def dataset_sha256(dataset: Any) -> str:
    """The SHA-256 that identifies an :class:`~offripp.data.reader.OfflineDataset`'s content:
    of its shards' SHA-256s (from the manifest, which the reader verifies against the files)
    in shard order. A dataset rebuilt by its collection command has byte-identical shards
    and so the same value; training checkpoints record it and a resume checks it. A list of
    datasets (trained on together) has the digest of all their shards, in list order."""
    digest = hashlib.sha256()
    for one in as_datasets(dataset):
        for entry in one.shards:
            digest.update(f"{entry['file']} {entry['sha256']}\n".encode())
    return digest.hexdigest()


def score_targets(scores: np.ndarray, temperature: float) -> np.ndarray:
    """Soft targets (T, k) from a solver's per-slot scores (T, k) (lower is better, NaN = not
    scored): per step, probabilities proportional to ``exp(-(q / q_min - 1) / temperature)``
    over the scored slots and 0 elsewhere, so a slot whose best route leaves ``temperature``
    (relative) more Tr(P) than the best one gets e^-1 of its weight. A step with no score
    gets all zeros (callers fall back to the hard label)."""
    if not temperature > 0:
        raise ValueError(f"the score temperature must be positive, got {temperature}")
    q = np.asarray(scores, dtype=np.float64)
    finite = np.isfinite(q)
    best = np.min(np.where(finite, q, np.inf), axis=1, keepdims=True)
    scale = np.where(np.isfinite(best) & (best > 0), best, 1.0)
    logits = np.where(finite, -(q / scale - 1.0) / temperature, -np.inf)
    peak = np.max(logits, axis=1, keepdims=True)
    weights = np.exp(logits - np.where(np.isfinite(peak), peak, 0.0))
    total = weights.sum(axis=1, keepdims=True)
    return np.divide(weights, total, out=np.zeros_like(weights), where=total > 0).astype(np.float32)


def _actions_and_targets(action: np.ndarray, solver_action: np.ndarray | None, solver_scores: np.ndarray | None,
                         actions: str, temperature: float | None) -> tuple[np.ndarray, np.ndarray | None]:
    """One episode's sequence actions (the executed moves, or the labeller's where it has them
    and ``actions`` is "solver") and its soft targets (None without a temperature or scores;
    a step without any score takes the one-hot of its action)."""
    chosen = (solver_action if actions == "solver" and solver_action is not None else action).astype(np.int64)
    if temperature is None or solver_scores is None:
        return chosen, None
    targets = score_targets(solver_scores, temperature)
    empty = targets.sum(axis=1) == 0
    targets[empty, chosen[empty]] = 1.0
    return chosen, targets


# What an EpisodeSequence's ``actions`` are: the executed moves, or a labeller's where the
# shard has them (a labelled or solver collection, ``solver_action``; else the executed ones).
ACTION_SOURCES = ("action", "solver")


def dataset_sequences(dataset: Any, epoch: int, seed: int = 0, shuffle: bool = True,
                      lazy: bool | None = None, use_cache: bool | None = None,
                      actions: str = "action", score_temperature: float | None = None) -> Iterator[EpisodeSequence]:
    """Episodes of an :class:`~offripp.data.reader.OfflineDataset` as EpisodeSequence, with
    exactly rebuilt observations; shuffled per epoch (shard order, then episodes within a
    shard) from (seed, epoch), streaming one shard at a time.

    ``lazy=True`` yields lazy sequences: an episode's observations are rebuilt only when
    first used (a data-parallel process rebuilds only the episodes it trains on). The
    default (None) is lazy when launched as one of several processes (environment variable
    ``WORLD_SIZE`` > 1, as ``torchrun`` sets), eager otherwise: in a single process every
    episode is rebuilt anyway, as it is yielded. The order and the rebuilt observations are
    the same either way.

    Fruit3d datasets: the observations are replayed (and verified) from each episode's seed
    and actions, or come from the shard's state cache (its fruit3d keys) as for light.

    ``use_cache``: observations of a shard with a state cache (:mod:`offripp.data.cache`)
    come from the cache when None (default) or True (then a missing cache is an error), by
    replay when False; they are identical either way.

    ``dataset`` may be a list of datasets of one task (the rounds of a growing dataset, e.g.
    solver data and DAgger rounds): their shards are shuffled together, and a single dataset
    draws exactly what it drew before lists were possible. ``actions`` ("action" or "solver",
    :data:`ACTION_SOURCES`) picks what the sequences' actions are. ``score_temperature``, if
    given, adds soft targets from the solver's per-slot scores where the shard has them
    (:func:`score_targets`; ``target_probs`` stays None where it has none)."""
    if actions not in ACTION_SOURCES:
        raise ValueError(f"actions must be one of {', '.join(ACTION_SOURCES)}, got {actions!r}")
    if lazy is None:
        lazy = _world_size_from_env() > 1
    rng = np.random.default_rng([int(seed), int(epoch)])
    shards = [(one, i) for one in as_datasets(dataset) for i in range(len(one.shards))]
    if shuffle:
        shards = [shards[i] for i in rng.permutation(len(shards))]
    for one, shard in shards:
        entry = one.shards[shard]
        if use_cache or (use_cache is None and has_cache(one.directory, entry)):
            yield from _cached_sequences(one, entry, rng, shuffle, lazy, actions, score_temperature)
            continue
        episodes = list(one.iter_episodes(shards=[shard]))
        order = rng.permutation(len(episodes)) if shuffle else range(len(episodes))
        for i in order:
            episode = episodes[i]
            rebuild = codec(one.task).training_observations(episode)
            chosen, targets = _actions_and_targets(episode.action, getattr(episode, "solver_action", None),
                                                   getattr(episode, "solver_scores", None), actions,
                                                   score_temperature)
            yield EpisodeSequence(rebuild if lazy else rebuild(), chosen, episode.reward,
                                  bool(episode.terminated), targets)


def _cached_sequences(dataset: Any, entry: dict[str, Any], rng: np.random.Generator, shuffle: bool,
                      lazy: bool, actions: str = "action",
                      score_temperature: float | None = None) -> Iterator[EpisodeSequence]:
    """The episodes of one shard from its state cache, in the same order as the replay path."""
    arrays = dataset.load_shard(entry)
    task = codec(dataset.task)
    cache = task.load_cache(dataset.directory, entry, arrays, dataset.env_config)
    count = len(arrays["episode_index"])
    order = rng.permutation(count) if shuffle else range(count)
    for j in order:
        rebuild = functools.partial(task.cached_observations, arrays, cache, int(j), dataset.env_config)
        s0, s1 = arrays["step_offsets"][j], arrays["step_offsets"][j + 1]
        labels, scores = (arrays[key][s0:s1] if key in arrays else None for key in ("solver_action", "solver_scores"))
        chosen, targets = _actions_and_targets(arrays["action"][s0:s1], labels, scores, actions, score_temperature)
        yield EpisodeSequence(rebuild if lazy else rebuild(), chosen, arrays["reward"][s0:s1].copy(),
                              bool(arrays["terminated"][j]), targets)


def _world_size_from_env() -> int:
    try:
        return int(os.environ.get("WORLD_SIZE", "1"))
    except ValueError:
        return 1
