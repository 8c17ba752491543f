"""Read offripp datasets: episodes, exact observation rebuild, training batches, info, validation.

    from offripp.data.reader import OfflineDataset
    data = OfflineDataset("runs/data/greedy")          # checks the manifest; shards load lazily
    for episode in data.iter_episodes():                # one shard in memory at a time
        observations = episode.observations()           # s_0 ... s_T, bit-identical to the env's
    for batch in data.iter_transitions(256, seed=0):    # dicts of numpy arrays (see below)
        x = offripp.nets.batch.transition_input(batch)  # torch NetInput of s_t (next_state=True: s_{t+1})
    for episode in data.iter_episode_sequences(epoch=0):  # whole episodes, for the LSTM (EpisodeSequence)
        ...                                             # offripp.nets.batch.episode_batches groups them

This package reads and checks data with numpy only; the torch side (network inputs,
padded episode batches) is :mod:`offripp.nets.batch`.

Observations are not stored (the format stores per-episode data once, see
:mod:`offripp.data.format`); they are rebuilt by replaying the episode's instance in
:class:`~offripp.envs.light.LightIntensityEnv` and applying the *stored* measurement values
at every step (``env.move_to(node, measured_values=...)``), so noisy and real-robot logs rebuild
exactly too. Every replay is checked against the stored data (action feasibility and target
node, measurement points, rewards, how the episode ended and its final metrics); a mismatch is
a :class:`DatasetError`: the dataset does not match its instance (or the env code changed).

Positional encoding: the shards hold it as float16, which is exact (the env rounds it to
float16 precision). :meth:`EpisodeData.observations` recomputes it with the env and checks it
equals the stored one (``verify_encoding=True``). The training iterators default to
``verify_encoding=False``: they skip the env's eigen-decomposition (most of the rebuild cost
on large graphs) and use the stored encoding, which is also the safe choice on a machine
whose LAPACK could round an eigenvector differently from the collecting one.

Batches (:meth:`OfflineDataset.iter_transitions`): ``node_features`` (B, n, 4) float32,
``pos_encoding`` (B, n, 32) float32, ``budget_feature`` (B, n, 1) float32, ``current`` (B,)
int64, ``neighbor_slots`` (B, k) int64, ``action_mask`` (B, k) bool, ``node_valid`` (B, n)
bool or None (None when every graph of the batch has the same size), the same for s_{t+1}
with the prefix ``next_`` (``next_pos_encoding`` and ``next_node_valid`` are the same arrays
as for s_t: one episode, one graph), ``action`` (B,) int64, ``reward`` (B,) float32, ``done``
(B,) bool (s_{t+1} is the episode's last state, whether it terminated or was truncated),
``terminal`` (B,) bool (s_{t+1} is the destination: do not bootstrap), ``behaviour_probs``
(B, k) float32, ``has_probs`` (B,) bool, ``episode_index`` (B,) int64, ``step`` (B,) int64.

Streaming and shuffling: shards are visited in a random order (a permutation drawn from
``seed``), their episodes in a random order, and rebuilt into a buffer of about
``buffer_episodes`` episodes whose transitions are shuffled together; the fewer than
``batch_size`` transitions left when a buffer runs out are carried into the next buffer. One
call is one pass: every transition exactly once, the order a function of ``seed`` only.

Cost: the rebuild dominates. Per episode of the paper's size (402 nodes, ~80 steps) about
15 ms on one core (~5,000 transitions/s), most of it one single-source Dijkstra per visited
node (the budget feature), then the GP updates; stacking into batches is much cheaper.
``workers`` > 1 rebuilds shards in worker processes ahead of the training loop (same batches
for any ``workers``). A shard with a state cache (:mod:`offripp.data.cache`, written by
``offripp dataset cache DIR``) skips the replay: the same batches, ~6x faster.

Fruit3d datasets (``OfflineDataset.task == "fruit3d"``): episodes are
:class:`~offripp.data.fruit3d.Fruit3DEpisodeData`, rebuilt (and verified) by replaying
``Fruit3DEnv`` from the stored seed and actions (:mod:`offripp.data.fruit3d`);
:meth:`OfflineDataset.iter_episode_sequences` and the offline trainers work on them (from the
shard's state cache when it has one, :mod:`offripp.data.cache`); the flat transition
batches (:meth:`OfflineDataset.iter_transitions`) are light-only.
"""

