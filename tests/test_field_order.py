"""The light instances' version (the field's draw order) in configs, envs, datasets
and evaluations: new work draws in the reference's "interleaved" order and records it;
anything that does not record an order is the old "blocked" order and keeps drawing,
loading, replaying and resuming exactly as before; the two are never mixed in one folder."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from gymnasium.utils import seeding

from offripp.config import CollectConfig, ConfigError, LightConfig, EvalConfig, collect_preset, eval_preset
from offripp.collect import collect, episode_seed
from offripp.data.format import DatasetError, load_shard, read_manifest, write_manifest
from offripp.data.reader import OfflineDataset, dataset_info
from offripp.envs.light import Instance, LightIntensityEnv
from offripp.eval.runner import evaluation_instance

SMALL = LightConfig(num_nodes=30, budget_range=(2.0, 2.5))


def _config(order: str, episodes: int = 4) -> CollectConfig:
    return CollectConfig(behaviour="greedy", episodes=episodes, episodes_per_shard=2,
                         env=SMALL.replace(field_order=order), workers=1)


def _blocked_means(seed: int) -> np.ndarray:
    """The means the blocked order draws from an instance seed, written out independently:
    the count, then all the means in one block."""
    rng = np.random.RandomState(seed)
    return rng.rand(int(rng.randint(8, 13)), 2)


def _instance_seed(episode_seed_value: int) -> int:
    """The instance seed a collection env draws after ``reset(seed=...)`` (its first draw)."""
    rng, _ = seeding.np_random(episode_seed_value)
    return int(rng.integers(2**31 - 1))


# ----------------------------------------------------------------------------- configs
def test_config_default_is_interleaved_and_a_config_without_the_key_is_blocked():
    """A new LightConfig (and every preset) draws the reference's instances; a saved config
    that predates the version (no ``field_order``, also nested in an evaluation or a
    collection config) loads as the blocked order it was made with."""
    assert LightConfig().field_order == "interleaved"
    assert eval_preset("paper").env.field_order == "interleaved"
    assert collect_preset("paper").env.field_order == "interleaved"
    old_env = {key: value for key, value in LightConfig().to_dict().items() if key != "field_order"}
    assert LightConfig.from_dict(old_env).field_order == "blocked"
    assert EvalConfig.from_dict({"env": old_env}).env.field_order == "blocked"
    assert CollectConfig.from_dict({"env": old_env}).env.field_order == "blocked"
    assert LightConfig.from_dict(LightConfig().to_dict()).field_order == "interleaved"  # round trip keeps it
    assert LightConfig().env_kwargs()["field_order"] == "interleaved"
    with pytest.raises(ConfigError, match="field_order must be one of interleaved, blocked"):
        LightConfig(field_order="sorted").validate()


def test_saved_evaluation_config_records_the_order(tmp_path):
    """config.json of an evaluation names the order; one without it replays the blocked instances."""
    path = EvalConfig(env=LightConfig(num_nodes=20)).save(tmp_path / "config.json")
    assert json.loads(path.read_text())["env"]["field_order"] == "interleaved"
    data = json.loads(path.read_text())
    del data["env"]["field_order"]
    path.write_text(json.dumps(data))
    old = EvalConfig.load(path)
    assert old.env.field_order == "blocked"
    instance = evaluation_instance(old.env, 8.0, 0, 0)
    assert instance.field_order == "blocked"
    np.testing.assert_array_equal(instance.field_means, _blocked_means(101))


# ----------------------------------------------------------------------------- env
def test_env_samples_in_its_order():
    """The env's own instances follow ``field_order``: same seed, same roadmap and budget, the
    blocked order's means are the block draw of the instance seed."""
    new = LightIntensityEnv(num_nodes=30)
    old = LightIntensityEnv(num_nodes=30, field_order="blocked")
    new.reset(seed=7)
    old.reset(seed=7)
    assert new.instance.field_order == "interleaved" and old.instance.field_order == "blocked"
    np.testing.assert_array_equal(new.instance.node_coords, old.instance.node_coords)
    assert new.instance.budget == old.instance.budget
    np.testing.assert_array_equal(old.instance.field_means, _blocked_means(_instance_seed(7)))
    assert not np.array_equal(new.instance.field_means, old.instance.field_means)
    with pytest.raises(ValueError, match="field order"):
        LightIntensityEnv(num_nodes=30, field_order="sorted")


# ----------------------------------------------------------------------------- datasets
@pytest.fixture(scope="module")
def blocked_dataset(tmp_path_factory):
    directory = tmp_path_factory.mktemp("blocked")
    collect(_config("blocked"), directory, progress=False)
    return directory


def test_new_dataset_records_the_order(tmp_path):
    """A new collection's manifest names the order (top level and config.env), the reader
    and ``dataset info`` report it, and its episodes carry it."""
    collect(_config("interleaved", episodes=2), tmp_path, progress=False)
    manifest = read_manifest(tmp_path)
    assert manifest["field_order"] == "interleaved" and manifest["config"]["env"]["field_order"] == "interleaved"
    data = OfflineDataset(tmp_path)
    assert data.field_order == "interleaved"
    assert dataset_info(tmp_path)["field_order"] == "interleaved"
    assert all(e.instance.field_order == "interleaved" for e in data.iter_episodes())


