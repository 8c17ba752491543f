"""Fruit3d datasets: collection, verified replay, resume, tampering, offline training on them,
and the task checks. Fast: lattice 8-10, budgets 1-3, a handful of episodes."""

from __future__ import annotations

import json
import shutil
import weakref
from pathlib import Path

import numpy as np
import pytest

from offripp.algos import offline_config, train_offline
from offripp.bench.reference_fruit3d import ReferenceFruit3DEnv
from offripp.cli import main
from offripp.config import ConfigError, LightConfig, Fruit3DConfig
from offripp.config import CollectConfig, collect_preset
from offripp import collect as collect_module
from offripp.collect import collect
from offripp.data.format import DatasetError, load_shard, read_manifest, write_manifest, write_shard
from offripp.data.fruit3d import Fruit3DEpisodeData
from offripp.nets.batch import episode_batches
from offripp.data.reader import OfflineDataset, dataset_info, format_dataset_info, validate_dataset
from offripp.envs.fruit3d import Fruit3DEnv
from offripp.eval.runner import evaluation_fruit3d_env
from offripp.nets.checkpoint import CheckpointError, load_checkpoint
from offripp.planners import UnsupportedTaskError, make_planner

from _collect_child import kill_after_first_shard  # tests/ is on sys.path under pytest
from _helpers import assert_same_observations

F3D = Fruit3DConfig(lattice_size=8, budget_range=(1.0, 3.0))
TINY = CollectConfig(task="fruit3d", behaviour="greedy", episodes=6, episodes_per_shard=3, fruit3d=F3D, workers=1)
LIGHT = CollectConfig(behaviour="greedy", episodes=2, episodes_per_shard=2,
                      env=LightConfig(num_nodes=30, budget_range=(2.0, 3.0)), workers=1)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("fruit3d-tiny")
    collect(TINY, directory, progress=False)
    return directory


@pytest.fixture(scope="module")
def runs(tiny, tmp_path_factory) -> dict[str, Path]:
    """OffRIPP, BC and offline PPO trained a few steps on the tiny dataset (the dataset's task,
    from the defaults; offline PPO with its fruit3d default, the ``fruit3d`` PPO preset)."""
    root = tmp_path_factory.mktemp("fruit3d-runs")
    out = {}
    for algo, changes in (("offripp", {"epochs": 1.0, "batch_transitions": 16, "pretrain_steps": 1}),
                          ("bc", {"epochs": 1.0, "batch_transitions": 16})):
        config = offline_config(algo, "quick").replace(task="fruit3d", threads=1, **changes)
        train_offline(algo, tiny, root / algo, config, progress=False)
        out[algo] = root / algo
    train_offline("ppo-offline", tiny, root / "ppo-offline", progress=False)
    out["ppo-offline"] = root / "ppo-offline"
    return out


def _live_episode(config: Fruit3DConfig, episode: Fruit3DEpisodeData):
    """Play the stored actions from the stored seed in a fresh env, independently of the reader."""
    env = Fruit3DEnv(invalid_action="raise", **config.env_kwargs())
    obs, info = env.reset(seed=episode.seed)
    observations, rewards = [obs], []
    for action in episode.action:
        obs, reward, terminated, truncated, info = env.step(int(action))
        observations.append(obs)
        rewards.append(reward)
    return observations, np.array(rewards), (terminated, truncated), info




def _rewrite_shard(directory: Path, shard: int, change) -> None:
    """Apply ``change(arrays)`` to a shard and enter the new file in the manifest with a
    matching checksum: only the replay can tell."""
    manifest = read_manifest(directory)
    entry = manifest["shards"][f"{shard:05d}"]
    arrays = load_shard(directory, entry, task="fruit3d")
    change(arrays)
    entry["sha256"], entry["bytes"] = write_shard(directory / entry["file"], arrays, task="fruit3d")
    write_manifest(directory, manifest)


