"""An optional state cache beside a dataset: the rebuilt per-step GP and budget features.

The dataset stores no observations; training iterators rebuild them by replaying every
episode (:mod:`offripp.data.reader`). That costs about 12 ms per 80-step episode of 402 nodes
on one core, most of it one single-source Dijkstra per visited node for the budget feature,
which caps loading at ~6,000 transitions/s. ``offripp dataset cache DIR`` pays the replay once
(with all of the replay's checks) and writes, per shard, what the replay computed:

    DIR/cache/shard-00000.states.npz      (uncompressed NumPy archive, readable without offripp)

==================  ========  ==================================================================
key                 dtype     shape / meaning
==================  ========  ==================================================================
source_sha256       str       () SHA-256 of the dataset shard it was built from
state_offsets       int64     (E+1,) episode j's states s_0..s_T are rows state_offsets[j]:[j+1]
gp_features         float32   (S, n_max, 2) GP mean and std at the nodes (node_features[..., 2:])
budget_feature      float32   (S, n_max) the budget feature of every node
neighbor_slots      int16     (S, k) the current node's neighbour table row
action_mask         bool      (S, k) the action mask
==================  ========  ==================================================================

(``n_max`` is the largest graph of the shard; smaller graphs are zero-padded.) The cache costs
about 12 bytes per node per state: ~4.9 kB per state at 402 nodes, i.e. ~7 GB for the paper's
18,500 greedy-planning episodes against 0.7 GB for the dataset itself, and loads batches
several times faster (``offripp bench collect`` measures both). The training iterators use
a shard's cache when it exists and was built from that exact shard (same SHA-256); a cache
built from other data, or a damaged cache file, is a :class:`DatasetError` naming the file,
never silently wrong data. Delete ``DIR/cache`` to go back to rebuilding.

Fruit3d datasets (one GP update over the lattice per replayed step: ~20-30 ms at lattice 50,
~60 transitions/s per core) have a cache of their own keys, everything an observation holds:

==================  ========  ==================================================================
key                 dtype     shape / meaning
==================  ========  ==================================================================
source_sha256       str       () as above
state_offsets       int64     (E+1,) as above
positions           float32   (S, 20, 3) the action graph's positions (node_features[::4, :3])
position_order      int8      (S, 20, 20) each position's positions by distance (the neighbour
                              table is this order expanded to the 4 yaws, ``neighbors[::4, ::4] // 4``)
current_node        int16     (S,) the current action-node
gp_features         float32   (S, 80, 2) GP mean and std at the action-nodes
budget_feature      float32   (S, 80) the budget feature
action_mask         bool      (S, 80) the action mask
==================  ========  ==================================================================

about 1.7 kB per state (~1.1 GB for an 18,500-episode dataset); the observations rebuilt from
it are bit-identical to the replay's (tested).
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from offripp.config import LightConfig, Fruit3DConfig
from offripp.data.format import DatasetError, load_shard
from offripp.data.fruit3d import check_fruit3d_shard_shapes, fruit3d_episodes_of_shard, replay_fruit3d
from offripp.data.light import check_shard_shapes, episode_arrays, episode_piece_rest, episodes_of_shard
from offripp.envs.light.graph import PRMGraph
from offripp.io import atomic_write_bytes
from offripp.envs.fruit3d.graph import NUM_ACTION_NODES, NUM_POSITIONS, NUM_YAWS

CACHE_DIR = "cache"
CACHE_KEYS = ("source_sha256", "state_offsets", "gp_features", "budget_feature", "neighbor_slots", "action_mask")
FRUIT3D_CACHE_KEYS = ("source_sha256", "state_offsets", "positions", "position_order", "current_node", "gp_features",
                      "budget_feature", "action_mask")


def cache_path(directory: str | Path, entry: dict[str, Any]) -> Path:
    """Where the state cache of shard ``entry`` lives."""
    return Path(directory) / CACHE_DIR / entry["file"].replace(".npz", ".states.npz")


def has_cache(directory: str | Path, entry: dict[str, Any]) -> bool:
    return cache_path(directory, entry).is_file()


def build_shard_cache(directory: str, entry: dict[str, Any], env_config: dict[str, Any]) -> dict[str, Any]:
    """Replay shard ``entry`` (every check of the replay, checksum verified) and write its
    state cache atomically; returns {"shard", "bytes", "states"} (a picklable task)."""
    config = LightConfig.from_dict(env_config)
    shard_file = Path(directory) / entry["file"]
    arrays = load_shard(Path(directory), entry, verify=True)
    check_shard_shapes(arrays, config.k, shard_file)
    pieces = [episode_arrays(episode, verify_encoding=False)
              for episode in episodes_of_shard(arrays, config, str(shard_file))]
    n_max = max(piece["node_features"].shape[1] for piece in pieces)
    states = sum(len(piece["current"]) for piece in pieces)
    gp = np.zeros((states, n_max, 2), np.float32)
    budget = np.zeros((states, n_max), np.float32)
    row = 0
    for piece in pieces:
        count, n = piece["node_features"].shape[:2]
        gp[row:row + count, :n] = piece["node_features"][:, :, 2:]
        budget[row:row + count, :n] = piece["budget_feature"][:, :, 0]
        row += count
    cache = {
        "source_sha256": np.array(entry["sha256"]),
        "state_offsets": np.concatenate([[0], np.cumsum([len(p["current"]) for p in pieces])]).astype(np.int64),
        "gp_features": gp, "budget_feature": budget,
        "neighbor_slots": np.concatenate([p["neighbor_slots"] for p in pieces]).astype(np.int16),
        "action_mask": np.concatenate([p["action_mask"] for p in pieces]),
    }
    return _write_cache(directory, entry, cache, states)


def _write_cache(directory: str, entry: dict[str, Any], cache: dict[str, np.ndarray], states: int) -> dict[str, Any]:
    buffer = io.BytesIO()
    np.savez(buffer, **cache)
    path = cache_path(directory, entry)
    path.parent.mkdir(exist_ok=True)
    atomic_write_bytes(path, buffer.getvalue())
    return {"shard": entry["shard"], "bytes": buffer.tell(), "states": states}


class Fruit3DStateRows:
    """The state cache rows of fruit3d observations, gathered one observation at a time.

    One accumulator for both places that see a shard's observations: the replay
    (:func:`build_fruit3d_shard_cache`) and the collection that plays the episodes
    (``offripp collect --state-cache``), so that both write the same arrays. Each
    observation is reduced to its ~1.7 kB of cache rows when it is added (the env's
    observation, with its 80 x 80 neighbour table, is ~60 kB).
    """

    def __init__(self) -> None:
        self._rows: dict[str, list[Any]] = {key: [] for key in FRUIT3D_CACHE_KEYS[2:]}
        self._lengths: list[int] = []
        self._episode_states = 0

    def add(self, obs: dict[str, Any]) -> None:
        """One observation s_t of the current episode (s_0 first)."""
        features = obs["node_features"]
        self._rows["positions"].append(np.array(features[::NUM_YAWS, :3], np.float32))
        self._rows["position_order"].append((obs["neighbors"][::NUM_YAWS, ::NUM_YAWS] // NUM_YAWS).astype(np.int8))
        self._rows["current_node"].append(obs["current_node"])
        self._rows["gp_features"].append(np.array(features[:, 4:], np.float32))
        self._rows["budget_feature"].append(np.array(obs["budget_feature"][:, 0]))
        self._rows["action_mask"].append(np.array(obs["action_mask"], np.bool_))
        self._episode_states += 1

    def end_episode(self) -> None:
        """The current episode's observations are all added."""
        self._lengths.append(self._episode_states)
        self._episode_states = 0

    @property
    def states(self) -> int:
        return sum(self._lengths)

    def arrays(self, source_sha256: str) -> dict[str, np.ndarray]:
        """The cache arrays (:data:`FRUIT3D_CACHE_KEYS`) of the finished episodes of the shard
        whose SHA-256 is ``source_sha256``."""
        if self._episode_states:
            raise RuntimeError("an episode's observations were added but the episode was not ended")
        rows = self._rows
        return {
            "source_sha256": np.array(source_sha256),
            "state_offsets": np.concatenate([[0], np.cumsum(self._lengths)]).astype(np.int64),
            "positions": np.stack(rows["positions"]), "position_order": np.stack(rows["position_order"]),
            "current_node": np.array(rows["current_node"], np.int16),
            "gp_features": np.stack(rows["gp_features"]), "budget_feature": np.stack(rows["budget_feature"]),
            "action_mask": np.stack(rows["action_mask"]),
        }


