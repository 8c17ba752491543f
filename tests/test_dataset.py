"""Offline datasets: exact observation rebuild, training batches, corruption detection,
resume after kill -9, user planners as behaviours (offripp.data.reader / collect / format)."""

from __future__ import annotations

import json
import shutil
import textwrap
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from offripp.cli import main
from offripp.config import CollectConfig, LightConfig
from offripp.collect import collect
from offripp.data.format import DatasetError, load_shard, read_manifest, write_manifest, write_shard
from offripp.nets.batch import episode_batches, transition_input
from offripp.data.reader import (EpisodeData, OfflineDataset, dataset_info, episode_columns, format_dataset_info,
                                 validate_dataset)
from offripp.envs.light import LightIntensityEnv

from _collect_child import kill_after_first_shard  # tests/ is on sys.path under pytest
from _helpers import assert_same_observations

TINY = CollectConfig(behaviour="greedy", episodes=12, episodes_per_shard=4,
                     env=LightConfig(num_nodes=40, budget_range=(2.0, 3.0)), workers=1)
NOISY = CollectConfig(behaviour="greedy", episodes=4, episodes_per_shard=2,
                      env=LightConfig(num_nodes=40, budget_range=(2.0, 3.0), measurement_noise_std=0.05), workers=1)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    directory = tmp_path_factory.mktemp("tiny")
    collect(TINY, directory, progress=False)
    return directory


@pytest.fixture
def tiny_copy(tiny, tmp_path):
    target = tmp_path / "copy"
    shutil.copytree(tiny, target)
    return target


# ----------------------------------------------------------------------------- exact rebuild
def _env_episode(config: CollectConfig, episode: EpisodeData):
    """Replay the episode's actions in a fresh env of the collection, independently of the reader."""
    env = LightIntensityEnv(invalid_action="raise", **config.env.env_kwargs())
    obs, _ = env.reset(seed=episode.seed)
    observations, rewards = [obs], []
    for action in episode.action:
        obs, reward, terminated, truncated, _ = env.step(int(action))
        observations.append(obs)
        rewards.append(reward)
    assert (terminated, truncated) == (episode.terminated, episode.truncated)
    return observations, rewards




@pytest.mark.parametrize("config", [TINY, NOISY], ids=["noiseless", "noisy"])
def test_rebuild_is_bit_identical_to_the_env(config, tiny, tmp_path):
    directory = tiny if config is TINY else tmp_path / "noisy"
    if config is NOISY:
        collect(config, directory, progress=False)
    data = OfflineDataset(directory)
    episodes = list(data.iter_episodes())
    assert [e.index for e in episodes] == list(range(config.episodes))
    for episode in episodes:
        expected, rewards = _env_episode(config, episode)
        rebuilt = episode.observations()
        assert_same_observations(expected, rebuilt)
        assert np.array_equal(np.array(rewards), episode.reward)
        # Stored float16 encoding = the env's; skipping the env's recomputation changes nothing.
        assert np.array_equal(episode.pos_encoding.astype(np.float32), expected[0]["pos_encoding"])
        assert_same_observations(expected, episode.observations(verify_encoding=False))
        assert episode.instance.num_nodes == config.env.num_nodes + 2
        assert len(episode.measurement_offsets) == len(episode) + 1
        assert episode.final_cov_trace > 0 and episode.remaining_budget >= 0
    if config is NOISY:  # the stored (noisy) values were applied, not the noiseless field
        episode = episodes[0]
        points, values = episode.measurement_points, episode.measurement_values
        env = episode.make_env()
        env.reset()
        assert not np.allclose(env.field(points), values)