# ----------------------------------------------------------------------------- collect, validate, replay
def test_collect_validate_and_replay_equal_a_live_run(tiny):
    assert validate_dataset(tiny) == [] and validate_dataset(tiny, replay=True) == []
    manifest = read_manifest(tiny)
    assert manifest["task"] == "fruit3d" and manifest["config"]["fruit3d"]["lattice_size"] == 8
    assert "env" not in manifest["config"]  # the light section does not describe this data
    data = OfflineDataset(tiny)
    assert data.task == "fruit3d" and data.env_config == F3D and len(data) == 6
    episodes = list(data.iter_episodes())
    assert [e.index for e in episodes] == list(range(6))
    for episode in episodes:
        assert isinstance(episode, Fruit3DEpisodeData) and not episode.has_probs
        expected, rewards, ended, info = _live_episode(F3D, episode)
        assert_same_observations(expected, episode.observations())
        assert np.array_equal(rewards, episode.reward)
        assert ended == (episode.terminated, episode.truncated)
        assert info["detection_rate"] == episode.final_detection_rate and 1.0 <= episode.budget <= 3.0
    assert data.episode(4).seed == episodes[4].seed
    batches = list(episode_batches(data.iter_episode_sequences(shuffle=False), 16))
    assert sum(b.num_transitions for b in batches) == data.num_transitions
    assert batches[0].x.node_features.shape[1:] == (80, 6) and batches[0].x.pos_encoding is None
    with pytest.raises(DatasetError, match="light datasets only"):
        next(data.iter_transitions(8))


def test_the_first_implementation_of_the_env_writes_the_same_datasets(tiny):
    """Every stored episode, played in the env's first implementation (the reference of
    ``offripp bench fruit3d``), gives exactly the stored rewards, ending and final metrics:
    datasets collected before the faster env and after it are the same data."""
    for episode in OfflineDataset(tiny).iter_episodes():
        env = ReferenceFruit3DEnv(invalid_action="raise", **F3D.env_kwargs())
        _, info = env.reset(seed=episode.seed)
        assert info["budget"] == episode.budget
        rewards = [env.step(int(action)) for action in episode.action]
        assert np.array_equal([r[1] for r in rewards], episode.reward)
        assert (rewards[-1][2], rewards[-1][3]) == (episode.terminated, episode.truncated)
        final = rewards[-1][4]
        assert (final["detection_rate"], final["cov_trace"], final["remaining_budget"]) == (
            episode.final_detection_rate, episode.final_cov_trace, episode.remaining_budget)


def test_info_and_cli(tiny, capsys):
    info = dataset_info(tiny)
    json.dumps(info)
    assert info["task"] == "fruit3d" and info["lattice_size"] == 8 and info["episodes"] == 6
    assert 0 < info["final_detection_rate"]["mean"] <= 1
    assert "detection" in format_dataset_info(info) and "lattice 8" in format_dataset_info(info)
    assert main(["dataset", "validate", str(tiny), "--replay"]) == 0
    assert main(["dataset", "info", str(tiny)]) == 0
    assert "fruit3d" in capsys.readouterr().out


def _cli_error(capsys, args: list[str]) -> str:
    """The error line of a refused command (main reports errors and returns non-zero)."""
    capsys.readouterr()
    assert main(args) != 0
    return capsys.readouterr().err


def test_cli_collect_and_presets(tmp_path, capsys):
    quick, paper = collect_preset("quick", "fruit3d"), collect_preset("paper", "fruit3d")
    assert (quick.task, quick.episodes, quick.fruit3d.lattice_size) == ("fruit3d", 100, 15)
    assert (paper.episodes, paper.fruit3d.lattice_size, tuple(paper.fruit3d.budget_range)) == (18500, 50, (7.0, 9.0))
    out = tmp_path / "cli"
    assert main(["collect", "--task", "fruit3d", "--behaviour", "random", "--episodes", "2", "--lattice-size", "8",
                 "--budget-range", "1", "2", "--workers", "1", "--out", str(out), "--quiet"]) == 0
    assert OfflineDataset(out).config.fruit3d.lattice_size == 8 and validate_dataset(out, replay=True) == []
    assert "--nodes does not apply" in _cli_error(
        capsys, ["collect", "--task", "fruit3d", "--nodes", "30", "--out", str(tmp_path / "x"), "--quiet"])
    with pytest.raises((ConfigError, ValueError)):
        collect(TINY.replace(behaviour="raor"), tmp_path / "raor", progress=False)