from __future__ import annotations

import os
import re
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np

from offripp.config import LEGACY_TASK, CollectConfig, ConfigError, Fruit3DConfig, LightConfig, task_config
from offripp.data.format import (DATASET_FORMAT, MANIFEST, OPTIONAL_SHARD_KEYS, DatasetError, load_shard,
                                 manifest_task, read_manifest, shard_name)
from offripp.data.codecs import codec
from offripp.data.fruit3d import Fruit3DEpisodeData
from offripp.data.cache import cache_path, cached_pieces, has_cache, load_cache
from offripp.data.light import EpisodeData, check_shard_shapes, episode_arrays, episodes_of_shard
from offripp.data.sequences import EpisodeSequence, dataset_sequences
from offripp.parallel import single_threaded_children

__all__ = ["OfflineDataset", "EpisodeData", "Fruit3DEpisodeData", "DatasetError",
           "dataset_info", "episode_columns", "format_dataset_info", "validate_dataset"]

_SHARD_FILE = re.compile(r"shard-(\d{5})\.npz(\.tmp)?$")


def _check_shapes(arrays: dict[str, np.ndarray], task: str, config: CollectConfig, path: Path) -> None:
    """The shape checks of a loaded shard of ``task`` (``config``: the dataset's CollectConfig)."""
    codec(task).check_shapes(arrays, task_config(config, task), path)


# ----------------------------------------------------------------------------- batching helpers
_STATE_KEYS = ("node_features", "budget_feature", "current", "neighbor_slots", "action_mask")
_TRANSITION_KEYS = ("action", "reward", "done", "terminal", "behaviour_probs", "has_probs", "episode_index", "step")


def _rebuild_shard(directory: str, entry: dict[str, Any], env_config: dict[str, Any], verify: bool,
                   order: list[int], verify_encoding: bool, use_cache: bool | None = None) -> list[dict[str, np.ndarray]]:
    """Load one shard and rebuild its episodes ``order`` (a picklable task for worker processes):
    from its state cache when there is one (``use_cache`` None) or must be one (True), else by
    replay. ``verify_encoding`` needs the replay, so it ignores the cache."""
    path = Path(directory) / entry["file"]
    config = LightConfig.from_dict(env_config)
    arrays = load_shard(Path(directory), entry, verify=verify)
    check_shard_shapes(arrays, config.k, path)
    if use_cache and verify_encoding:
        raise ValueError("verify_encoding=True replays every episode; it cannot use the state cache")
    cached = cache_path(directory, entry).is_file()
    if use_cache and not cached:
        raise DatasetError(f"{cache_path(directory, entry)}: no state cache (run `offripp dataset cache {directory}`)")
    if cached and use_cache is not False and not verify_encoding:
        return list(cached_pieces(arrays, load_cache(directory, entry, arrays, config.k), order))
    return [episode_arrays(episode, verify_encoding) for episode in episodes_of_shard(arrays, config, str(path), order)]


def _pad_nodes(array: np.ndarray, n: int) -> np.ndarray:
    if array.shape[1] == n:
        return array
    out = np.zeros((array.shape[0], n) + array.shape[2:], array.dtype)
    out[:, : array.shape[1]] = array
    return out


