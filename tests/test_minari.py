"""Export to Minari: a tiny greedy dataset round-trips through minari.load_dataset."""

from __future__ import annotations

import numpy as np
import pytest

from _helpers import require_module  # tests/ is on sys.path under pytest
minari = require_module("minari")

from offripp.config import CollectConfig, LightConfig  # noqa: E402
from offripp.collect import collect  # noqa: E402
from offripp.data.format import DatasetError, load_shard, read_manifest, write_manifest  # noqa: E402
from offripp.data.minari_export import export_minari  # noqa: E402
from offripp.envs.light import LightIntensityEnv  # noqa: E402

DATASET_ID = "offripp/light-greedy-test-v0"
BACKENDS = {"hdf5": "h5py", "parquet": "pyarrow"}
SMALL_ENV = dict(num_nodes=30, budget_range=(2.0, 2.5))


def _need_backend(data_format: str) -> None:
    """Minari's storage backend for ``data_format`` (a skip without it; CI installs both)."""
    require_module(BACKENDS[data_format])


@pytest.fixture(scope="module")
def offripp_dataset(tmp_path_factory):
    directory = tmp_path_factory.mktemp("greedy")
    config = CollectConfig(behaviour="greedy", episodes=4, episodes_per_shard=2,
                           env=LightConfig(**SMALL_ENV), workers=1)
    collect(config, directory, progress=False)
    return directory, config


def _shard_episodes(directory):
    manifest = read_manifest(directory)
    for key in sorted(manifest["shards"]):
        arrays = load_shard(directory, manifest["shards"][key])
        offsets = arrays["step_offsets"]
        for j in range(len(arrays["episode_index"])):
            yield arrays, j, slice(int(offsets[j]), int(offsets[j + 1]))


@pytest.mark.parametrize("data_format", ["hdf5", "parquet"])
def test_export_round_trip(offripp_dataset, tmp_path, monkeypatch, data_format):
    _need_backend(data_format)
    directory, config = offripp_dataset
    root = tmp_path / "minari"
    path = export_minari(directory, DATASET_ID, minari_root=root, data_format=data_format)
    assert path == root.resolve() / DATASET_ID and (path / "data").is_dir()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    dataset = minari.load_dataset(DATASET_ID)

    assert dataset.total_episodes == 4
    assert DATASET_ID in minari.list_local_datasets()
    metadata = dataset.storage.metadata
    assert metadata["author"] == {"offripp"} and metadata["algorithm_name"] == "greedy"
    assert "greedy" in metadata["description"] and metadata["data_format"] == data_format

    episodes = list(dataset.iterate_episodes())
    episode_metadata = list(dataset.storage.get_episode_metadata(range(4)))
    shards = list(_shard_episodes(directory))
    assert dataset.total_steps == sum(s.stop - s.start for _, _, s in shards)
    n = config.env.num_nodes + 2
    for episode, meta, (arrays, j, steps) in zip(episodes, episode_metadata, shards):
        length = steps.stop - steps.start
        np.testing.assert_array_equal(episode.actions, arrays["action"][steps])
        np.testing.assert_array_equal(episode.rewards, arrays["reward"][steps])
        assert len(episode) == length and episode.observations["node_features"].shape == (length + 1, n, 4)
        assert not episode.terminations[:-1].any() and not episode.truncations[:-1].any()
        assert episode.terminations[-1] == arrays["terminated"][j]
        assert episode.truncations[-1] == arrays["truncated"][j]
        assert meta["seed"] == arrays["episode_seed"][j] and meta["offripp_episode"] == arrays["episode_index"][j]
        np.testing.assert_array_equal(episode.observations["current_node"][1:], arrays["node"][steps])
        moffsets = arrays["measurement_offsets"][steps.start:steps.stop + 1]
        np.testing.assert_array_equal(episode.infos["num_measurements"], moffsets - moffsets[0])
        assert episode.infos["behaviour_probs"].shape == (length + 1, config.env.k)
        assert meta["final_remaining_budget"] == arrays["remaining_budget"][j]

        # s_0 is exactly the collection env's reset observation for the episode seed
        reset_obs, _ = LightIntensityEnv(**config.env.env_kwargs()).reset(seed=int(meta["seed"]))
        for key, value in reset_obs.items():
            np.testing.assert_array_equal(episode.observations[key][0], value, err_msg=key)
        assert dataset.observation_space.contains({key: value[-1] for key, value in episode.observations.items()})

    env = dataset.recover_environment()
    assert isinstance(env.unwrapped, LightIntensityEnv)
    assert env.unwrapped.num_nodes == n and env.unwrapped.k == config.env.k
    assert env.observation_space == dataset.observation_space
    obs, _ = env.reset(seed=int(episode_metadata[0]["seed"]))
    np.testing.assert_array_equal(obs["node_features"], episodes[0].observations["node_features"][0])
    env.close()


def test_export_without_pos_encoding(offripp_dataset, tmp_path, monkeypatch):
    _need_backend("hdf5")
    directory, _ = offripp_dataset
    export_minari(directory, "offripp/light-nopos-v0", minari_root=tmp_path, include_pos_encoding=False,
                  include_infos=False)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    dataset = minari.load_dataset("offripp/light-nopos-v0")
    episode = dataset[0]
    assert "pos_encoding" not in episode.observations and "pos_encoding" not in dataset.observation_space.spaces
    env = dataset.recover_environment()
    obs, _ = env.reset(seed=int(next(iter(dataset.storage.get_episode_metadata([0])))["seed"]))
    assert set(obs) == set(episode.observations)
    np.testing.assert_array_equal(obs["budget_feature"], episode.observations["budget_feature"][0])
    env.close()