@pytest.mark.parametrize("behaviour, weights_files", [
    ("medium", ("ppo-ep000288.pt", "ppo-ep000384.pt", "ppo-ep000480.pt")), ("expert", ("ppo-ep001440.pt",))])
def test_expert_and_medium_are_the_shipped_fruit3d_snapshots_sampling(behaviour, weights_files, tmp_path):
    import hashlib

    from offripp.collect import FRUIT3D_MODELS_DIR, resolve_behaviour

    out = tmp_path / behaviour
    collect(TINY.replace(behaviour=behaviour, episodes=2, episodes_per_shard=2), out, progress=False)
    digests = {name: hashlib.sha256((FRUIT3D_MODELS_DIR / name).read_bytes()).hexdigest() for name in weights_files}
    assert read_manifest(out)["behaviour_weights"] == digests
    # episode e plays checkpoint e mod (number of checkpoints), sampling
    for e in range(4):
        expected = FRUIT3D_MODELS_DIR / weights_files[e % len(weights_files)]
        assert resolve_behaviour(behaviour, e, "fruit3d") == f"catnipp:path={expected},mode=sample"
    episodes = list(OfflineDataset(out).iter_episodes())
    assert all(e.has_probs for e in episodes)
    # sampled: every action has positive probability, and not every one is the arg-max
    probs = np.concatenate([e.behaviour_probs[np.arange(len(e)), e.action] for e in episodes])
    argmax = np.concatenate([e.action == e.behaviour_probs.argmax(axis=1) for e in episodes])
    assert (probs > 0).all() and not argmax.all()
    assert validate_dataset(out, replay=True) == []


# ----------------------------------------------------------------------------- resume and refusals
def test_resume_after_kill_gives_the_uninterrupted_dataset(tmp_path):
    """A fruit3d collection killed mid-way and resumed equals an uninterrupted one, byte for
    byte.

    Guarantee checked: bit-identity across processes of this machine. Both sides run the same code
    with the same CPU kernels (the child inherits ATEN_CPU_CAPABILITY) and one thread each, so their
    float arithmetic is the same sequence of operations on any CPU; nothing recorded on another
    machine is compared.
    """
    config = TINY.replace(episodes=48, episodes_per_shard=4, fruit3d=Fruit3DConfig(lattice_size=10,
                                                                                   budget_range=(2.0, 3.0)))
    killed = tmp_path / "killed"
    kill_after_first_shard(killed, config)
    partial = read_manifest(killed)
    assert not partial["complete"] and 1 <= len(partial["shards"]) < config.num_shards
    resumed = collect(config, killed, progress=False)
    fresh = collect(config, tmp_path / "fresh", progress=False)
    assert resumed["complete"] and fresh["complete"]
    names = sorted(p.name for p in (tmp_path / "fresh").glob("shard-*"))
    assert len(names) == config.num_shards and sorted(p.name for p in killed.glob("shard-*")) == names
    for name in names:
        assert (killed / name).read_bytes() == (tmp_path / "fresh" / name).read_bytes(), name
    assert validate_dataset(killed) == []