def write_fruit3d_cache(directory: str | Path, entry: dict[str, Any], rows: Fruit3DStateRows) -> dict[str, Any]:
    """Write the state cache of the fruit3d shard ``entry`` (its ``file`` and ``sha256``) from
    the rows of all its episodes, atomically; returns {"shard", "bytes", "states"}."""
    return _write_cache(str(directory), entry, rows.arrays(entry["sha256"]), rows.states)


def build_fruit3d_shard_cache(directory: str, entry: dict[str, Any], env_config: dict[str, Any]) -> dict[str, Any]:
    """Replay fruit3d shard ``entry`` (every check of :func:`~offripp.data.fruit3d.replay_fruit3d`,
    checksum verified) and write its state cache atomically; as :func:`build_shard_cache`."""
    config = Fruit3DConfig.from_dict(env_config)
    shard_file = Path(directory) / entry["file"]
    arrays = load_shard(Path(directory), entry, verify=True, task="fruit3d")
    check_fruit3d_shard_shapes(arrays, shard_file)
    rows = Fruit3DStateRows()
    for episode in fruit3d_episodes_of_shard(arrays, config, str(shard_file)):
        replay_fruit3d(episode, rows.add)
        rows.end_episode()
    return write_fruit3d_cache(directory, entry, rows)