def test_export_refuses_existing_and_incomplete(offripp_dataset, tmp_path):
    _need_backend("hdf5")
    directory, _ = offripp_dataset
    path = export_minari(directory, DATASET_ID, minari_root=tmp_path)
    with pytest.raises(ValueError, match="already exists"):
        export_minari(directory, DATASET_ID, minari_root=tmp_path)
    assert (path / "data").is_dir()  # the refused export left the existing one alone
    export_minari(directory, DATASET_ID, minari_root=tmp_path, overwrite=True)

    incomplete = tmp_path / "incomplete"
    collect(CollectConfig(behaviour="greedy", episodes=1, env=LightConfig(**SMALL_ENV), workers=1),
            incomplete, progress=False)
    manifest = read_manifest(incomplete)
    manifest["complete"] = False
    write_manifest(incomplete, manifest)
    with pytest.raises(DatasetError, match="incomplete"):
        export_minari(incomplete, "offripp/incomplete-v0", minari_root=tmp_path / "m")
    assert not (tmp_path / "m" / "offripp" / "incomplete-v0").exists()


def test_tampered_dataset_is_rejected_and_cleaned_up(offripp_dataset, tmp_path, monkeypatch):
    """A replay that does not reproduce the stored rewards fails, leaves no partial dataset
    and does not destroy the dataset it was asked to overwrite."""
    _need_backend("hdf5")
    root = tmp_path / "m"
    export_minari(offripp_dataset[0], "offripp/tampered-v0", minari_root=root)
    directory = tmp_path / "tampered"
    collect(CollectConfig(behaviour="greedy", episodes=1, env=LightConfig(**SMALL_ENV), workers=1),
            directory, progress=False)
    manifest = read_manifest(directory)
    entry = manifest["shards"]["00000"]
    arrays = load_shard(directory, entry)
    arrays["reward"] = arrays["reward"] + 0.5
    from offripp.data.format import write_shard
    entry["sha256"], entry["bytes"] = write_shard(directory / entry["file"], arrays)
    write_manifest(directory, manifest)
    with pytest.raises(DatasetError, match="replayed reward"):
        export_minari(directory, "offripp/other-v0", minari_root=root)
    with pytest.raises(DatasetError, match="replayed reward"):
        export_minari(directory, "offripp/tampered-v0", minari_root=root, overwrite=True)
    assert not (root / "offripp" / "other-v0").exists()
    assert not [p.name for p in root.iterdir() if p.name.startswith(".")]  # no staging left behind
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    assert minari.list_local_datasets() and minari.load_dataset("offripp/tampered-v0").total_episodes == 4


def test_missing_minari_is_a_clear_error(monkeypatch, offripp_dataset, tmp_path):
    import builtins

    real_import = builtins.__import__

    def no_minari(name, *args, **kwargs):
        if name == "minari" or name.startswith("minari."):
            raise ImportError("No module named 'minari'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_minari)
    with pytest.raises(RuntimeError, match=r"pip install 'offripp\[minari\]'"):
        export_minari(offripp_dataset[0], "offripp/x-v0", minari_root=tmp_path)


def test_fruit3d_export_round_trip_and_recovered_env_replays_it(tmp_path, monkeypatch):
    """A fruit3d dataset exports with the verified replay's observations; the recovered env,
    reset with an episode's metadata seed and fed its actions, plays the same episode."""
    _need_backend("hdf5")
    from offripp.config import Fruit3DConfig
    from offripp.data.reader import OfflineDataset

    directory = tmp_path / "fruit3d"
    collect(CollectConfig(task="fruit3d", behaviour="random", episodes=2, episodes_per_shard=2, workers=1,
                          fruit3d=Fruit3DConfig(lattice_size=6, budget_range=(1.0, 1.5))), directory, progress=False)
    root = tmp_path / "minari"
    export_minari(directory, "offripp/fruit3d-random-test-v0", minari_root=root)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    dataset = minari.load_dataset("offripp/fruit3d-random-test-v0")
    assert dataset.total_episodes == 2 and "3D fruit identification" in dataset.storage.metadata["description"]
    stored = list(OfflineDataset(directory).iter_episodes())
    env = dataset.recover_environment()
    for episode, meta, source in zip(dataset.iterate_episodes(), dataset.storage.get_episode_metadata(range(2)),
                                     stored):
        replayed = source.observations()
        np.testing.assert_array_equal(episode.actions, source.action)
        np.testing.assert_array_equal(episode.rewards, source.reward)
        for key in ("node_features", "neighbors", "budget_feature", "action_mask"):
            np.testing.assert_array_equal(episode.observations[key], np.stack([o[key] for o in replayed]))
        assert episode.infos["behaviour_probs"].shape == (len(source) + 1, 80)
        assert meta["final_detection_rate"] == source.final_detection_rate and meta["seed"] == source.seed
        obs, _ = env.reset(seed=int(meta["seed"]))
        np.testing.assert_array_equal(obs["node_features"], episode.observations["node_features"][0])
        for t, action in enumerate(episode.actions):
            obs, reward, *_ = env.step(int(action))
            assert reward == pytest.approx(float(episode.rewards[t]), rel=1e-6, abs=1e-9)