def test_another_config_or_task_into_the_same_folder_is_refused(tiny, tmp_path):
    target = tmp_path / "copy"
    shutil.copytree(tiny, target)
    with pytest.raises(DatasetError, match="another configuration"):
        collect(TINY.replace(fruit3d=F3D.replace(lattice_size=9)), target, progress=False)
    with pytest.raises(DatasetError, match="another configuration"):
        collect(TINY.replace(seed=1), target, progress=False)
    with pytest.raises(DatasetError, match="holds a fruit3d dataset"):
        collect(LIGHT, target, progress=False)
    light = tmp_path / "light"
    collect(LIGHT, light, progress=False)
    with pytest.raises(DatasetError, match="holds a light dataset"):
        collect(TINY, light, progress=False)
    assert collect(TINY, target, progress=False)["complete"]  # the same config: nothing to do


# ----------------------------------------------------------------------------- tampering
def test_tampered_reward_or_action_is_detected_on_replay(tiny, tmp_path):
    episode = next(OfflineDataset(tiny).iter_episodes())
    with pytest.raises(DatasetError, match=r"episode 0, step 0: replayed reward"):
        Fruit3DEpisodeData(**{**vars(episode), "reward": episode.reward + 1e-3}).observations()

    for name, change, message in (
            ("reward", lambda a: a["reward"].__setitem__(-1, a["reward"][-1] + 1.0), "replayed reward"),
            # another allowed slot with the node it leads to: caught by the rewards that follow
            ("action", None, "replayed reward|leads to node|not allowed")):
        target = tmp_path / name
        shutil.copytree(tiny, target)
        if change is None:
            obs = episode.observations()[0]
            allowed = np.flatnonzero(obs["action_mask"])
            other = int(next(a for a in allowed if a != episode.action[0]))
            node = int(obs["neighbors"][obs["current_node"], other])

            def change(arrays, other=other, node=node):
                arrays["action"][0], arrays["node"][0] = other, node
        _rewrite_shard(target, 0, change)
        assert validate_dataset(target) == []  # checksums and structure are fine ...
        problems = validate_dataset(target, replay=True)  # ... the replay is not
        assert len(problems) == 1 and "shard-00000.npz: episode" in problems[0], problems
        assert any(part in problems[0] for part in message.split("|")), problems
        with pytest.raises(DatasetError, match="shard-00000.npz: episode"):
            for sequence in episode_batches(OfflineDataset(target).iter_episode_sequences(shuffle=False), 1000):
                pass


def test_a_changed_env_configuration_is_detected(tiny, tmp_path):
    episode = next(OfflineDataset(tiny).iter_episodes())
    changed = Fruit3DEpisodeData(**{**vars(episode), "config": F3D.replace(exploitation_weight=0.02)})
    with pytest.raises(DatasetError, match="episode 0"):
        changed.observations()


# ----------------------------------------------------------------------------- light unchanged
def test_light_datasets_and_old_manifests_load_as_before(tmp_path):
    light = tmp_path / "light"
    collect(LIGHT, light, progress=False)
    manifest = read_manifest(light)
    assert set(manifest["config"]) == {"behaviour", "episodes", "seed", "env", "episodes_per_shard"}
    del manifest["task"]  # written before fruit3d existed
    write_manifest(light, manifest)
    data = OfflineDataset(light)
    assert data.task == "light" and data.env_config == LIGHT.env and validate_dataset(light, replay=True) == []
    assert collect(LIGHT, light, progress=False)["complete"]  # resumes (nothing to do)
    assert CollectConfig.from_dict(manifest["config"]).task == "light"


# ----------------------------------------------------------------------------- offline training
def _play(planner, lattice: int = 8, budget: float = 2.0) -> dict:
    env, obs, info = evaluation_fruit3d_env(Fruit3DConfig(lattice_size=lattice), budget, 0, 0)
    planner.reset(obs, env)
    while True:
        obs, _, terminated, truncated, info = env.step(planner.act(obs))
        if terminated or truncated:
            return info