def test_blocked_collection_draws_the_old_fields(blocked_dataset):
    """``field_order="blocked"`` collects the fields the earlier code drew: every
    episode's means are the block draw of its instance seed (written out independently here)."""
    data = OfflineDataset(blocked_dataset)
    assert data.field_order == "blocked"
    for episode in data.iter_episodes():
        assert episode.seed == episode_seed(0, episode.index)
        np.testing.assert_array_equal(episode.instance.field_means, _blocked_means(_instance_seed(episode.seed)))


def _as_legacy(directory, drop_last_shard: bool) -> dict:
    """Turn a blocked dataset into what the earlier code wrote: no order anywhere in
    the manifest (and, for an interrupted one, the last shard not finished)."""
    manifest = read_manifest(directory)
    del manifest["field_order"]
    del manifest["config"]["env"]["field_order"]
    if drop_last_shard:
        last = max(manifest["shards"])
        (directory / manifest["shards"].pop(last)["file"]).unlink()
        manifest["complete"] = False
    write_manifest(directory, manifest)
    return manifest


def test_legacy_dataset_loads_replays_and_resumes_byte_identically(blocked_dataset, tmp_path):
    """A dataset whose manifest names no order (every dataset collected before the order was recorded) is
    read as blocked, replays, and resumes only in the blocked order, into exactly the shards
    an uninterrupted blocked collection writes; its manifest's config is left as it was."""
    legacy = tmp_path / "legacy"
    shutil.copytree(blocked_dataset, legacy)
    before = _as_legacy(legacy, drop_last_shard=True)
    data = OfflineDataset(legacy, allow_incomplete=True)
    assert data.field_order == "blocked"
    for episode in data.iter_episodes():
        assert len(episode.observations()) == len(episode) + 1  # replays (checks every step)
    with pytest.raises(DatasetError, match=r"'blocked' order \(written before offripp recorded the order\).*"
                                           r"--field-order blocked"):
        collect(_config("interleaved"), legacy, progress=False)
    collect(_config("blocked"), legacy, progress=False)
    after = read_manifest(legacy)
    assert after["complete"] and after["config"] == before["config"] and "field_order" not in after
    fresh = read_manifest(blocked_dataset)
    assert {k: e["sha256"] for k, e in after["shards"].items()} == {k: e["sha256"] for k, e in fresh["shards"].items()}
    for entry in after["shards"].values():
        assert (legacy / entry["file"]).read_bytes() == (blocked_dataset / entry["file"]).read_bytes()


def test_resuming_in_the_other_order_is_refused(tmp_path):
    """A folder of one order is never continued in the other: the error names both orders
    and the flag that resumes it."""
    collect(_config("interleaved", episodes=2), tmp_path, progress=False)
    with pytest.raises(DatasetError, match=r"drawn in the 'interleaved' order, this collection draws them in "
                                           r"the 'blocked' order.*--field-order interleaved"):
        collect(_config("blocked", episodes=2), tmp_path, progress=False)


def test_manifest_and_config_orders_must_agree(blocked_dataset, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(blocked_dataset, copy)
    manifest = read_manifest(copy)
    manifest["field_order"] = "interleaved"
    write_manifest(copy, manifest)
    with pytest.raises(DatasetError, match="field order 'interleaved', its config 'blocked'"):
        OfflineDataset(copy)


def test_the_orders_share_roadmaps_and_differ_in_fields(blocked_dataset, tmp_path):
    """Same seeds, same episodes' roadmaps (the field order only moves the mixture draws)."""
    collect(_config("interleaved"), tmp_path, progress=False)
    old_entries = read_manifest(blocked_dataset)["shards"]
    for key, entry in read_manifest(tmp_path)["shards"].items():
        new, old = load_shard(tmp_path, entry), load_shard(blocked_dataset, old_entries[key])
        np.testing.assert_array_equal(new["node_coords"], old["node_coords"])
        np.testing.assert_array_equal(new["episode_seed"], old["episode_seed"])
        np.testing.assert_array_equal(new["field_offsets"], old["field_offsets"])  # same counts
        assert not np.array_equal(new["field_means"], old["field_means"])


# ----------------------------------------------------------------------------- instances
def test_instance_from_explicit_arrays_keeps_its_field():
    """An instance's field is its arrays whatever order it names: both replay the same."""
    inst = Instance.sample(3, num_nodes=20, budget=3.0, start=(0, 0), destination=(1, 1))
    other = Instance(inst.node_coords, inst.field_means, inst.field_sigmas, inst.budget, "blocked")
    a = LightIntensityEnv.from_instance(inst, k=10)
    b = LightIntensityEnv.from_instance(other, k=10)
    a.reset()
    b.reset()
    np.testing.assert_array_equal(a.field.grid_values, b.field.grid_values)