def test_rebuild_detects_a_dataset_that_does_not_match_its_instance(tiny):
    episode = next(OfflineDataset(tiny).iter_episodes())
    assert len(episode.measurement_points) > 0
    moved = EpisodeData(**{**vars(episode), "measurement_points": episode.measurement_points + 1e-9})
    with pytest.raises(DatasetError, match="measurement points"):
        moved.observations()
    fewer = episode.measurement_offsets.copy()
    fewer[1:] -= 1  # a measurement missing from the first step that has one
    first = int(np.flatnonzero(np.diff(episode.measurement_offsets))[0])
    fewer[: first + 1] = episode.measurement_offsets[: first + 1]
    with pytest.raises(DatasetError, match="does not match its instance"):
        EpisodeData(**{**vars(episode), "measurement_offsets": fewer}).observations()
    wrong_node = episode.node.copy()
    wrong_node[0] = (wrong_node[0] + 1) % episode.num_nodes
    with pytest.raises(DatasetError, match="leads to node"):
        EpisodeData(**{**vars(episode), "node": wrong_node}).observations()
    with pytest.raises(DatasetError, match="reward"):
        EpisodeData(**{**vars(episode), "reward": episode.reward + 1e-6}).observations()


# ----------------------------------------------------------------------------- batches
def _pairs(batches):
    return [(int(e), int(t)) for b in batches for e, t in zip(b["episode_index"], b["step"])]


def test_iter_transitions_covers_every_transition_once_with_the_right_states(tiny):
    import torch

    data = OfflineDataset(tiny)
    assert (data.num_episodes, len(data.shards)) == (12, 3)
    episodes = {e.index: e for e in data.iter_episodes()}
    observations = {i: e.observations() for i, e in episodes.items()}
    assert data.num_transitions == sum(len(e) for e in episodes.values())

    batches = list(data.iter_transitions(16, seed=3, buffer_episodes=3))
    pairs = _pairs(batches)
    assert len(pairs) == data.num_transitions and len(set(pairs)) == len(pairs)
    assert [len(b["action"]) for b in batches[:-1]] == [16] * (len(batches) - 1)
    assert pairs != sorted(pairs)  # shuffled
    n, k = TINY.env.num_nodes + 2, TINY.env.k
    for batch in batches:
        B = len(batch["action"])
        for prefix in ("", "next_"):
            assert batch[prefix + "node_features"].shape == (B, n, 4)
            assert batch[prefix + "node_features"].dtype == np.float32
            assert batch[prefix + "pos_encoding"].shape == (B, n, 32)
            assert batch[prefix + "budget_feature"].shape == (B, n, 1)
            assert batch[prefix + "current"].shape == (B,) and batch[prefix + "current"].dtype == np.int64
            assert batch[prefix + "neighbor_slots"].shape == (B, k)
            assert batch[prefix + "action_mask"].shape == (B, k) and batch[prefix + "action_mask"].dtype == np.bool_
            assert batch[prefix + "node_valid"] is None
        assert batch["behaviour_probs"].shape == (B, k) and batch["action"].dtype == np.int64
        for j in range(B):
            e, t = int(batch["episode_index"][j]), int(batch["step"][j])
            episode, obs = episodes[e], observations[e]
            last = t == len(episode) - 1
            assert bool(batch["done"][j]) == last and bool(batch["terminal"][j]) == (last and episode.terminated)
            assert int(batch["action"][j]) == episode.action[t]
            assert float(batch["reward"][j]) == np.float32(episode.reward[t])
            for prefix, o in (("", obs[t]), ("next_", obs[t + 1])):
                assert np.array_equal(batch[prefix + "node_features"][j], o["node_features"])
                assert np.array_equal(batch[prefix + "budget_feature"][j], o["budget_feature"])
                assert np.array_equal(batch[prefix + "pos_encoding"][j], o["pos_encoding"])
                assert int(batch[prefix + "current"][j]) == o["current_node"]
                assert np.array_equal(batch[prefix + "neighbor_slots"][j], o["neighbors"][o["current_node"]])
                assert np.array_equal(batch[prefix + "action_mask"][j], o["action_mask"] > 0)
            if last and episode.terminated:
                assert int(batch["next_current"][j]) == 0 and not batch["next_action_mask"][j].any()
    # deterministic for a seed, different for another; unshuffled = episode order
    again = list(data.iter_transitions(16, seed=3, buffer_episodes=3))
    assert _pairs(again) == pairs
    assert all(np.array_equal(a["next_node_features"], b["next_node_features"]) for a, b in zip(batches, again))
    assert _pairs(data.iter_transitions(16, seed=4, buffer_episodes=3)) != pairs
    ordered = _pairs(data.iter_transitions(7, shuffle=False, buffer_episodes=5))
    assert ordered == sorted(pairs)
    dropped = list(data.iter_transitions(16, seed=3, drop_last=True))
    assert sum(len(b["action"]) for b in dropped) == data.num_transitions // 16 * 16

    # rebuilding in worker processes gives the same batches
    parallel = list(data.iter_transitions(16, seed=3, buffer_episodes=3, workers=2))
    assert _pairs(parallel) == pairs
    assert all(np.array_equal(a["node_features"], b["node_features"]) for a, b in zip(batches, parallel))

    # the batch feeds the network as is
    from offripp.nets import CatnippNet

    torch.manual_seed(0)
    with torch.no_grad():
        log_probs, value, _ = CatnippNet()(transition_input(batches[0]))
        assert log_probs.shape == (16, k) and torch.isfinite(value).all()
        assert torch.isfinite(CatnippNet()(transition_input(batches[0], next_state=True))[1]).all()