def test_offline_algorithms_train_on_fruit3d_and_their_planners_play_it(tiny, runs, tmp_path):
    assert load_checkpoint(runs["offripp"] / "model.pt")["architecture"] == "offripp3d-v1"
    assert load_checkpoint(runs["bc"] / "model.pt")["architecture"] == "catnipp3d-v1"
    assert load_checkpoint(runs["bc"] / "model.pt")["dataset"]["task"] == "fruit3d"
    ppo = load_checkpoint(runs["ppo-offline"] / "model.pt")
    assert ppo["architecture"] == "catnipp3d-v1" and ppo["algo"] == "ppo-offline"
    assert ppo["config"]["reward_scale"] == 0.01 and ppo["transitions"] >= OfflineDataset(tiny).num_transitions
    for spec in (f"offripp:{runs['offripp']}", f"bc:{runs['bc']}", f"catnipp:{runs['bc'] / 'model.pt'}",
                 f"catnipp:{runs['ppo-offline'] / 'model.pt'}"):
        info = _play(make_planner(spec, seed=0, task="fruit3d"))
        assert info["success"] and 0 <= info["detection_rate"] <= 1
    out = tmp_path / "eval"
    assert main(["evaluate", "--task", "fruit3d", "--methods", f"offripp:{runs['offripp']}", f"bc:{runs['bc']}",
                 "--budgets", "1", "--episodes", "1", "--lattice-size", "8", "--workers", "1", "--no-pictures",
                 "--out", str(out)]) == 0
    assert (out / "results.csv").read_text().count("\n") == 3


def test_a_fruit3d_network_behaviour_records_its_probabilities(runs, tmp_path):
    spec = f"catnipp:{runs['bc'] / 'model.pt'}"
    out = tmp_path / "net"
    collect(TINY.replace(behaviour=spec, episodes=2, episodes_per_shard=2), out, progress=False)
    episode = next(OfflineDataset(out).iter_episodes())
    assert episode.has_probs and episode.behaviour_probs.shape == (len(episode), 80)
    assert np.allclose(episode.behaviour_probs.astype(np.float64).sum(axis=1), 1.0, atol=1e-2)
    assert np.array_equal(episode.action, episode.behaviour_probs.argmax(axis=1))  # the greedy variant
    assert validate_dataset(out, replay=True) == []


def test_task_mismatches_are_refused(tiny, runs, tmp_path, capsys):
    light_config = offline_config("offripp", "quick")  # task light (also what an old config file loads as)
    with pytest.raises(ConfigError, match="is a fruit3d dataset"):
        train_offline("offripp", tiny, tmp_path / "x", light_config, progress=False)
    with pytest.raises(ConfigError, match="is a fruit3d dataset"):
        train_offline("ppo-offline", tiny, tmp_path / "ppo", offline_config("ppo-offline"), progress=False)
    assert "is a fruit3d dataset" in _cli_error(
        capsys, ["train", "--algo", "bc", "--task", "light", "--dataset", str(tiny), "--out", str(tmp_path / "y")])
    saved = light_config.save(tmp_path / "light.json")
    assert "is a fruit3d dataset" in _cli_error(
        capsys, ["train", "--algo", "offripp", "--config", str(saved), "--dataset", str(tiny), "--out", str(tmp_path / "z")])
    assert "is a fruit3d dataset" in _cli_error(
        capsys, ["train", "--algo", "ppo-offline", "--task", "light", "--dataset", str(tiny), "--out", str(tmp_path / "p")])
    for spec in (f"offripp:{runs['offripp']}", f"bc:{runs['bc']}"):
        with pytest.raises(CheckpointError, match="cannot play the light task"):
            make_planner(spec, task="light")
    with pytest.raises(UnsupportedTaskError):
        make_planner("raor", task="fruit3d")
    from offripp.eval.reproduce import reproduce_datasize, sweep_tau

    with pytest.raises(ConfigError, match="tau sweep is implemented for light"):
        sweep_tau(tiny, [0.3], ["absolute"], tmp_path / "sweep", progress=False)
    with pytest.raises(ConfigError, match="dataset-size study is implemented for light"):
        reproduce_datasize(tiny, [2], tmp_path / "size", progress=False)


