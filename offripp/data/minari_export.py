"""Export an offripp dataset to a `Minari <https://minari.farama.org>`_ dataset.

    from offripp.data.minari_export import export_minari
    path = export_minari("runs/data/greedy", "offripp/light-greedy-v0", minari_root="/tmp/minari")
    # later, with MINARI_DATASETS_PATH=/tmp/minari:
    dataset = minari.load_dataset("offripp/light-greedy-v0")
    env = dataset.recover_environment()          # gymnasium.make("offripp/LightIntensity-v0", ...)

What is written, per episode (Minari 0.5 conventions, T = number of transitions):

* ``observations``: the env's Dict observation for s_0 ... s_T, each key stacked to
  (T + 1, ...): ``node_features`` (n, 4) float32, ``neighbors`` (n, k) int64,
  ``budget_feature`` (n, 1) float32, ``current_node`` int64, ``action_mask`` (k,) int8 and
  (unless ``include_pos_encoding=False``) ``pos_encoding`` (n, 32) float32. offripp stores
  per-episode data once; the observations are rebuilt bit-exactly by
  :meth:`offripp.data.reader.EpisodeData.observations` (a checked replay of the instance with
  the stored measurements).
* ``actions`` (T,) int64 neighbour slots, ``rewards`` (T,) float64, ``terminations`` /
  ``truncations`` (T,) bool (only the last step can be True).
* ``infos`` (optional; T + 1 rows, row t belongs to s_t as Gymnasium's reset/step infos):
  ``behaviour_probs`` (T + 1, k) float32, the behaviour's action probabilities at s_t (zeros
  when the behaviour has none, and in row T); ``num_measurements`` (T + 1,) int64, the
  measurements taken before s_t.
* episode metadata: ``seed`` = the offripp episode seed, so
  ``dataset.recover_environment().reset(seed=seed)`` draws the episode's instance again;
  plus ``offripp_episode``, ``budget``, ``has_probs``, ``final_cov_trace``, ``final_rmse``,
  ``final_remaining_budget``.

The dataset's ``env_spec`` is ``gymnasium.make("offripp/LightIntensity-v0", **LightConfig
kwargs of the collection, include_pos_encoding=...)`` (string entry point, so
``recover_environment`` works in any process with offripp installed); its observation
space, whose shapes depend on the node count, is shared by every episode. Dataset metadata:
author ``offripp``, ``algorithm_name`` = the behaviour, a description of the source,
``requirements`` = this offripp version, and an ``offripp`` entry with the source manifest's
configuration.

Storage location: ``minari_root`` if given, else ``$MINARI_DATASETS_PATH``, else Minari's
default ``~/.minari/datasets``. Minari resolves dataset ids through ``MINARI_DATASETS_PATH``
only, so the variable is set for the duration of the export (not thread-safe) and must be
set (to the same root) when loading. A dataset id ``namespace/name-vN`` is stored under
``ROOT/namespace/name-vN``; the namespace is created if needed. The dataset is written under
a hidden staging folder of the root and moved into place when complete, so a failed or
interrupted export leaves no partial dataset (and ``overwrite=True`` keeps the old one
until the new one is complete).

Fruit3d datasets export the same way, with ``gymnasium.make("offripp/Fruit3D-v0", **Fruit3DConfig
kwargs of the collection)`` as the env: observations ``node_features`` (80, 6) float32,
``neighbors`` (80, 80) int64, ``budget_feature`` (80, 1) float32, ``current_node`` int64,
``action_mask`` (80,) int8, rebuilt by the verified replay from the stored seed and actions
(:mod:`offripp.data.fruit3d`); infos ``behaviour_probs`` (T + 1, 80) only (no measurement
counts); episode metadata ``seed`` = the env's reset seed (``recover_environment().reset(seed=seed)``
replays the episode's world and budget), ``offripp_episode``, ``budget``, ``has_probs``,
``final_detection_rate``, ``final_cov_trace``, ``final_remaining_budget``. ~52 kB per step
uncompressed (the neighbour table), against ~160 B in the offripp shard.

Size: Minari stores the full observation of every step, which repeats the (n, k) int64
neighbour table and the (n, 32) encoding, so an export is far larger than the offripp
shards. Measured on 10 greedy episodes (839 steps) at the paper's setting (402 nodes,
k = 20): offripp ~470 B per step; Minari hdf5 (uncompressed) ~132 KB per step (~280x),
parquet ~35 KB (~75x); with ``include_pos_encoding=False`` hdf5 ~78 KB, parquet ~14 KB.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import gymnasium as gym
import numpy as np

from offripp import __version__
from offripp.data.format import DatasetError
from offripp.data.reader import OfflineDataset
from offripp.envs import FRUIT3D_ID, LIGHT_INTENSITY_ID  # importing offripp.envs registers both ids

MINARI_MISSING = "Minari is not installed: pip install 'offripp[minari]' (or pip install 'minari[hdf5]')"


def _import_minari():
    try:
        import minari
    except ImportError as err:
        raise RuntimeError(f"{MINARI_MISSING} ({err})") from None
    return minari


@contextlib.contextmanager
def _datasets_path(root: str | Path | None) -> Iterator[None]:
    """Point Minari at ``root`` (MINARI_DATASETS_PATH) for the duration of the block."""
    if root is None:
        yield
        return
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(Path(root).expanduser().resolve())
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


# ----------------------------------------------------------------------------- episodes
def _buffer(episode, observations: list[dict[str, Any]], include_infos: bool, k: int):
    """A Minari EpisodeBuffer of one offripp episode (reader EpisodeData) and its T + 1
    rebuilt observations."""
    from minari.data_collector import EpisodeBuffer

    steps = len(episode.action)
    obs = {key: np.stack([np.asarray(o[key]) for o in observations]) for key in observations[0]}
    obs["current_node"] = obs["current_node"].astype(np.int64)
    terminations = np.zeros(steps, dtype=bool)
    truncations = np.zeros(steps, dtype=bool)
    if steps:
        terminations[-1], truncations[-1] = episode.terminated, episode.truncated
    infos = None
    if include_infos:
        probs = np.zeros((steps + 1, k), dtype=np.float32)
        if episode.has_probs:
            probs[:steps] = episode.behaviour_probs
        infos = {"behaviour_probs": probs}
        if hasattr(episode, "measurement_offsets"):  # light only
            # 1-D infos as lists: Minari 0.5.4's arrow/parquet reader cannot decode 1-D arrays.
            infos["num_measurements"] = np.asarray(episode.measurement_offsets, dtype=np.int64).tolist()
    return EpisodeBuffer(seed=int(episode.seed), observations=obs,
                         actions=np.asarray(episode.action, dtype=np.int64),
                         rewards=np.asarray(episode.reward, dtype=np.float64),
                         terminations=terminations, truncations=truncations, infos=infos)


def _episode_metadata(episode) -> dict[str, Any]:
    quality = ({"final_detection_rate": float(episode.final_detection_rate)} if hasattr(episode, "final_detection_rate")
               else {"final_rmse": float(episode.final_rmse)})
    return {"offripp_episode": int(episode.index), "budget": float(episode.budget),
            "has_probs": bool(episode.has_probs), "final_cov_trace": float(episode.final_cov_trace),
            **quality, "final_remaining_budget": float(episode.remaining_budget)}


# ----------------------------------------------------------------------------- export
def export_minari(directory: str | Path, dataset_id: str = "offripp/light-greedy-v0",
                  minari_root: str | Path | None = None, *, data_format: str = "hdf5",
                  include_infos: bool = True, include_pos_encoding: bool = True,
                  overwrite: bool = False) -> Path:
    """Write the offripp dataset in ``directory`` as the Minari dataset ``dataset_id``.

    Args:
        directory: a complete offripp dataset folder (manifest + shards).
        dataset_id: Minari id ``(namespace/)name-vN``.
        minari_root: where Minari datasets live (default: ``$MINARI_DATASETS_PATH`` or
            ``~/.minari/datasets``).
        data_format: a Minari storage format: ``hdf5`` (needs h5py), ``arrow`` or
            ``parquet`` (need pyarrow; parquet is compressed, ~4x smaller than hdf5 here).
        include_infos: also write per-step infos (see the module docstring).
        include_pos_encoding: keep ``pos_encoding`` in the observations (constant within an
            episode, ~40% of the uncompressed size); False also records
            ``include_pos_encoding=False`` in the env spec, so the recovered env's
            observations match the dataset's. Light only (fruit3d observations have none).
        overwrite: replace an existing Minari dataset with the same id (else ValueError).

    Returns:
        the Minari dataset's folder (``ROOT/dataset_id``; the data are in its ``data/``).

    Raises:
        RuntimeError: Minari (or the storage backend) is not installed.
        DatasetError: the offripp dataset is missing, incomplete, corrupt, or its replay does
            not reproduce the stored episode.
        ValueError: a malformed ``dataset_id``, or the dataset exists and not ``overwrite``.
    """
    minari = _import_minari()
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.namespace import create_namespace, list_local_namespaces
    from minari.storage import get_dataset_path

    data = OfflineDataset(directory)  # DatasetError if missing, incomplete or inconsistent
    parse_dataset_id(dataset_id)  # ValueError on a malformed id, before any work
    with _datasets_path(minari_root):
        root = Path(get_dataset_path())
        target = Path(get_dataset_path(dataset_id))
        if target.exists() and not overwrite:
            raise ValueError(f"a Minari dataset {dataset_id!r} already exists at {target} "
                             "(pass overwrite=True to replace it)")
    # Minari skips hidden folders, so a staging root inside the root is invisible to it and
    # on the same file system (the final move is a rename).
    staging = Path(tempfile.mkdtemp(prefix=".offripp-export-", dir=root))
    env = _MINARI_TASKS[data.task].make_env(data.env_config, bool(include_pos_encoding))
    try:
        with _datasets_path(staging):
            _write(minari, env, data, dataset_id, data_format, include_infos)
            staged = Path(get_dataset_path(dataset_id))
        with _datasets_path(minari_root):
            namespace = parse_dataset_id(dataset_id)[0]
            if namespace is not None and namespace not in list_local_namespaces():
                create_namespace(namespace)
            target.parent.mkdir(parents=True, exist_ok=True)
            if target.exists():  # overwrite=True (checked above)
                shutil.rmtree(target)
            os.replace(staged, target)
    except ImportError as err:  # the storage backend (h5py / pyarrow)
        raise RuntimeError(f"{MINARI_MISSING} ({err})") from None
    finally:
        env.close()
        shutil.rmtree(staging, ignore_errors=True)
    return target


def _light_observations(episode: Any, env_config: Any, include_pos: bool) -> list[dict[str, Any]]:
    n = env_config.num_nodes + 2
    if episode.num_nodes != n:
        raise DatasetError(f"{episode.where()}: {episode.num_nodes} nodes, the dataset's env has {n}")
    observations = episode.observations(verify_encoding=include_pos)
    if not include_pos:
        for obs in observations:
            obs.pop("pos_encoding", None)
    return observations


@dataclass(frozen=True)
class _MinariTask:
    """What the export does differently per task: the env Minari records (env config,
    include_pos_encoding), an episode's observations by exact replay (episode, env config,
    include_pos_encoding) and the one-line setting of the description (env config, k)."""

    make_env: Callable[[Any, bool], Any]
    observations: Callable[[Any, Any, bool], list[dict[str, Any]]]
    setting: Callable[[Any, int], str]


_MINARI_TASKS: dict[str, _MinariTask] = {
    "light": _MinariTask(
        make_env=lambda config, include_pos: gym.make(LIGHT_INTENSITY_ID, **config.env_kwargs(),
                                                      include_pos_encoding=include_pos),
        observations=_light_observations,
        setting=lambda config, k: f"light intensity, {config.num_nodes} PRM nodes + start and destination, k = {k}"),
    "fruit3d": _MinariTask(
        make_env=lambda config, include_pos: gym.make(FRUIT3D_ID, **config.env_kwargs()),  # no positional encoding
        observations=lambda episode, config, include_pos: episode.observations(),  # the verified replay
        setting=lambda config, k: (f"3D fruit identification on the {config.lattice_size}^3 x 4 pose lattice, "
                                   f"{config.layout} layout, 80 action-nodes")),
}


def _write(minari, env, data, dataset_id: str, data_format: str, include_infos: bool) -> None:
    """Create the Minari dataset under the current MINARI_DATASETS_PATH."""
    env_config = data.env_config
    task = _MINARI_TASKS[data.task]
    k = int(env.action_space.n)
    include_pos = "pos_encoding" in env.observation_space.spaces
    metadatas: list[dict[str, Any]] = []

    def buffers():
        for episode in data.iter_episodes():  # one shard in memory at a time
            observations = task.observations(episode, env_config, include_pos)
            metadatas.append(_episode_metadata(episode))
            yield _buffer(episode, observations, include_infos, k)

    manifest = data.manifest
    setting = task.setting(env_config, k)
    description = (
        f"offripp informative path planning dataset exported from {data.directory.resolve()}: "
        f"{data.num_episodes} episodes, {data.num_transitions} transitions of behaviour {data.behaviour!r} "
        f"(collection seed {data.config.seed}); {setting}, budgets {tuple(env_config.budget_range)}; "
        f"{manifest.get('created_by', 'offripp')}. Observations are the env's Dict observations rebuilt by "
        "exact replay; the episode metadata 'seed' reproduces the instance with "
        "recover_environment().reset(seed=seed)."
    )
    with warnings.catch_warnings():
        # Minari warns about every unset optional field (email, permalink, ...).
        warnings.filterwarnings("ignore", message=r".*is set to None.*", category=UserWarning)
        # ``buffer`` is consumed once and lazily: one episode's observations in memory at a time.
        dataset = minari.create_dataset_from_buffers(
            dataset_id=dataset_id, buffer=buffers(), env=env, eval_env=env.spec,
            algorithm_name=data.behaviour, author="offripp", description=description,
            data_format=data_format, requirements=[f"offripp=={__version__}"])
    storage = dataset.storage
    storage.update_episode_metadata(metadatas, range(len(metadatas)))
    storage.update_metadata({"offripp": {"source": str(data.directory.resolve()), "format": manifest.get("format"),
                                         "created_by": manifest.get("created_by"), "config": manifest["config"]}})