def test_iter_episode_batches_hold_whole_rebuilt_episodes(tiny):
    import torch

    from offripp.nets import observations_to_input

    data = OfflineDataset(tiny)
    episodes = {e.index: e for e in data.iter_episodes()}
    by_actions = {tuple(e.action.tolist()): e for e in episodes.values()}
    assert len(by_actions) == len(episodes)  # the test identifies episodes by their actions
    seen = []
    batches = list(episode_batches(data.iter_episode_sequences(epoch=1, seed=1), 10))
    # Episodes are added until a batch holds 10 decisions; only the last may hold fewer.
    assert all(batch.num_transitions >= 10 for batch in batches[:-1])
    for batch in batches:
        L = batch.steps
        assert batch.actions.shape == (len(batch.lengths), L) and L == int(batch.lengths.max()) + 1
        assert torch.equal(batch.step_valid.sum(dim=1), batch.lengths)
        for b in range(len(batch.lengths)):
            T = int(batch.lengths[b])
            episode = by_actions[tuple(batch.actions[b, :T].tolist())]
            seen.append(episode.index)
            assert bool(batch.terminated[b]) == episode.terminated
            assert np.array_equal(batch.rewards[b, :T].numpy(), episode.reward.astype(np.float32))
            obs = episode.observations(verify_encoding=False)
            rows = slice(b * L, b * L + T + 1)
            expected = observations_to_input(obs, torch.zeros(T + 1, 128), torch.zeros(T + 1, 128))
            assert torch.equal(batch.x.node_features[rows], expected.node_features)
            assert torch.equal(batch.x.action_mask[rows], expected.action_mask)
            assert torch.equal(batch.x.current[rows], expected.current)
    assert sorted(seen) == list(range(12)) and seen != sorted(seen)
    # One pass per (seed, epoch), reproducible.
    again = list(episode_batches(data.iter_episode_sequences(epoch=1, seed=1), 10))
    assert len(again) == len(batches) and all(torch.equal(x.actions, y.actions) for x, y in zip(again, batches))


def test_dataset_info(tiny):
    data = OfflineDataset(tiny)
    episodes = list(data.iter_episodes())
    info = dataset_info(tiny)
    json.dumps(info)
    returns = [e.episode_return for e in episodes]
    assert (info["episodes"], info["transitions"], info["shards"], info["complete"]) == (12, data.num_transitions, 3, True)
    assert info["shard_bytes"] == sum(e["bytes"] for e in data.shards) and info["bytes_on_disk"] > info["shard_bytes"]
    assert info["return"]["mean"] == pytest.approx(np.mean(returns))
    assert info["return"]["max"] == pytest.approx(max(returns))
    assert info["length"]["mean"] == pytest.approx(data.num_transitions / 12)
    assert info["success_rate"] == pytest.approx(np.mean([e.terminated for e in episodes]))
    assert info["final_cov_trace"]["std"] == pytest.approx(np.std([e.final_cov_trace for e in episodes]))
    assert info["final_rmse"]["mean"] == pytest.approx(np.mean([e.final_rmse for e in episodes]))
    assert 2.0 <= info["budget"]["min"] <= info["budget"]["max"] <= 3.0
    text = format_dataset_info(info)
    assert "greedy" in text and "12 in 3 shards" in text and "Tr(P)" in text and "RMSE" in text