# ----------------------------------------------------------------------------- state cache
def test_state_cache_rebuilds_the_replayed_observations_exactly(tiny, tmp_path):
    from offripp.data.cache import cache_path, fruit3d_cached_observations, load_fruit3d_cache
    from offripp.data.sequences import dataset_sequences

    data_dir = tmp_path / "data"
    shutil.copytree(tiny, data_dir)
    assert main(["dataset", "cache", str(data_dir), "--quiet"]) == 0
    data = OfflineDataset(data_dir)
    assert dataset_info(data_dir)["cached_shards"] == 2 and validate_dataset(data_dir) == []
    assert "state cache   2 of 2 shards" in format_dataset_info(dataset_info(data_dir))
    for entry in data.shards:
        assert cache_path(data_dir, entry).is_file()
        cache = load_fruit3d_cache(data_dir, entry, data.load_shard(entry))
        for j, episode in enumerate(data.iter_episodes(shards=[entry["shard"]])):
            assert_same_observations(episode.observations(), fruit3d_cached_observations(cache, j))
    cached = list(dataset_sequences(data, 1, seed=3))
    replayed = list(dataset_sequences(data, 1, seed=3, use_cache=False))
    assert len(cached) == len(replayed) == 6
    for a, b in zip(cached, replayed):
        assert np.array_equal(a.actions, b.actions) and np.array_equal(a.rewards, b.rewards)
        assert a.terminated == b.terminated
        assert_same_observations(b.observations, a.observations)


def test_a_state_cache_written_while_collecting_equals_the_replays(tiny, tmp_path):
    # the same collection with --state-cache: the same shards, and the cache the replay of
    # `offripp dataset cache` builds from them, array for array
    from offripp.data.cache import cache_path

    collected = tmp_path / "collected"
    assert main(["collect", "--config", str(tiny / "collect_config.json"), "--out", str(collected),
                 "--state-cache", "--quiet"]) == 0
    replayed = tmp_path / "replayed"
    shutil.copytree(tiny, replayed)
    assert main(["dataset", "cache", str(replayed), "--quiet"]) == 0
    shards = read_manifest(collected)["shards"]
    assert {k: e["sha256"] for k, e in shards.items()} == {k: e["sha256"] for k, e in read_manifest(tiny)["shards"].items()}
    for entry in shards.values():
        with np.load(cache_path(collected, entry)) as a, np.load(cache_path(replayed, entry)) as b:
            assert sorted(a.files) == sorted(b.files)
            for key in a.files:
                assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key]), key
    assert dataset_info(collected)["cached_shards"] == len(shards)
    with pytest.raises(ConfigError, match="for fruit3d datasets"):
        collect(collect_preset("quick", "light").replace(episodes=2), tmp_path / "light", progress=False,
                state_cache=True)


def test_a_damaged_or_foreign_state_cache_is_refused_naming_the_file(tiny, tmp_path):
    from offripp.data.cache import cache_path, load_fruit3d_cache
    from offripp.data.codecs import build_cache

    data_dir = tmp_path / "data"
    shutil.copytree(tiny, data_dir)
    data = OfflineDataset(data_dir)
    build_cache(data, progress=False)
    entry = data.shards[0]
    path = cache_path(data_dir, entry)
    arrays = data.load_shard(entry)
    good = dict(np.load(path))
    for change, message in ((lambda c: c.update(source_sha256=np.array("0" * 64)), "other data"),
                            (lambda c: c.update(position_order=c["position_order"] + 20), "out of range"),
                            (lambda c: c.update(gp_features=c["gp_features"][:-1]), "inconsistent")):
        damaged = dict(good)
        change(damaged)
        np.savez(path, **damaged)
        with pytest.raises(DatasetError, match=f"{path.name}.*{message}"):
            load_fruit3d_cache(data_dir, entry, arrays)
    path.write_bytes(path.read_bytes()[:100])  # truncated
    with pytest.raises(DatasetError, match=f"{path.name}.*unreadable"):
        next(episode_batches(OfflineDataset(data_dir).iter_episode_sequences(), 16))
    assert any(path.name in problem for problem in validate_dataset(data_dir))


