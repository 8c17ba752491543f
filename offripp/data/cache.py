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
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
from tqdm.auto import tqdm

from offripp.config import EnvConfig
from offripp.data.format import DatasetError, atomic_write_bytes, load_shard

CACHE_DIR = "cache"
CACHE_KEYS = ("source_sha256", "state_offsets", "gp_features", "budget_feature", "neighbor_slots", "action_mask")


def cache_path(directory: str | Path, entry: dict[str, Any]) -> Path:
    """Where the state cache of shard ``entry`` lives."""
    return Path(directory) / CACHE_DIR / entry["file"].replace(".npz", ".states.npz")


def has_cache(directory: str | Path, entry: dict[str, Any]) -> bool:
    return cache_path(directory, entry).is_file()


def build_shard_cache(directory: str, entry: dict[str, Any], env_config: dict[str, Any]) -> dict[str, Any]:
    """Replay shard ``entry`` (every check of the replay, checksum verified) and write its
    state cache atomically; returns {"shard", "bytes", "states"} (a picklable task)."""
    from offripp.data.reader import check_shard_shapes, episode_arrays, episodes_of_shard

    config = EnvConfig.from_dict(env_config)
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
    buffer = io.BytesIO()
    np.savez(buffer, **cache)
    path = cache_path(directory, entry)
    path.parent.mkdir(exist_ok=True)
    atomic_write_bytes(path, buffer.getvalue())
    return {"shard": entry["shard"], "bytes": buffer.tell(), "states": states}


def build_cache(dataset: Any, workers: int = 1, rebuild: bool = False, progress: bool = True) -> dict[str, Any]:
    """Write the state cache of every shard of ``dataset`` (an OfflineDataset) that has none
    (all of them with ``rebuild``); resumable: finished shard caches are kept. Returns
    {"shards": built now, "bytes": total cache size, "states": states cached now}."""
    from offripp.parallel import run_tasks

    if getattr(dataset, "task", "light") != "light":
        raise DatasetError(f"{dataset.directory}: the state cache is for light datasets; a {dataset.task} dataset "
                           "is replayed from its seeds (no cache)")
    todo = [entry for entry in dataset.shards if rebuild or not has_cache(dataset.directory, entry)]
    tasks = [(str(dataset.directory), entry, dataset.env_config.to_dict()) for entry in todo]
    states = 0
    with tqdm(total=len(tasks), desc="cache states", unit="shard", disable=not progress) as bar:
        for result in run_tasks(build_shard_cache, tasks, workers):
            states += result["states"]
            bar.update(1)
    total = sum(cache_path(dataset.directory, e).stat().st_size for e in dataset.shards
                if has_cache(dataset.directory, e))
    return {"shards": len(tasks), "bytes": total, "states": states}


def load_cache(directory: str | Path, entry: dict[str, Any], arrays: dict[str, np.ndarray], k: int) -> dict[str, np.ndarray]:
    """The state cache of shard ``entry`` (whose loaded ``arrays`` it must describe); raises
    DatasetError naming the file if it is unreadable, built from other data or inconsistent."""
    path = cache_path(directory, entry)
    advice = f"delete it or rebuild it with `offripp dataset cache {Path(directory)} --rebuild`"
    try:
        with np.load(path, allow_pickle=False) as archive:
            cache = {key: archive[key] for key in CACHE_KEYS}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise DatasetError(f"{path}: unreadable state cache ({err}); {advice}") from None
    if str(cache["source_sha256"]) != entry["sha256"]:
        raise DatasetError(f"{path}: state cache built from other data than {entry['file']}; {advice}")
    lengths = np.diff(arrays["step_offsets"]) + 1
    expected = np.concatenate([[0], np.cumsum(lengths)])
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
    from offripp.data.reader import episode_piece_rest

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