def test_episode_columns_hold_each_episode_in_order_and_plot(tiny, tmp_path):
    episodes = list(OfflineDataset(tiny).iter_episodes())
    data, columns = episode_columns(tiny)
    assert data.behaviour == "greedy" and data.task == "light"
    assert [len(columns[key]) for key in ("budget", "return", "length", "final_rmse")] == [12] * 4
    # each column is the episodes' own value, in episode order (read here through the episode API)
    assert columns["length"].tolist() == [len(e.action) for e in episodes]
    assert columns["return"] == pytest.approx([e.episode_return for e in episodes])
    assert columns["terminated"].tolist() == [e.terminated for e in episodes]
    assert columns["final_cov_trace"] == pytest.approx([e.final_cov_trace for e in episodes])
    assert columns["budget"] == pytest.approx([e.budget for e in episodes])
    assert columns["final_rmse"] == pytest.approx([e.final_rmse for e in episodes])

    out = tmp_path / "episodes.png"
    assert main(["dataset", "plot", str(tiny), "--out", str(out)]) == 0
    with Image.open(out) as image:
        assert image.format == "PNG" and image.size == (1100, 825)  # 10 x 7.5 in at 110 dpi
    assert validate_dataset(tiny) == []  # the dataset is untouched
    assert main(["dataset", "plot", str(tiny), "--out", str(out), "--bins", "0"]) == 2


# ----------------------------------------------------------------------------- corruption
def _raises_naming(directory: Path, name: str):
    with pytest.raises(DatasetError, match=name.replace(".", r"\.")):
        list(OfflineDataset(directory).iter_episodes())


def test_valid_dataset_has_no_problems(tiny):
    assert validate_dataset(tiny) == []
    assert validate_dataset(tiny, replay=True) == []


def test_flipped_byte(tiny_copy):
    path = tiny_copy / "shard-00001.npz"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    problems = validate_dataset(tiny_copy)
    assert len(problems) == 1 and "shard-00001.npz" in problems[0] and "checksum" in problems[0]
    _raises_naming(tiny_copy, "shard-00001.npz")
    # the shards before it are read fine
    assert [e.index for e in OfflineDataset(tiny_copy).iter_episodes(shards=[0])] == [0, 1, 2, 3]


def test_truncated_shard(tiny_copy):
    path = tiny_copy / "shard-00002.npz"
    path.write_bytes(path.read_bytes()[:-100])
    problems = validate_dataset(tiny_copy)
    assert len(problems) == 1 and "shard-00002.npz" in problems[0] and "truncated" in problems[0]
    _raises_naming(tiny_copy, "shard-00002.npz")
    with pytest.raises(DatasetError, match="shard-00002"):  # also unverified: an unreadable archive
        list(OfflineDataset(tiny_copy, verify=False).iter_episodes())


def test_deleted_and_extra_shards(tiny_copy):
    (tiny_copy / "shard-00000.npz").unlink()
    shutil.copy(tiny_copy / "shard-00001.npz", tiny_copy / "shard-00007.npz")
    problems = validate_dataset(tiny_copy)
    assert len(problems) == 2
    assert "shard-00000.npz" in problems[0] and "missing" in problems[0]
    assert "shard-00007.npz" in problems[1] and "extra" in problems[1]
    _raises_naming(tiny_copy, "shard-00000.npz")


def test_structure_error_with_a_matching_checksum(tiny_copy):
    manifest = read_manifest(tiny_copy)
    entry = manifest["shards"]["00001"]
    arrays = load_shard(tiny_copy, entry)
    arrays["step_offsets"] = arrays["step_offsets"].copy()
    arrays["step_offsets"][2] = arrays["step_offsets"][3] + 1  # not monotone
    entry["sha256"], entry["bytes"] = write_shard(tiny_copy / entry["file"], arrays)
    write_manifest(tiny_copy, manifest)
    problems = validate_dataset(tiny_copy)
    assert len(problems) == 1 and "shard-00001.npz" in problems[0] and "offset" in problems[0]
    _raises_naming(tiny_copy, "shard-00001.npz")