def test_replay_tolerance_admits_rounding_not_changes():
    """Another machine's BLAS may round differently: a few ulps pass, a real change does not."""
    from offripp.data.format import replay_matches

    value = -0.123456789
    assert replay_matches(np.nextafter(value, 0.0), value, "light")
    assert replay_matches(value + 1e-7, value, "fruit3d")
    assert not replay_matches(value + 1e-5, value, "fruit3d")
    assert not replay_matches(value + 1e-6, value, "light")
    assert not replay_matches(value + 1e-3, value, "fruit3d")
    assert not replay_matches(250_000.0 * (1 + 1e-4), 250_000.0, "fruit3d")  # relative to the value


def test_data_bench_times_replay_and_cache_over_the_same_transitions(capsys):
    from offripp.bench.fruit3d_bench import run_fruit3d_data_bench

    result = run_fruit3d_data_bench(episodes=2, lattice_size=8)
    assert result["transitions"] >= 2 and result["episodes"] == 2
    assert result["speedup"] == pytest.approx(result["cached_transitions_per_s"] / result["replay_transitions_per_s"])
    assert 1000 < result["cache_bytes_per_state"] < 3000  # ~1.7 kB: the keys documented in offripp.data.cache
    assert main(["bench", "fruit3d-data", "--episodes", "1", "--lattice-size", "6", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 1


@pytest.mark.parametrize("config", [TINY, LIGHT, LIGHT.replace(behaviour="expert")],
                         ids=["fruit3d", "light", "light-lockstep"])
def test_a_shard_keeps_no_env_of_a_finished_episode(config, tmp_path, monkeypatch):
    """By the time a shard is written, no env of its episodes is alive: each recorder keeps
    copies of what the shard reads and lets its env go (a fruit3d env at lattice 50 holds ~100
    MB of GP buffers, and a paper shard of 100 envs held ~10 GB per worker)."""
    made: list[weakref.ref] = []
    alive_at_write: list[int] = []
    make_env, write = collect_module.make_collect_env, collect_module.write_shard

    def tracked_env(collect_config):
        env = make_env(collect_config)
        made.append(weakref.ref(env))
        return env

    def checked_write(*args, **kwargs):
        # no gc.collect(): the envs must go by reference counting, not wait for a cycle collection
        alive_at_write.append(sum(ref() is not None for ref in made))
        return write(*args, **kwargs)

    monkeypatch.setattr(collect_module, "make_collect_env", tracked_env)
    monkeypatch.setattr(collect_module, "write_shard", checked_write)
    collect(config.replace(episodes=4, episodes_per_shard=4), tmp_path / "data", progress=False)
    assert len(made) == 4 and alive_at_write == [0]


def test_fruit3d_rounds_at_other_budgets_train_together(tiny, tmp_path):
    """A fruit3d episode's budget comes from its seed and its dataset's budget range: each
    dataset replays with its own range, so datasets that differ only there train together."""
    wider = TINY.replace(episodes=3, fruit3d=F3D.replace(budget_range=(3.0, 4.0)))
    collect(wider, tmp_path / "wider", progress=False)
    budgets = [e.budget for e in OfflineDataset(tmp_path / "wider").iter_episodes()]
    assert all(3.0 <= b <= 4.0 for b in budgets)
    assert validate_dataset(tmp_path / "wider", replay=True) == []
    config = offline_config("bc", "quick").replace(task="fruit3d", threads=1, epochs=1.0, batch_transitions=16)
    model = train_offline("bc", [tiny, tmp_path / "wider"], tmp_path / "run", config, progress=False)
    assert load_checkpoint(model)["dataset"]["episodes"] == 9