def _read_cache(directory: str | Path, entry: dict[str, Any], arrays: dict[str, np.ndarray],
                keys: Sequence[str]) -> tuple[dict[str, np.ndarray], np.ndarray, str]:
    """(the cache's arrays, the state offsets the shard implies, advice for errors); raises
    DatasetError if the file is unreadable or built from other data."""
    path = cache_path(directory, entry)
    advice = f"delete it or rebuild it with `offripp dataset cache {Path(directory)} --rebuild`"
    try:
        with np.load(path, allow_pickle=False) as archive:
            cache = {key: archive[key] for key in keys}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise DatasetError(f"{path}: unreadable state cache ({err}); {advice}") from None
    if str(cache["source_sha256"]) != entry["sha256"]:
        raise DatasetError(f"{path}: state cache built from other data than {entry['file']}; {advice}")
    lengths = np.diff(arrays["step_offsets"]) + 1
    return cache, np.concatenate([[0], np.cumsum(lengths)]), advice


def load_fruit3d_cache(directory: str | Path, entry: dict[str, Any], arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The state cache of fruit3d shard ``entry``; as :func:`load_cache`."""
    cache, expected, advice = _read_cache(directory, entry, arrays, FRUIT3D_CACHE_KEYS)
    states = int(expected[-1])
    shapes = {"positions": ((states, NUM_POSITIONS, 3), np.float32),
              "position_order": ((states, NUM_POSITIONS, NUM_POSITIONS), np.int8),
              "current_node": ((states,), np.int16), "gp_features": ((states, NUM_ACTION_NODES, 2), np.float32),
              "budget_feature": ((states, NUM_ACTION_NODES), np.float32),
              "action_mask": ((states, NUM_ACTION_NODES), np.bool_)}
    if not np.array_equal(cache["state_offsets"], expected) or any(
            cache[key].shape != shape or cache[key].dtype != dtype for key, (shape, dtype) in shapes.items()):
        raise DatasetError(f"{cache_path(directory, entry)}: state cache inconsistent with {entry['file']}; {advice}")
    if states and (cache["position_order"].min() < 0 or cache["position_order"].max() >= NUM_POSITIONS
                   or cache["current_node"].min() < 0 or cache["current_node"].max() >= NUM_ACTION_NODES):
        raise DatasetError(f"{cache_path(directory, entry)}: state cache has node indices out of range; {advice}")
    return cache


def fruit3d_cached_observations(cache: dict[str, np.ndarray], j: int) -> list[dict[str, Any]]:
    """The observations s_0 ... s_T of episode ``j`` of a shard from its state cache: the keys,
    dtypes and values of :class:`~offripp.envs.fruit3d.Fruit3DEnv`'s observations."""
    r0, r1 = cache["state_offsets"][j], cache["state_offsets"][j + 1]
    yaws = np.arange(NUM_YAWS)
    observations = []
    for r in range(r0, r1):
        node_features = np.empty((NUM_ACTION_NODES, 6), np.float32)
        node_features[:, :3] = np.repeat(cache["positions"][r], NUM_YAWS, axis=0)
        node_features[:, 3] = np.tile(yaws, NUM_POSITIONS)
        node_features[:, 4:] = cache["gp_features"][r]
        order = cache["position_order"][r].astype(np.int64)
        slot_rows = (NUM_YAWS * order[:, :, None] + yaws[None, None, :]).reshape(NUM_POSITIONS, -1)
        observations.append({"node_features": node_features, "neighbors": np.repeat(slot_rows, NUM_YAWS, axis=0),
                             "budget_feature": cache["budget_feature"][r][:, None].copy(),
                             "current_node": int(cache["current_node"][r]),
                             "action_mask": cache["action_mask"][r].astype(np.int8)})
    return observations


def load_cache(directory: str | Path, entry: dict[str, Any], arrays: dict[str, np.ndarray],
               k: int) -> dict[str, np.ndarray]:
    """The state cache of light shard ``entry`` (whose loaded ``arrays`` it must describe) of a
    dataset with ``k`` neighbour slots; raises DatasetError naming the file if it is
    unreadable, built from other data or inconsistent (:func:`load_fruit3d_cache`: fruit3d)."""
    cache, expected, advice = _read_cache(directory, entry, arrays, CACHE_KEYS)
    path = cache_path(directory, entry)
    states = int(expected[-1])
    nodes = int(np.diff(arrays["node_offsets"]).max())
    if (not np.array_equal(cache["state_offsets"], expected)
            or cache["gp_features"].shape != (states, nodes, 2) or cache["gp_features"].dtype != np.float32
            or cache["budget_feature"].shape != (states, nodes) or cache["budget_feature"].dtype != np.float32
            or cache["neighbor_slots"].shape != (states, k) or cache["action_mask"].shape != (states, k)
            or cache["action_mask"].dtype != np.bool_):
        raise DatasetError(f"{path}: state cache inconsistent with {entry['file']}; {advice}")
    return cache


def cached_pieces(arrays: dict[str, np.ndarray], cache: dict[str, np.ndarray],
                  order: Sequence[int]) -> Iterator[dict[str, np.ndarray]]:
    """Episode pieces (exactly what the reader's replay builds) from a shard and its cache."""
    node_offsets, step_offsets, state_offsets = arrays["node_offsets"], arrays["step_offsets"], cache["state_offsets"]
    for j in order:
        n0, n1 = node_offsets[j], node_offsets[j + 1]
        s0, s1 = step_offsets[j], step_offsets[j + 1]
        r0, r1 = state_offsets[j], state_offsets[j + 1]
        n, T = n1 - n0, s1 - s0
        node_features = np.empty((T + 1, n, 4), np.float32)
        node_features[:, :, :2] = arrays["node_coords"][n0:n1].astype(np.float32)
        node_features[:, :, 2:] = cache["gp_features"][r0:r1, :n]
        current = np.empty(T + 1, np.int64)
        current[0] = 1
        current[1:] = arrays["node"][s0:s1]
        yield {
            "node_features": node_features, "budget_feature": cache["budget_feature"][r0:r1, :n, None].copy(),
            "current": current, "neighbor_slots": cache["neighbor_slots"][r0:r1].astype(np.int64),
            "action_mask": cache["action_mask"][r0:r1].copy(),
            **episode_piece_rest(arrays["pos_encoding"][n0:n1], arrays["action"][s0:s1], arrays["reward"][s0:s1],
                                 arrays["behaviour_probs"][s0:s1], arrays["has_probs"][j],
                                 arrays["episode_index"][j], arrays["terminated"][j]),
        }


def light_cached_observations(arrays: dict[str, np.ndarray], cache: dict[str, np.ndarray], j: int,
                         k: int) -> list[dict[str, Any]]:
    """Observation dicts of episode ``j`` of a shard from its state cache (the keys and dtypes
    of the env's observations; the neighbour table comes from the stored nodes)."""
    piece = next(cached_pieces(arrays, cache, [j]))
    n0, n1 = arrays["node_offsets"][j], arrays["node_offsets"][j + 1]
    neighbors = PRMGraph(arrays["node_coords"][n0:n1], k, all_pairs=False).neighbors
    encoding = piece["pos_encoding"][0]
    encoding.flags.writeable = False
    return [{"node_features": piece["node_features"][t], "neighbors": neighbors,
             "budget_feature": piece["budget_feature"][t], "current_node": int(piece["current"][t]),
             "action_mask": piece["action_mask"][t].astype(np.int8), "pos_encoding": encoding}
            for t in range(len(piece["current"]))]