def test_bad_and_incomplete_manifest(tiny_copy):
    manifest_path = tiny_copy / "manifest.json"
    original = manifest_path.read_text()
    manifest = json.loads(original)
    manifest["complete"] = False
    del manifest["shards"]["00002"]
    write_manifest(tiny_copy, manifest)
    with pytest.raises(DatasetError, match="incomplete"):
        OfflineDataset(tiny_copy)
    partial = OfflineDataset(tiny_copy, allow_incomplete=True)
    assert (partial.num_episodes, len(list(partial.iter_episodes()))) == (8, 8)
    problems = validate_dataset(tiny_copy)
    assert any("incomplete" in p for p in problems)
    assert any("shard-00002.npz" in p and "extra" in p for p in problems)  # written but not entered
    assert dataset_info(tiny_copy)["complete"] is False

    manifest_path.write_text(original[: len(original) // 2])
    problems = validate_dataset(tiny_copy)
    assert len(problems) == 1 and "manifest.json" in problems[0] and "corrupt" in problems[0]
    with pytest.raises(DatasetError, match="manifest"):
        OfflineDataset(tiny_copy)


# ----------------------------------------------------------------------------- resume after kill
def test_resume_refuses_a_behaviour_whose_weights_changed(tmp_path):
    """A dataset names its behaviour by path; if the file behind the path changes (a new
    shipped expert), resuming must not mix the two policies' episodes."""
    from offripp.collect import MODELS_DIR, behaviour_weights

    first, second = sorted((MODELS_DIR / "medium").glob("*.pt"))[:2]
    weights = tmp_path / "policy.pt"
    shutil.copyfile(first, weights)
    config = CollectConfig(behaviour=f"catnipp:{weights}", episodes=2, episodes_per_shard=1,
                           env=LightConfig(num_nodes=30, budget_range=(2.0, 2.5)), workers=1)
    out = tmp_path / "data"
    manifest = collect(config, out, progress=False)
    import hashlib

    assert manifest["behaviour_weights"] == {"policy.pt": hashlib.sha256(first.read_bytes()).hexdigest()}
    assert behaviour_weights("greedy") == {}
    shutil.copyfile(second, weights)
    with pytest.raises(DatasetError, match=r"other weights .*policy\.pt"):
        collect(config, out, progress=False)
    shutil.copyfile(first, weights)  # the original weights: reuse is fine again
    assert collect(config, out, progress=False)["complete"]

    legacy = read_manifest(out)
    del legacy["behaviour_weights"]
    write_manifest(out, legacy)
    with pytest.warns(UserWarning, match="does not record the behaviour's weights"):
        collect(config, out, progress=False)


KILL = CollectConfig(behaviour="greedy", episodes=200, episodes_per_shard=20, seed=7,
                     env=LightConfig(num_nodes=100, budget_range=(4.0, 6.0)), workers=1)


def test_resume_after_kill_gives_the_uninterrupted_dataset(tmp_path):
    """A collection killed after its first shard and resumed writes byte-identical shards to
    an uninterrupted one.

    Guarantee checked: bit-identity across processes of this machine. Both sides run the same code
    with the same CPU kernels (the child inherits ATEN_CPU_CAPABILITY) and one thread each, so their
    float arithmetic is the same sequence of operations on any CPU; nothing recorded on another
    machine is compared.
    """
    killed = tmp_path / "killed"
    kill_after_first_shard(killed, KILL)
    partial = read_manifest(killed)
    assert not partial["complete"] and 1 <= len(partial["shards"]) < KILL.num_shards
    assert OfflineDataset(killed, allow_incomplete=True).num_episodes == 20 * len(partial["shards"])

    with pytest.raises(DatasetError, match="another configuration"):
        collect(KILL.replace(seed=8), killed, progress=False)
    resumed = collect(KILL, killed, progress=False)
    fresh = collect(KILL, tmp_path / "fresh", progress=False)
    assert resumed["complete"] and fresh["complete"]

    shard_files = sorted(p.name for p in (tmp_path / "fresh").glob("shard-*"))
    assert len(shard_files) == KILL.num_shards
    assert sorted(p.name for p in killed.glob("shard-*")) == shard_files  # no leftovers
    for name in shard_files:
        assert (killed / name).read_bytes() == (tmp_path / "fresh" / name).read_bytes(), name
    episodes = [e for entry in sorted(resumed["shards"].values(), key=lambda e: e["shard"])
                for e in range(*entry["episodes"])]
    assert episodes == list(range(KILL.episodes))
    assert {k: v["sha256"] for k, v in resumed["shards"].items()} == {k: v["sha256"] for k, v in fresh["shards"].items()}
    assert validate_dataset(killed) == []
    assert collect(KILL, killed, progress=False)["shards"].keys() == resumed["shards"].keys()  # nothing to do


# ----------------------------------------------------------------------------- user planners
PLANNERS = """
import numpy as np

LOG = []


class FirstAllowed:
    def reset(self, obs, env=None):
        pass

    def act(self, obs):
        return int(np.flatnonzero(obs["action_mask"])[0])


class Uniform:
    def __init__(self, seed=0):
        self.rng = np.random.default_rng(seed)
        self.last_action_probs = None

    def reset(self, obs, env=None):
        self.last_action_probs = None

    def act(self, obs):
        mask = obs["action_mask"].astype(np.float64)
        self.last_action_probs = mask / mask.sum()
        LOG.append(self.last_action_probs.copy())
        return int(self.rng.choice(len(mask), p=self.last_action_probs))
"""


def test_user_planner_behaviour(tmp_path, monkeypatch):
    import importlib

    module_dir = tmp_path / "planners"
    module_dir.mkdir()
    (module_dir / "offripp_test_user_planners.py").write_text(textwrap.dedent(PLANNERS))
    monkeypatch.syspath_prepend(str(module_dir))
    module = importlib.import_module("offripp_test_user_planners")
    env = LightConfig(num_nodes=40, budget_range=(2.0, 3.0))

    first = CollectConfig(behaviour="offripp_test_user_planners:FirstAllowed", episodes=3, episodes_per_shard=2,
                          env=env, workers=1)
    collect(first, tmp_path / "first", progress=False)
    data = OfflineDataset(tmp_path / "first")
    assert data.behaviour == first.behaviour
    for episode in data.iter_episodes():
        assert not episode.has_probs and not episode.behaviour_probs.any()
        obs = episode.observations()
        assert all(episode.action[t] == np.flatnonzero(obs[t]["action_mask"])[0] for t in range(len(episode)))

    module.LOG.clear()
    uniform = first.replace(behaviour="offripp_test_user_planners:Uniform")
    collect(uniform, tmp_path / "uniform", progress=False)
    episodes = list(OfflineDataset(tmp_path / "uniform").iter_episodes())
    assert all(e.has_probs for e in episodes)
    stored = np.concatenate([e.behaviour_probs for e in episodes])
    assert stored.dtype == np.float16 and np.array_equal(stored, np.stack(module.LOG).astype(np.float16))
    batch = next(OfflineDataset(tmp_path / "uniform").iter_transitions(64, shuffle=False))
    assert batch["has_probs"].all()
    assert np.array_equal(batch["behaviour_probs"], stored.astype(np.float32)[: len(batch["action"])])
    assert validate_dataset(tmp_path / "uniform", replay=True) == []


def test_mixed_graph_sizes_are_padded_with_node_valid(tiny, tmp_path):
    from offripp.data.reader import _carry_piece, _concat_pieces, _gather, episode_arrays
    from offripp.data.sequences import EpisodeSequence
    from offripp.nets.batch import make_sequence_batch

    small = CollectConfig(behaviour="greedy", episodes=2, episodes_per_shard=2,
                          env=LightConfig(num_nodes=30, budget_range=(2.0, 3.0)), workers=1)
    collect(small, tmp_path / "small", progress=False)
    episodes = list(OfflineDataset(tiny).iter_episodes(shards=[0]))[:2] + list(OfflineDataset(tmp_path / "small").iter_episodes())
    pieces = [episode_arrays(e, verify_encoding=False) for e in episodes]
    pool = _concat_pieces(pieces)
    count = len(pool["action"])
    batch = _gather(pool, np.arange(count))
    sizes = np.concatenate([np.full(len(e), e.num_nodes) for e in episodes])
    assert batch["node_features"].shape[1] == 42 and np.array_equal(batch["node_valid"].sum(axis=1), sizes)
    assert not batch["node_features"][~batch["node_valid"]].any()
    only_small = _gather(pool, np.arange(count - len(episodes[-1]), count))
    assert only_small["node_valid"] is None and only_small["node_features"].shape[1] == 32
    # carried over into another pool, the padded transitions keep their contents
    again = _gather(_concat_pieces([_carry_piece(batch), pieces[0]]), np.arange(count))
    for key, value in batch.items():
        assert np.array_equal(again[key], value), key
    # whole-episode batches pad the node axis the same way
    sequences = [EpisodeSequence(e.observations(verify_encoding=False), e.action, e.reward, e.terminated)
                 for e in episodes]
    whole = make_sequence_batch(sequences)
    per_episode = whole.x.node_valid.view(len(episodes), whole.steps, -1)[:, 0]
    assert per_episode.sum(dim=1).tolist() == [e.num_nodes for e in episodes]


def test_raor_collection_stores_its_slot_scores_and_others_do_not(tmp_path):
    env = LightConfig(num_nodes=40, budget_range=(2.0, 3.0))
    raor = CollectConfig(behaviour="raor:iterations=2", episodes=3, episodes_per_shard=2, env=env, workers=1)
    collect(raor, tmp_path / "raor", progress=False)
    episodes = list(OfflineDataset(tmp_path / "raor").iter_episodes())
    for episode in episodes:
        scores = episode.solver_scores
        assert scores.dtype == np.float32 and scores.shape == (len(episode), 20)
        # The chosen move is the solver's best-scored first move at every step (no fallback here).
        chosen = scores[np.arange(len(episode)), episode.action]
        assert np.isfinite(chosen).all() and np.array_equal(chosen, np.nanmin(scores, axis=1))
        masks = np.stack([o["action_mask"] for o in episode.observations()[:-1]]) > 0
        assert np.isnan(scores[~masks]).all()
    assert validate_dataset(tmp_path / "raor", replay=True) == []
    greedy = raor.replace(behaviour="greedy")
    collect(greedy, tmp_path / "greedy", progress=False)
    entry = read_manifest(tmp_path / "greedy")["shards"]["00000"]
    assert "solver_scores" not in load_shard(tmp_path / "greedy", entry)
    assert all(e.solver_scores is None for e in OfflineDataset(tmp_path / "greedy").iter_episodes())


def test_a_dataset_grows_by_whole_shards_and_never_drops_finished_ones(tmp_path):
    env = LightConfig(num_nodes=40, budget_range=(2.0, 3.0))
    small = CollectConfig(behaviour="greedy", episodes=4, episodes_per_shard=2, env=env, workers=1)
    collect(small, tmp_path / "ladder", progress=False)
    # While the next rung's shards are missing the folder is an incomplete dataset (kill -9 then)
    from offripp.collect import _resize
    manifest = read_manifest(tmp_path / "ladder")
    _resize(tmp_path / "ladder", manifest, small.replace(episodes=6))
    assert manifest["complete"] is False and manifest["num_shards"] == 3
    grown = collect(small.replace(episodes=6), tmp_path / "ladder", progress=False)  # the next rung
    direct = collect(small.replace(episodes=6), tmp_path / "direct", progress=False)
    assert grown["complete"] and grown["episodes"] == 6
    assert [e["sha256"] for e in grown["shards"].values()] == [e["sha256"] for e in direct["shards"].values()]
    assert OfflineDataset(tmp_path / "ladder").num_episodes == 6
    with pytest.raises(DatasetError, match="only grows or shrinks to its finished shards"):
        collect(small, tmp_path / "ladder", progress=False)  # finished work is never dropped
    odd = small.replace(episodes=5)  # its last shard holds one episode, [4, 5)
    collect(odd, tmp_path / "odd", progress=False)
    with pytest.raises(DatasetError, match="partial shard"):
        collect(odd.replace(episodes=6), tmp_path / "odd", progress=False)
    assert OfflineDataset(tmp_path / "ladder").num_episodes == 6
    with pytest.raises(DatasetError, match="another configuration"):
        collect(small.replace(episodes=6, seed=1), tmp_path / "ladder", progress=False)