def _concat_pieces(pieces: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """One pool from episode pieces (and a carried-over piece), node axes padded alike."""
    if len(pieces) == 1:
        return pieces[0]
    n = max(p["node_features"].shape[1] for p in pieces)
    state_offsets = np.cumsum([0] + [len(p["current"]) for p in pieces])
    pos_offsets = np.cumsum([0] + [len(p["pos_encoding"]) for p in pieces])
    pool = {key: np.concatenate([_pad_nodes(p[key], n) for p in pieces])
            for key in ("node_features", "budget_feature", "pos_encoding")}
    pool.update({key: np.concatenate([p[key] for p in pieces])
                 for key in ("current", "neighbor_slots", "action_mask", "size") + _TRANSITION_KEYS})
    pool["state_row"] = np.concatenate([p["state_row"] + o for p, o in zip(pieces, state_offsets)])
    pool["next_row"] = np.concatenate([p["next_row"] + o for p, o in zip(pieces, state_offsets)])
    pool["pos_id"] = np.concatenate([p["pos_id"] + o for p, o in zip(pieces, pos_offsets)])
    return pool


def _gather(pool: dict[str, np.ndarray], idx: np.ndarray) -> dict[str, Any]:
    """Transitions ``idx`` of a pool as a batch of numpy arrays (node_valid may be None)."""
    s, s1, p = pool["state_row"][idx], pool["next_row"][idx], pool["pos_id"][idx]
    sizes = pool["size"][p]
    n = int(sizes.max())
    full = pool["node_features"].shape[1]

    def nodes(key: str, rows: np.ndarray) -> np.ndarray:
        taken = pool[key][rows]
        return taken if n == full else np.ascontiguousarray(taken[:, :n])

    batch: dict[str, Any] = {}
    pos = nodes("pos_encoding", p)
    valid = None if int(sizes.min()) == n else np.arange(n)[None, :] < sizes[:, None]
    for prefix, rows in (("", s), ("next_", s1)):
        batch[prefix + "node_features"] = nodes("node_features", rows)
        batch[prefix + "pos_encoding"] = pos
        batch[prefix + "budget_feature"] = nodes("budget_feature", rows)
        batch[prefix + "current"] = pool["current"][rows]
        batch[prefix + "neighbor_slots"] = pool["neighbor_slots"][rows]
        batch[prefix + "action_mask"] = pool["action_mask"][rows]
        batch[prefix + "node_valid"] = valid
    for key in _TRANSITION_KEYS:
        batch[key] = pool[key][idx]
    return batch


def _carry_piece(batch: dict[str, Any]) -> dict[str, np.ndarray]:
    """A gathered (leftover) batch as a pool piece: rows 0..L-1 = s_t, L..2L-1 = s_{t+1}."""
    L = len(batch["action"])
    n = batch["node_features"].shape[1]
    valid = batch["node_valid"]
    piece = {key: np.concatenate([batch[key], batch["next_" + key]]) for key in _STATE_KEYS}
    piece["pos_encoding"] = batch["pos_encoding"]
    piece["size"] = np.full(L, n) if valid is None else valid.sum(axis=1)
    piece["state_row"], piece["next_row"] = np.arange(L), np.arange(L, 2 * L)
    piece["pos_id"] = np.arange(L)
    piece.update({key: batch[key] for key in _TRANSITION_KEYS})
    return piece


# ----------------------------------------------------------------------------- the dataset
class OfflineDataset:
    """An offripp dataset folder (manifest + shards), read one shard at a time.

    Args:
        directory: the dataset folder.
        verify: check each shard's size and SHA-256 against the manifest when it is loaded.
        allow_incomplete: open a dataset whose collection has not finished (only the finished
            shards are read); otherwise that is a DatasetError.
    """

    def __init__(self, directory: str | Path, verify: bool = True, allow_incomplete: bool = False) -> None:
        self.directory = Path(directory)
        self.verify = verify
        self.manifest = read_manifest(self.directory)
        manifest_path = self.directory / MANIFEST
        self.task = manifest_task(self.manifest)
        try:
            self.config = _collect_config(self.manifest)
        except (ConfigError, TypeError, KeyError) as err:
            raise DatasetError(f"{manifest_path}: invalid collection config ({err})") from None
        if self.config.task != self.task:
            raise DatasetError(f"{manifest_path}: the manifest says task {self.task!r}, its config {self.config.task!r}")
        codec(self.task).check_manifest(self.manifest, task_config(self.config), manifest_path)
        if not self.manifest.get("complete"):
            if not allow_incomplete:
                raise DatasetError(f"{self.directory}: the dataset is incomplete ({len(self.manifest.get('shards', {}))} "
                                   f"of {self.manifest.get('num_shards', '?')} shards; resume the collection "
                                   "with the same command, or pass allow_incomplete=True)")
        self.complete = bool(self.manifest.get("complete"))
        self.shards = _sorted_entries(self.directory, self.manifest, self.config)
        for entry in self.shards:
            path = self.directory / entry["file"]
            if not path.is_file():
                raise DatasetError(f"{path}: shard listed in the manifest is missing")
            if verify and path.stat().st_size != entry["bytes"]:
                raise DatasetError(f"{path}: truncated or resized shard ({path.stat().st_size} bytes, "
                                   f"manifest says {entry['bytes']})")
        self.behaviour = str(self.manifest.get("behaviour", self.config.behaviour))
        self.num_episodes = sum(e["episodes"][1] - e["episodes"][0] for e in self.shards)
        self.num_transitions = sum(int(e["transitions"]) for e in self.shards)

    def optional_arrays(self) -> set[str]:
        """The optional arrays (:data:`~offripp.data.format.OPTIONAL_SHARD_KEYS`) the dataset's
        shards hold, read from its first shard (a collection writes them in every shard or none)."""
        if not self.shards:
            return set()
        return set(self.load_shard(self.shards[0])) & set(OPTIONAL_SHARD_KEYS[self.task])

    @property
    def env_config(self) -> LightConfig | Fruit3DConfig:
        """The configuration of the env the dataset was collected in (LightConfig for light,
        Fruit3DConfig for fruit3d)."""
        return task_config(self.config, self.task)

    @property
    def field_order(self) -> str | None:
        """The draw order of a light dataset's fields (the instances' version, see
        :mod:`offripp.data.format`); None for fruit3d."""
        return getattr(self.env_config, "field_order", None)

    def __len__(self) -> int:
        return self.num_episodes

    def __repr__(self) -> str:
        return (f"OfflineDataset({str(self.directory)!r}: {self.num_episodes} episodes, {self.num_transitions} "
                f"transitions, {len(self.shards)} shards, behaviour {self.behaviour!r})")

    # ---------------------------------------------------------------- shards and episodes
    def _select(self, shards: Sequence[int | dict] | None) -> list[dict[str, Any]]:
        if shards is None:
            return list(self.shards)
        by_index = {e["shard"]: e for e in self.shards}
        chosen = []
        for item in shards:
            key = item["shard"] if isinstance(item, dict) else int(item)
            if key not in by_index:
                raise DatasetError(f"{self.directory}: no finished shard {key}")
            chosen.append(by_index[key])
        return chosen

    def load_shard(self, entry: dict[str, Any] | int) -> dict[str, np.ndarray]:
        """The arrays of one shard (checked; DatasetError naming the file on any problem)."""
        entry = self._select([entry])[0]
        path = self.directory / entry["file"]
        arrays = load_shard(self.directory, entry, verify=self.verify, task=self.task)
        _check_shapes(arrays, self.task, self.config, path)
        return arrays

    def _episodes_of(self, arrays: dict[str, np.ndarray], entry: dict[str, Any],
                     order: Iterable[int] | None = None) -> Iterator[EpisodeData | Fruit3DEpisodeData]:
        return codec(self.task).episodes_of_shard(arrays, self.env_config, str(self.directory / entry["file"]), order)

    def iter_episodes(self, shards: Sequence[int | dict] | None = None) -> Iterator[EpisodeData | Fruit3DEpisodeData]:
        """Episodes in episode order (of ``shards``: shard numbers or manifest entries; default
        all): :class:`EpisodeData` (light) or :class:`~offripp.data.fruit3d.Fruit3DEpisodeData`."""
        for entry in self._select(shards):
            yield from self._episodes_of(self.load_shard(entry), entry)

    def episode(self, index: int) -> EpisodeData | Fruit3DEpisodeData:
        """Episode ``index`` (loads its shard)."""
        shard = int(index) // self.config.episodes_per_shard
        for entry in self.shards:
            if entry["shard"] == shard:
                arrays = self.load_shard(entry)
                j = int(index) - entry["episodes"][0]
                return next(self._episodes_of(arrays, entry, [j]))
        raise IndexError(f"episode {index} is not in a finished shard of {self.directory}")

    def _rebuilt_pieces(self, shards, shuffle: bool, rng: np.random.Generator, verify_encoding: bool,
                        workers: int, use_cache: bool | None = None) -> Iterator[dict[str, np.ndarray]]:
        """Rebuilt episodes (state arrays) in the pass's order: shards in a random order, their
        episodes in a random order (all drawn up front, so the order does not depend on
        ``workers``). ``workers`` > 1 rebuilds shards in that many processes, in order."""
        if workers < 0:
            raise ValueError("workers must be >= 0 (0 = one per core, 1 = in this process)")
        if not codec(self.task).flat_transitions:
            raise DatasetError(f"{self.directory}: flat transition batches are built for light datasets only; "
                               f"this is a {self.task} dataset: use iter_episode_sequences (whole episodes, what "
                               "OffRIPP, BC and offline PPO train on) or iter_episodes")
        entries = self._select(shards)
        if shuffle:
            entries = [entries[i] for i in rng.permutation(len(entries))]
        counts = [e["episodes"][1] - e["episodes"][0] for e in entries]
        orders = [rng.permutation(c).tolist() if shuffle else list(range(c)) for c in counts]
        tasks = [(str(self.directory), entry, self.config.env.to_dict(), self.verify, order, verify_encoding,
                  use_cache)
                 for entry, order in zip(entries, orders)]
        count = min(workers or os.cpu_count() or 1, len(tasks))
        if count <= 1:
            for task in tasks:
                yield from _rebuild_shard(*task)
            return
        pool = ProcessPoolExecutor(max_workers=count, mp_context=get_context("spawn"))
        try:
            with single_threaded_children():  # the workers are spawned by these first submits
                pending = deque(pool.submit(_rebuild_shard, *task) for task in tasks[: 2 * count])
            upcoming = iter(tasks[2 * count:])
            while pending:
                pieces = pending.popleft().result()
                task = next(upcoming, None)
                if task is not None:  # keep at most 2 * workers shards in flight (bounded memory)
                    pending.append(pool.submit(_rebuild_shard, *task))
                yield from pieces
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    def _default_buffer(self, buffer_episodes: int | None) -> int:
        if buffer_episodes is None:
            return 2 * self.config.episodes_per_shard
        if buffer_episodes < 1:
            raise ValueError("buffer_episodes must be >= 1")
        return int(buffer_episodes)

    # ---------------------------------------------------------------- transitions
    def iter_transitions(self, batch_size: int, shuffle: bool = True, seed: int = 0,
                         buffer_episodes: int | None = None, drop_last: bool = False,
                         verify_encoding: bool = False, shards: Sequence[int | dict] | None = None,
                         workers: int = 1,
                         use_cache: bool | None = None) -> Iterator[dict[str, Any]]:
        """One pass over the transitions in batches (see the module docstring for the keys).

        ``buffer_episodes`` (default: two shards' worth) bounds memory: about 5 n float32 per
        state, e.g. ~1 MB per 90-step episode of 402 nodes. ``drop_last`` drops the final
        partial batch. The batches are numpy arrays;
        :func:`offripp.nets.batch.transition_input` makes a network input of one.
        ``workers``: processes rebuilding shards ahead (1 = in this process, 0 = one per
        core; > 1 needs an ``if __name__ == "__main__":`` guard in the calling script, the
        processes are spawned); the batches do not depend on it. ``use_cache``: read the
        shards' state caches (:mod:`offripp.data.cache`) where they exist (None, the default),
        require them (True) or always replay (False); the batches are the same either way.
        """
        if batch_size < 1:
            raise ValueError("batch_size must be >= 1")
        buffer = self._default_buffer(buffer_episodes)
        rng = np.random.default_rng(seed)
        carry: dict[str, np.ndarray] | None = None
        pieces: list[dict[str, np.ndarray]] = []

        def drain(final: bool) -> Iterator[dict[str, Any]]:
            nonlocal carry, pieces
            if carry is not None:
                pieces.insert(0, carry)
            carry = None
            if not pieces:
                return
            pool = _concat_pieces(pieces)
            pieces = []
            count = len(pool["action"])
            order = rng.permutation(count) if shuffle else np.arange(count)
            full = count - count % batch_size
            for start in range(0, full, batch_size):
                yield _gather(pool, order[start:start + batch_size])
            if full < count:
                rest = _gather(pool, order[full:])
                if final:
                    if not drop_last:
                        yield rest
                else:
                    carry = _carry_piece(rest)

        episodes_in_buffer = 0
        for piece in self._rebuilt_pieces(shards, shuffle, rng, verify_encoding, workers, use_cache):
            pieces.append(piece)
            episodes_in_buffer += 1
            if episodes_in_buffer >= buffer:
                yield from drain(final=False)
                episodes_in_buffer = 0
        yield from drain(final=True)

    # ---------------------------------------------------------------- whole episodes
    def iter_episode_sequences(self, epoch: int = 0, seed: int = 0, shuffle: bool = True,
                               lazy: bool | None = None,
                               use_cache: bool | None = None) -> Iterator[EpisodeSequence]:
        """Whole episodes for recurrent training, as :class:`~offripp.data.sequences.EpisodeSequence`
        (observations s_0 ... s_T, actions, rewards, how it ended), exactly what OffRIPP, BC
        and offline PPO train on; in an order that is a function of (``seed``, ``epoch``),
        streaming one shard at a time (see :func:`~offripp.data.sequences.dataset_sequences`).
        :func:`offripp.nets.batch.episode_batches` groups them into padded torch batches."""
        return dataset_sequences(self, epoch, seed, shuffle=shuffle, lazy=lazy, use_cache=use_cache)


def _collect_config(manifest: dict[str, Any]) -> CollectConfig:
    config = manifest.get("config")
    if not isinstance(config, dict):
        raise ConfigError("the manifest has no 'config' object")
    return CollectConfig.from_dict(config)


def _sorted_entries(directory: Path, manifest: dict[str, Any], config) -> list[dict[str, Any]]:
    """The manifest's shard entries sorted by shard number; DatasetError on an inconsistent entry."""
    shards = manifest.get("shards")
    manifest_path = directory / MANIFEST
    if not isinstance(shards, dict):
        raise DatasetError(f"{manifest_path}: 'shards' is not an object")
    entries = []
    for key, entry in shards.items():
        problem = _entry_problem(key, entry, config)
        if problem:
            raise DatasetError(f"{manifest_path}: {problem}")
        entries.append(entry)
    return sorted(entries, key=lambda e: e["shard"])


def _entry_problem(key: str, entry: Any, config) -> str | None:
    if not isinstance(entry, dict) or not {"shard", "file", "sha256", "bytes", "episodes", "transitions"} <= set(entry):
        return f"shard entry {key!r} is malformed"
    shard = entry["shard"]
    if not isinstance(shard, int) or key != f"{shard:05d}" or entry["file"] != shard_name(shard):
        return f"shard entry {key!r} names shard {shard!r} / file {entry.get('file')!r}"
    start = shard * config.episodes_per_shard
    expected = [start, min(start + config.episodes_per_shard, config.episodes)]
    if not 0 <= shard < config.num_shards or list(entry["episodes"]) != expected:
        return f"{entry['file']}: episodes {entry['episodes']} do not match the configuration (expected {expected})"
    return None


# ----------------------------------------------------------------------------- info
def _stats(values: Sequence[float] | np.ndarray) -> dict[str, float] | None:
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return None
    return {"mean": float(values.mean()), "std": float(values.std()), "min": float(values.min()),
            "max": float(values.max())}


_EPISODE_COLUMNS = ("budget", "return", "length", "terminated", "final_cov_trace", "remaining_budget", "has_probs")


def _episode_columns(data: OfflineDataset) -> tuple[dict[str, np.ndarray], int]:
    """Per-episode arrays of every shard of ``data`` (:data:`_EPISODE_COLUMNS` and the task's
    metric, in episode order) and the shards' bytes on disk. Reads the shards one at a time."""
    metric = codec(data.task).metric
    columns: dict[str, list[np.ndarray]] = {key: [] for key in (*_EPISODE_COLUMNS, metric)}
    shard_bytes = 0
    for entry in data.shards:
        arrays = data.load_shard(entry)
        shard_bytes += (data.directory / entry["file"]).stat().st_size
        offsets = arrays["step_offsets"]
        columns["return"].append(np.add.reduceat(arrays["reward"], offsets[:-1]))
        columns["length"].append(np.diff(offsets))
        for key in ("budget", "terminated", "final_cov_trace", metric, "remaining_budget", "has_probs"):
            columns[key].append(arrays[key])
    joined = {key: np.concatenate(parts) if parts else np.empty(0) for key, parts in columns.items()}
    return joined, shard_bytes


def episode_columns(directory: str | Path, verify: bool = True) -> tuple[OfflineDataset, dict[str, np.ndarray]]:
    """(the dataset, its per-episode arrays), complete or not: its episodes' budget, return
    (sum of rewards), length (decisions), terminated (reached the destination), final trace,
    remaining budget, has_probs and the task's own metric (light: ``final_rmse``; fruit3d:
    ``final_detection_rate``), each an array in episode order. No replay."""
    data = OfflineDataset(directory, verify=verify, allow_incomplete=True)
    return data, _episode_columns(data)[0]


def dataset_info(directory: str | Path, verify: bool = True) -> dict[str, Any]:
    """Summary of a dataset (complete or not) as a JSON-serialisable dict: counts and sizes,
    budgets, returns (sum of rewards per episode), lengths, success rate and the behaviour's
    performance (final Tr(P) and RMSE; fruit3d: final trace T and detection rate). Reads the
    shards one at a time; no replay."""
    data = OfflineDataset(directory, verify=verify, allow_incomplete=True)
    task = codec(data.task)
    metric = task.metric  # the task's own performance measure
    joined, shard_bytes = _episode_columns(data)
    other_bytes = sum(p.stat().st_size for p in (data.directory / MANIFEST, data.directory / "collect_config.json")
                      if p.is_file())
    episodes = data.num_episodes
    env = data.env_config
    cached = [path for path in (cache_path(data.directory, entry) for entry in data.shards) if path.is_file()]
    task_info = {**task.env_info(env), metric: _stats(joined[metric])}
    return {
        "directory": str(data.directory), "format": data.manifest.get("format", DATASET_FORMAT),
        "task": data.task, "created_by": data.manifest.get("created_by"), "behaviour": data.behaviour,
        "complete": data.complete,
        "episodes": episodes, "episodes_planned": data.config.episodes, "transitions": data.num_transitions,
        "shards": len(data.shards), "shards_planned": data.config.num_shards,
        "bytes_on_disk": shard_bytes + other_bytes, "shard_bytes": shard_bytes,
        "bytes_per_episode": shard_bytes / episodes if episodes else None,
        "bytes_per_transition": shard_bytes / data.num_transitions if data.num_transitions else None,
        "seed": data.config.seed, "budget_range": list(env.budget_range), **task_info,
        "budget": _stats(joined["budget"]), "return": _stats(joined["return"]), "length": _stats(joined["length"]),
        "success_rate": float(joined["terminated"].mean()) if episodes else None,
        "has_probs_rate": float(joined["has_probs"].mean()) if episodes else None,
        "final_cov_trace": _stats(joined["final_cov_trace"]),
        "remaining_budget": _stats(joined["remaining_budget"]),
        "cached_shards": len(cached), "cache_bytes": sum(path.stat().st_size for path in cached),
    }


def _bytes(count: float | None) -> str:
    if count is None:
        return "-"
    for unit in ("B", "KB", "MB", "GB"):
        if count < 1024 or unit == "GB":
            return f"{count:.0f} {unit}" if unit == "B" else f"{count:.1f} {unit}"
        count /= 1024
    return f"{count:.1f} GB"


def format_dataset_info(info: dict[str, Any]) -> str:
    """Human-readable text of :func:`dataset_info`."""
    def stat(name: str, digits: int = 3) -> str:
        s = info.get(name)
        if not s:
            return "-"
        return (f"{s['mean']:.{digits}f} +- {s['std']:.{digits}f} "
                f"(min {s['min']:.{digits}f}, max {s['max']:.{digits}f})")

    status = "complete" if info["complete"] else f"INCOMPLETE ({info['episodes']} of {info['episodes_planned']} episodes)"
    rate = (lambda x: "-" if x is None else f"{100 * x:.1f}%")
    task = codec(info.get("task", LEGACY_TASK))
    lines = [
        f"dataset       {info['directory']} ({info['format']}, {status})",
        f"behaviour     {info['behaviour']}",
        f"episodes      {info['episodes']} in {info['shards']} shards, {info['transitions']} transitions",
        f"size          {_bytes(info['bytes_on_disk'])} on disk, {_bytes(info['bytes_per_episode'])} per episode, "
        f"{_bytes(info['bytes_per_transition'])} per transition",
    ]
    lines.append(f"state cache   {info['cached_shards']} of {info['shards']} shards, {_bytes(info['cache_bytes'])}"
                 + ("" if info["cached_shards"] else " (none: training replays; `offripp dataset cache DIR` writes it)"))
    lines.append(f"env           {task.env_line(info)}")
    lines += [
        f"budget        {stat('budget')}",
        f"length        {stat('length', 1)} steps",
        f"return        {stat('return')}",
        f"success rate  {rate(info['success_rate'])}   action probabilities: {rate(info['has_probs_rate'])} of episodes",
        f"final {task.trace_label}   {stat('final_cov_trace', 2)}",
        f"{task.metric_label} {stat(task.metric, 4)}",
    ]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- validation
def validate_dataset(directory: str | Path, replay: bool = False) -> list[str]:
    """Every problem found in a dataset folder, each naming the file it concerns; [] when the
    dataset is valid. Checks the manifest (JSON, format, config, entries, completeness), that
    every listed shard exists with the manifest's size and SHA-256 and a consistent structure,
    that any state cache (:mod:`offripp.data.cache`) is readable and matches its shard, and that there are no shard files the manifest does not list. ``replay=True`` also replays
    every episode against its instance (slow: a full rebuild; fruit3d: from its seed)."""
    directory = Path(directory)
    problems: list[str] = []
    try:
        manifest = read_manifest(directory)
    except DatasetError as err:
        return [str(err)]
    manifest_path = directory / MANIFEST
    try:
        task = manifest_task(manifest)
        config = _collect_config(manifest)
    except DatasetError as err:
        return [f"{manifest_path}: {err}"]
    except (ConfigError, TypeError, KeyError) as err:
        return [f"{manifest_path}: invalid collection config ({err})"]
    if config.task != task:
        return [f"{manifest_path}: the manifest says task {task!r}, its config {config.task!r}"]
    shards = manifest.get("shards")
    if not isinstance(shards, dict):
        return [f"{manifest_path}: 'shards' is not an object"]
    entries: dict[int, dict[str, Any]] = {}
    for key, entry in shards.items():
        problem = _entry_problem(key, entry, config)
        if problem:
            problems.append(f"{manifest_path}: {problem}")
        else:
            entries[entry["shard"]] = entry
    if manifest.get("num_shards") != config.num_shards or manifest.get("episodes") != config.episodes:
        problems.append(f"{manifest_path}: num_shards/episodes ({manifest.get('num_shards')}, "
                        f"{manifest.get('episodes')}) disagree with the config ({config.num_shards}, {config.episodes})")
    missing = [i for i in range(config.num_shards) if i not in entries and f"{i:05d}" not in shards]
    if not manifest.get("complete"):
        problems.append(f"{manifest_path}: the manifest is incomplete ({len(shards)} of {config.num_shards} shards "
                        "finished; resume the collection with the same command)")
    elif missing:
        problems.append(f"{manifest_path}: marked complete but shard(s) "
                        f"{', '.join(shard_name(i) for i in missing)} are not listed")
    for shard in sorted(entries):
        entry = entries[shard]
        path = directory / entry["file"]
        try:
            arrays = load_shard(directory, entry, verify=True, task=task)
            _check_shapes(arrays, task, config, path)
            task_codec, env_config = codec(task), task_config(config, task)
            if has_cache(directory, entry):
                task_codec.load_cache(directory, entry, arrays, env_config)
            if replay:
                for episode in task_codec.episodes_of_shard(arrays, env_config, str(path), None):
                    task_codec.verify_episode(episode)
        except DatasetError as err:
            problems.append(str(err))
        except (KeyError, TypeError, ValueError) as err:
            problems.append(f"{path}: unreadable shard ({err})")
    listed = {entry["file"] for entry in entries.values()}
    for path in sorted(directory.iterdir()):
        match = _SHARD_FILE.match(path.name)
        if match and match.group(2):
            problems.append(f"{path}: leftover temporary file of an interrupted write (not part of the dataset)")
        elif match and path.name not in listed:
            problems.append(f"{path}: extra shard file not listed in the manifest (not part of the dataset)")
    return problems
