"""One registry of what differs between the tasks' datasets: :data:`CODECS`.

A dataset's task (its manifest's ``task``; light when absent) picks a :class:`DatasetCodec`:
how a loaded shard becomes episodes, which shape checks it must pass, how an episode is
replayed and verified, and how the shard's state cache is built and read. The reader
(:mod:`offripp.data.reader`), the training sequences (:mod:`offripp.data.sequences`) and
the cache (:mod:`offripp.data.cache`) go through it instead of testing the task's name, so
a new task adds one codec here (and its shard keys in :mod:`offripp.data.format`).

Every function takes the task's env config (:class:`~offripp.config.LightConfig` or
:class:`~offripp.config.Fruit3DConfig`, the dataset's ``env_config``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np
from tqdm.auto import tqdm

from offripp.config import ConfigBase, Fruit3DConfig, LightConfig
from offripp.data import cache, fruit3d, light
from offripp.data.format import DatasetError, manifest_field_order
from offripp.parallel import run_tasks

Arrays = dict[str, np.ndarray]


@dataclass(frozen=True)
class DatasetCodec:
    """The task-specific side of a dataset (see the module docs)."""

    task: str
    config_class: type[ConfigBase]
    # (arrays, env config, source, order) -> the shard's episodes (order: their positions, None = all)
    episodes_of_shard: Callable[[Arrays, Any, str, Iterable[int] | None], Iterator[Any]]
    # (arrays, env config, path): shape and range checks beyond format.check_shard_structure
    check_shapes: Callable[[Arrays, Any, Path], None]
    # episode -> None: the full replay with every check (DatasetError on a mismatch)
    verify_episode: Callable[[Any], None]
    # episode -> zero-argument callable returning s_0 ... s_T for training (checked replay)
    training_observations: Callable[[Any], Callable[[], list[dict[str, Any]]]]
    # (directory, entry, env config dict) -> {"shard", "bytes", "states"}: a picklable task
    build_shard_cache: Callable[[str, dict[str, Any], dict[str, Any]], dict[str, Any]]
    # (directory, entry, arrays, env config) -> the shard's cache arrays (checked)
    load_cache: Callable[[Any, dict[str, Any], Arrays, Any], Arrays]
    # (arrays, cache, j, env config) -> s_0 ... s_T of episode j from the cache
    cached_observations: Callable[[Arrays, Arrays, int, Any], list[dict[str, Any]]]
    # Whether flat transition batches (OfflineDataset.iter_transitions) exist for the task.
    flat_transitions: bool
    # The dataset summary (offripp dataset info): the shard array of the task's own final
    # metric, its label (padded for the summary's column), the name of the trace, and the
    # env's settings (dict and one line).
    metric: str
    metric_label: str
    trace_label: str
    # The picture (offripp dataset plot): the metric's axis label, and what an episode that
    # did not terminate is.
    metric_axis: str
    unfinished_label: str
    env_info: Callable[[Any], dict[str, Any]]
    env_line: Callable[[dict[str, Any]], str]
    # (manifest, env config, manifest path): the manifest's task-specific fields agree with its
    # collection config (DatasetError otherwise)
    check_manifest: Callable[[dict[str, Any], Any, Path], None] = lambda manifest, config, path: None


def _light_training_observations(episode: light.EpisodeData) -> Callable[[], list[dict[str, Any]]]:
    # The stored positional encoding, as the reader's training iterators use: no
    # eigen-decomposition per episode, and no DatasetError on a machine whose LAPACK rounds an
    # eigenvector differently from the collecting one.
    return functools.partial(episode.observations, verify_encoding=False)


def _check_light_manifest(manifest: dict[str, Any], config: LightConfig, path: Path) -> None:
    # The instances' version: a manifest and config that disagree on it would train on one
    # field order and evaluate on another.
    order = manifest_field_order(manifest)
    if order != config.field_order:
        raise DatasetError(f"{path}: the manifest says field order {order!r}, its config {config.field_order!r}")


CODECS: dict[str, DatasetCodec] = {
    "light": DatasetCodec(
        task="light", config_class=LightConfig,
        episodes_of_shard=light.episodes_of_shard,
        check_shapes=lambda arrays, config, path: light.check_shard_shapes(arrays, config.k, path),
        verify_episode=lambda episode: light.replay(episode, lambda obs: None, verify_encoding=True),
        training_observations=_light_training_observations,
        build_shard_cache=cache.build_shard_cache,
        load_cache=lambda directory, entry, arrays, config: cache.load_cache(directory, entry, arrays, config.k),
        cached_observations=lambda arrays, shard_cache, j, config: cache.light_cached_observations(
            arrays, shard_cache, j, config.k),
        flat_transitions=True, metric="final_rmse", metric_label="final RMSE   ", trace_label="Tr(P)",
        metric_axis="final RMSE", unfinished_label="did not reach the destination",
        env_info=lambda env: {"num_nodes": env.num_nodes + 2, "k": env.k,
                              "measurement_noise_std": env.measurement_noise_std, "field_order": env.field_order},
        env_line=lambda info: (f"{info['num_nodes']} nodes, k = {info['k']}, budgets {tuple(info['budget_range'])}, "
                               f"noise std {info['measurement_noise_std']}, seed {info['seed']}"
                               + (f", field order {info['field_order']}" if "field_order" in info else "")),
        check_manifest=_check_light_manifest),
    "fruit3d": DatasetCodec(
        task="fruit3d", config_class=Fruit3DConfig,
        episodes_of_shard=fruit3d.fruit3d_episodes_of_shard,
        check_shapes=lambda arrays, config, path: fruit3d.check_fruit3d_shard_shapes(arrays, path),
        verify_episode=lambda episode: fruit3d.replay_fruit3d(episode, lambda obs: None),
        # the verified replay from the stored seed and actions
        training_observations=lambda episode: episode.observations,
        build_shard_cache=cache.build_fruit3d_shard_cache,
        load_cache=lambda directory, entry, arrays, config: cache.load_fruit3d_cache(directory, entry, arrays),
        cached_observations=lambda arrays, shard_cache, j, config: cache.fruit3d_cached_observations(
            shard_cache, j),
        flat_transitions=False, metric="final_detection_rate", metric_label="detection    ", trace_label="trace",
        metric_axis="detection rate", unfinished_label="stopped at the decision cap",
        env_info=lambda env: {"lattice_size": env.lattice_size, "layout": env.layout},
        env_line=lambda info: (f"fruit3d, lattice {info['lattice_size']}^3 x 4, layout {info['layout']}, "
                               f"budgets {tuple(info['budget_range'])}, seed {info['seed']} "
                               "(the env replays from seeds)")),
}


def codec(task: str) -> DatasetCodec:
    """The codec of ``task``; ValueError naming the known tasks otherwise."""
    if task not in CODECS:
        raise ValueError(f"no dataset codec for task {task!r}; known: {', '.join(CODECS)}")
    return CODECS[task]


def build_cache(dataset: Any, workers: int = 1, rebuild: bool = False, progress: bool = True) -> dict[str, Any]:
    """Write the state cache of every shard of ``dataset`` (an OfflineDataset) that has none
    (all of them with ``rebuild``); resumable: finished shard caches are kept. Returns
    {"shards": built now, "bytes": total cache size, "states": states cached now}."""
    build = codec(dataset.task).build_shard_cache
    todo = [entry for entry in dataset.shards if rebuild or not cache.has_cache(dataset.directory, entry)]
    tasks = [(str(dataset.directory), entry, dataset.env_config.to_dict()) for entry in todo]
    states = 0
    with tqdm(total=len(tasks), desc="cache states", unit="shard", disable=not progress) as bar:
        for result in run_tasks(build, tasks, workers):
            states += result["states"]
            bar.update(1)
    total = sum(cache.cache_path(dataset.directory, e).stat().st_size for e in dataset.shards
                if cache.has_cache(dataset.directory, e))
    return {"shards": len(tasks), "bytes": total, "states": states}
