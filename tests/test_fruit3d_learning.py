"""The fruit3d network variant, its planner and online PPO on fruit3d.

Network: shapes and masks on real fruit3d observations, fused vs plain attention, the light
network unchanged (bit-identical outputs of the shipped expert checkpoint, recorded before
the trunk was generalised), checkpoint round trip and clear errors between the two
architectures. PPO: per-step episode data (replayed against the env), rollouts split among
worker processes, exact resume, the fruit3d log; old light config files. Planner: full
fruit3d episodes in greedy and sample mode; the command line. Tiny configs (a 4^3 x 4
lattice, budgets of 1-1.5) keep the file to seconds of CPU.
"""

from __future__ import annotations

import csv
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from offripp.algos.ppo import (FRUIT3D_LOG_COLUMNS, PPOConfig, batch_input, ppo_preset, round_generators, training_env,
                               rollout_round, train_ppo)
from _helpers import assert_float32_close, lstm_states, perturb_layer_norms, random_walk  # tests/ is on sys.path under pytest
from offripp.cli import main
from offripp.config import ConfigError, Fruit3DConfig
from offripp.envs.fruit3d import Fruit3DEnv
from offripp.envs.light import LightIntensityEnv
from offripp.nets import Catnipp3DNet, CatnippNet, NetInput, observations_to_input
from offripp.nets.checkpoint import CheckpointError, load_checkpoint, load_model_state, save_checkpoint
from offripp.planners import make_planner
from offripp.planners.catnipp import CatnippPlanner, load_catnipp

D, SLOTS = 128, 80
REPO = Path(__file__).resolve().parents[1]
LIGHT_EXPERT = REPO / "models" / "light" / "catnipp-expert.pt"
LIGHT_REFERENCE = Path(__file__).parent / "data" / "light_expert_reference.pt"
TIMING_COLUMNS = {"rollout_s", "update_s", "wall_s"}
TINY_ENV = Fruit3DConfig(lattice_size=4, budget_range=(1.0, 1.5))


def tiny(**changes) -> PPOConfig:
    """Two rounds of 4 short episodes (~5-8 steps each); shuffled minibatches of 8, so the
    resume test also covers the update's per-round generator."""
    return ppo_preset("fruit3d-quick").replace(total_episodes=8, episodes_per_round=4, batch_size=16, epochs=2,
                                               minibatch_size=8, snapshot_every=4, fruit3d=TINY_ENV).replace(**changes)


RUN_CONFIG = tiny()


def read_log(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def without_timing(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in rows]


def same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[key], b[key]) for key in a)


def walk(seed: int, steps: int, budget: float) -> list[dict]:
    """Observations along a random feasible walk of a fruit3d episode."""
    return random_walk(Fruit3DEnv(lattice_size=4, budget=budget, invalid_action="raise"), seed, steps)


@pytest.fixture(scope="module")
def observations() -> list[dict]:
    """Six decisions; the tight-budget episode has many budget-masked slots."""
    obs = walk(seed=1, steps=2, budget=3.0)[:3] + walk(seed=2, steps=2, budget=0.45)[:3]
    assert len(obs) == 6 and all(o["node_features"].shape == (SLOTS, 6) for o in obs)
    assert any(o["action_mask"].sum() < SLOTS // 2 for o in obs), "want budget-masked slots"
    return obs


@pytest.fixture(scope="module")
def net() -> Catnipp3DNet:
    """A fruit3d network with LayerNorms away from their identical defaults."""
    torch.manual_seed(0)
    return perturb_layer_norms(Catnipp3DNet().eval())


def _states(batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    return lstm_states(batch, D, seed)


# ---------------------------------------------------------------- network
def test_fruit3d_network_layers():
    trunk = Catnipp3DNet().trunk
    assert trunk.destination_embedding is None and trunk.pos_embedding is None
    assert trunk.node_embedding.in_features == 6 and trunk.query.in_features == D
    names = set(Catnipp3DNet().state_dict())
    assert not any("destination_embedding" in n or "pos_embedding" in n for n in names)
    assert Catnipp3DNet.architecture != CatnippNet.architecture


def test_shapes_and_masked_slots_on_fruit3d_observations(net, observations):
    hidden, cell = _states(len(observations))
    x = observations_to_input(observations, hidden, cell)
    assert x.pos_encoding is None and x.node_valid is None
    assert x.node_features.shape == (6, SLOTS, 6) and x.neighbor_slots.shape == (6, SLOTS)
    with torch.no_grad():
        log_probs, value, out = net(x)
    assert log_probs.shape == (6, SLOTS) and value.shape == (6,)
    assert out.decision.shape == out.hidden.shape == out.cell.shape == (6, D) and out.slots.shape == (6, SLOTS, D)
    probs = log_probs.exp()
    torch.testing.assert_close(probs.sum(dim=1), torch.ones(6))
    assert float(probs[~x.action_mask].max()) < 1e-12, "a masked slot has probability"
    assert (probs[x.action_mask] > 0).all()
    # The current node itself is never allowed.
    rows = np.array([o["neighbors"][o["current_node"]] for o in observations])
    assert not x.action_mask[torch.as_tensor(rows == np.array([[o["current_node"]] for o in observations]))].any()


def test_each_decision_uses_its_own_graph(net, observations):
    """The graph is resampled every step: a decision's output depends only on its own
    observation, whatever it is batched with."""
    hidden, cell = _states(len(observations), seed=1)
    with torch.no_grad():
        batched = net(observations_to_input(observations, hidden, cell))[0]
        for i, obs in enumerate(observations):
            alone = net(observations_to_input([obs], hidden[i:i + 1], cell[i:i + 1]))[0]
            torch.testing.assert_close(alone[0], batched[i], atol=1e-5, rtol=0)
    assert not np.array_equal(observations[0]["node_features"][:, :3], observations[1]["node_features"][:, :3])


def test_fused_and_plain_fruit3d_network_agree(net, observations):
    plain = Catnipp3DNet(fused=False).eval()
    plain.load_state_dict(net.state_dict())
    hidden, cell = _states(len(observations), seed=3)
    x = observations_to_input(observations, hidden, cell)
    with torch.no_grad():
        a, b = net(x), plain(x)
    torch.testing.assert_close(a[0], b[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(a[1], b[1], atol=1e-5, rtol=0)
    torch.testing.assert_close(a[2].decision, b[2].decision, atol=1e-5, rtol=0)


# 3 float32 epsilons per sequential stage of the light network (node embedding, encoder
# attention, encoder feed-forward, budget fusion, LSTM, query, decoder, pointer + log-softmax).
LIGHT_NETWORK_ULPS = 3 * 8


def _light_expert_outputs(net: CatnippNet, reference: dict) -> dict[str, torch.Tensor]:
    """The expert's outputs on the recorded batch, log-probabilities split into the allowed
    slots (magnitude ~20) and the masked ones (~-1e4), so each is compared on its own scale."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as recorded
    try:
        with torch.no_grad():
            log_probs, value, out = net(NetInput(**reference["input"]))
    finally:
        torch.set_num_threads(threads)
    mask = reference["input"]["action_mask"]
    return {"allowed log-probs": log_probs[mask], "masked log-probs": log_probs[~mask], "value": value,
            "hidden": out.hidden, "cell": out.cell, "decision": out.decision}


def _assert_matches_recording(ours: dict[str, torch.Tensor], reference: dict) -> None:
    mask = reference["input"]["action_mask"]
    recorded = {"allowed log-probs": reference["log_probs"][mask], "masked log-probs": reference["log_probs"][~mask],
                "value": reference["value"], "hidden": reference["hidden"], "cell": reference["cell"],
                "decision": reference["decision"]}
    for name, value in recorded.items():
        assert_float32_close(ours[name], value, LIGHT_NETWORK_ULPS, what=name)


def test_light_expert_outputs_are_unchanged():
    """tests/data/light_expert_reference.pt holds a padded batch of six light decisions and
    the expert's outputs on it, recorded (on an AVX-512 CPU) with the code before the trunk
    was generalised.

    Guarantee checked: the same network up to float32 rounding, on any x86-64 CPU. Another
    CPU kernel (``ATEN_CPU_CAPABILITY`` default / avx2 / avx512) or BLAS vendor may sum in
    another order, so bit-identity is not guaranteed across machines; every output must lie
    within LIGHT_NETWORK_ULPS (24) float32 epsilons of its tensor's largest magnitude.
    Measured between kernels: at most 7.3 epsilons (AVX2 and default against the AVX-512
    recording). Why it still catches a real change: moving one weight by 1e-3 moves the
    outputs by more than 24 epsilons for 90% of 210 randomly drawn weights (98% of those
    that change the outputs on this batch at all; the rest feed ReLUs that are off here), and
    the second half of this test checks one such broken weight is rejected."""
    reference = torch.load(LIGHT_REFERENCE, weights_only=True)
    net = load_catnipp(LIGHT_EXPERT)
    assert type(net) is CatnippNet
    _assert_matches_recording(_light_expert_outputs(net, reference), reference)
    with torch.no_grad():
        net.trunk.node_embedding.weight[0, 0] += 1e-3  # a deliberately broken weight
    with pytest.raises(AssertionError, match="exceeds 24 float32 epsilons"):
        _assert_matches_recording(_light_expert_outputs(net, reference), reference)


def test_light_network_parameters_unchanged():
    """Same names and shapes as the shipped light checkpoints (catnipp-v1)."""
    if not LIGHT_EXPERT.exists():
        pytest.skip(f"{LIGHT_EXPERT} is not in this checkout")
    shipped = load_checkpoint(LIGHT_EXPERT, CatnippNet.architecture)["model"]
    ours = CatnippNet().state_dict()
    assert list(ours) == list(shipped) and all(ours[k].shape == shipped[k].shape for k in ours)


def test_observations_with_and_without_encoding_do_not_batch(observations):
    light = LightIntensityEnv(num_nodes=30, budget_range=(2.0, 3.0)).reset(seed=0)[0]
    with pytest.raises(ValueError, match="with and without 'pos_encoding'"):
        observations_to_input([light, observations[0]], *_states(2))


def test_network_refuses_the_other_tasks_input(net, observations):
    x = observations_to_input(observations[:1], *_states(1))
    with pytest.raises(ValueError, match="takes 4 node features, the input has 6"):
        CatnippNet()(x)


# ---------------------------------------------------------------- checkpoints
@pytest.fixture(scope="module")
def weights_file(net, tmp_path_factory) -> Path:
    return save_checkpoint({"architecture": Catnipp3DNet.architecture, "model": net.state_dict()},
                           tmp_path_factory.mktemp("ckpt") / "fruit3d.pt")


def test_checkpoint_round_trip(net, weights_file, observations):
    loaded = load_catnipp(weights_file)
    assert type(loaded) is Catnipp3DNet and not loaded.training
    assert same_weights(loaded.state_dict(), net.state_dict())
    x = observations_to_input(observations, *_states(len(observations)))
    with torch.no_grad():
        assert torch.equal(loaded(x)[0], net(x)[0])
    assert type(load_catnipp(weights_file, task="fruit3d")) is Catnipp3DNet


def test_architecture_mismatch_errors(weights_file):
    path = str(weights_file)
    with pytest.raises(CheckpointError, match=f"{path}.*'catnipp3d-v1', expected 'catnipp-v1'"):
        load_checkpoint(weights_file, CatnippNet.architecture)
    with pytest.raises(CheckpointError, match=f"{path}: holds a fruit3d network.*cannot play the light task"):
        load_catnipp(weights_file, task="light")
    with pytest.raises(CheckpointError, match=f"{path}: weights do not fit"):
        load_model_state(CatnippNet(), load_checkpoint(weights_file), weights_file)
    if LIGHT_EXPERT.exists():
        with pytest.raises(CheckpointError, match="holds a light network.*cannot play the fruit3d task"):
            load_catnipp(LIGHT_EXPERT, task="fruit3d")
        with pytest.raises(CheckpointError, match="'catnipp-v1', expected 'catnipp3d-v1'"):
            load_checkpoint(LIGHT_EXPERT, Catnipp3DNet.architecture)
    foreign = save_checkpoint({"architecture": "qnet-v1", "model": {}}, weights_file.with_name("foreign.pt"))
    with pytest.raises(CheckpointError, match="'qnet-v1', expected one of 'catnipp-v1', 'catnipp3d-v1'"):
        load_catnipp(foreign)


# ---------------------------------------------------------------- planner
def play(planner, seed: int, budget: float = 1.5) -> tuple[int, dict]:
    env = Fruit3DEnv(lattice_size=4, budget=budget, invalid_action="raise")
    obs, info = env.reset(seed=seed)
    planner.reset(obs, env)
    steps = 0
    while True:
        obs, _, terminated, truncated, info = env.step(planner.act(obs))
        steps += 1
        if terminated or truncated:
            return steps, info


def test_planner_plays_fruit3d_episodes_to_termination(weights_file):
    greedy = make_planner(f"catnipp:{weights_file}", seed=1, task="fruit3d")
    assert isinstance(greedy, CatnippPlanner) and greedy.mode == "greedy" and not greedy.uses_pos_encoding
    steps, info = play(greedy, seed=4)
    assert info["success"] and steps >= 2 and 0 <= info["detection_rate"] <= 1
    assert play(make_planner(f"catnipp:{weights_file}", seed=9, task="fruit3d"), seed=4)[0] == steps
    sampler = make_planner(f"catnipp:path={weights_file},mode=sample", seed=1, task="fruit3d")
    first = play(sampler, seed=4)
    assert first[1]["success"] and play(sampler, seed=4)[0] == first[0]  # reseeded on reset


def test_planner_names_the_file_on_the_wrong_env(weights_file):
    light_obs, _ = LightIntensityEnv(num_nodes=30, budget_range=(2.0, 3.0)).reset(seed=0)
    with pytest.raises(CheckpointError, match=f"{weights_file}: holds a fruit3d network.*needs 6 node features"):
        CatnippPlanner(weights_file).reset(light_obs)
    with pytest.raises(CheckpointError, match=f"{weights_file}: holds a fruit3d network"):
        make_planner(f"catnipp:{weights_file}", task="light")
    with pytest.raises(ValueError, match=f"{weights_file}: trajectory sampling.*light task only"):
        CatnippPlanner(weights_file, mode="ts")
    if LIGHT_EXPERT.exists():
        fruit_obs, _ = Fruit3DEnv(lattice_size=4).reset(seed=0)
        with pytest.raises(CheckpointError, match=f"{LIGHT_EXPERT}: holds a light network.*needs 4 node features "
                                                  "and 'pos_encoding'; these observations have 6"):
            CatnippPlanner(LIGHT_EXPERT).reset(fruit_obs)


# ---------------------------------------------------------------- PPO: config
def test_old_light_config_files_load_as_light(tmp_path):
    old = REPO / "models" / "light" / "ppo-fast" / "config.json"
    if old.exists():
        config = PPOConfig.load(old)
        assert config.task == "light" and config.fruit3d == Fruit3DConfig()
    # And a config written before the keys existed, whatever is checked out.
    data = PPOConfig().to_dict()
    del data["task"], data["fruit3d"]
    assert PPOConfig.from_dict(data) == PPOConfig()


def test_fruit3d_config_round_trip_and_validation(tmp_path):
    config = ppo_preset("fruit3d")
    assert config.task == "fruit3d" and config.fruit3d.lattice_size == 50
    assert tuple(config.fruit3d.budget_range) == (7.0, 9.0)
    assert (config.batch_size, config.epochs, config.minibatch_size, config.episodes_per_round) == (64, 8, None, 12)
    assert config.gae_lambda is None and config.old_logp == "learner" and config.lr == 1e-4
    quick = ppo_preset("fruit3d-quick")
    assert quick.fruit3d.lattice_size == 10 and tuple(quick.fruit3d.budget_range) == (2.0, 3.0)
    assert config.reward_scale == quick.reward_scale == 0.01 and PPOConfig().reward_scale == 1.0
    assert PPOConfig.load(RUN_CONFIG.save(tmp_path / "c.json")) == RUN_CONFIG
    with pytest.raises(ConfigError, match="task must be one of light, fruit3d"):
        PPOConfig(task="fruit2d").validate()
    with pytest.raises(ConfigError, match="lattice_size"):
        tiny(fruit3d=Fruit3DConfig(lattice_size=1))
    with pytest.raises(ConfigError, match="reward_scale must be a positive number"):
        tiny(reward_scale=0.0)


# ---------------------------------------------------------------- PPO: rollouts
def test_rollout_stores_per_step_graphs_and_matches_the_env():
    config = tiny()
    torch.manual_seed(0)
    net = Catnipp3DNet().eval()
    episodes = rollout_round(net, config, 0)
    numpy_rng, _ = round_generators(config.seed, 0)
    seeds = numpy_rng.integers(2**31 - 1, size=config.episodes_per_round)
    for lane, episode in enumerate(episodes):
        steps = len(episode)
        assert episode.pos_encoding is None and episode.node_features.shape == (steps, SLOTS, 6)
        assert episode.neighbor_slots.shape == episode.action_mask.shape == (steps, SLOTS)
        assert episode.action_mask.gather(1, episode.action[:, None]).all(), "a masked action was taken"
        assert episode.success and float(episode.next_value[-1]) == 0.0
        # Replay: every step's stored features, neighbour row and mask are that step's own.
        env = training_env(config, None)
        obs, _ = env.reset(seed=int(seeds[lane]))
        for t, action in enumerate(episode.action.tolist()):
            assert np.array_equal(obs["node_features"], episode.node_features[t].numpy())
            assert np.array_equal(obs["neighbors"][obs["current_node"]], episode.neighbor_slots[t].numpy())
            assert np.array_equal(obs["action_mask"] > 0, episode.action_mask[t].numpy())
            assert int(obs["current_node"]) == int(episode.current[t])
            obs, reward, terminated, _, info = env.step(action)
            assert float(episode.reward[t]) == pytest.approx(reward, rel=1e-6, abs=1e-6)  # stored as float32
        assert terminated and episode.detection_rate == info["detection_rate"]
        assert episode.final_cov_trace == info["cov_trace"]
        assert steps > 1 and not torch.equal(episode.node_features[0, :, :3], episode.node_features[1, :, :3])
    # Batches of stored transitions rebuild the rollout's network input exactly.
    x = batch_input(episodes, [(0, 0), (1, 1)])
    assert x.pos_encoding is None and x.node_features.shape == (2, SLOTS, 6)
    with torch.no_grad():
        log_probs = net(x)[0]
    torch.testing.assert_close(log_probs[0, episodes[0].action[0]], episodes[0].logp[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(log_probs[1, episodes[1].action[1]], episodes[1].logp[1], atol=1e-5, rtol=0)


def test_fruit3d_rollouts_split_among_worker_processes_play_the_same_episodes():
    """As the light test in test_ppo.py: actions, observations, rewards and detection rates
    bit-identical across processes (per-lane float64 env arithmetic, the same code and
    kernels in both); log-probs up to float32 rounding (16 epsilons of their magnitude), since
    batches of other sizes take other kernel paths."""
    from offripp.parallel import TaskPool

    config = tiny(episodes_per_round=3, snapshot_every=3)
    torch.manual_seed(3)
    net = Catnipp3DNet()
    here = rollout_round(net, config, 1)
    with TaskPool(workers=2) as pool:
        split = rollout_round(net, config, 1, pool)
    assert len(split) == len(here) == 3
    for a, b in zip(here, split):
        assert a.action.tolist() == b.action.tolist() and a.detection_rate == b.detection_rate
        assert torch.equal(a.node_features, b.node_features) and torch.equal(a.reward, b.reward)
        assert_float32_close(b.logp, a.logp, 16, what="log-probs")


# ---------------------------------------------------------------- PPO: training and resume
@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> SimpleNamespace:
    """Two rounds straight; one round, a copy of that state, then a resumed second round."""
    root = tmp_path_factory.mktemp("ppo3d")
    straight, resumed, after_one = root / "straight", root / "resumed", root / "after_one"
    train_ppo(RUN_CONFIG, straight, progress=False)
    train_ppo(RUN_CONFIG, resumed, progress=False, max_rounds=1)
    shutil.copytree(resumed, after_one)
    train_ppo(PPOConfig(), resumed, resume=True, progress=False)  # config.json is the truth
    return SimpleNamespace(straight=straight, resumed=resumed, after_one=after_one)


def test_fruit3d_training_resumes_exactly(runs):
    """Guarantee checked: bit-identity between one process's uninterrupted run and its own
    stop-and-resume (same machine, same kernels, one thread), on any CPU."""
    straight, resumed = load_checkpoint(runs.straight / "last.pt"), load_checkpoint(runs.resumed / "last.pt")
    assert straight["architecture"] == resumed["architecture"] == Catnipp3DNet.architecture
    assert same_weights(straight["model"], resumed["model"])
    assert not same_weights(straight["model"], load_checkpoint(runs.after_one / "last.pt")["model"]), \
        "round 2 trained nothing"
    for key in ("round", "episodes", "updates"):
        assert straight[key] == resumed[key]
    assert straight["round"] == 2 and straight["updates"] >= 2
    assert straight["scheduler"] == resumed["scheduler"]
    a, b = straight["optimizer"]["state"], resumed["optimizer"]["state"]
    assert a.keys() == b.keys() and all(torch.equal(a[i]["exp_avg"], b[i]["exp_avg"]) for i in a)
    assert without_timing(read_log(runs.straight / "log.csv")) == without_timing(read_log(runs.resumed / "log.csv"))
    assert PPOConfig.load(runs.resumed / "config.json") == RUN_CONFIG
    snapshot = load_checkpoint(runs.straight / "snapshots" / "ep000008.pt", Catnipp3DNet.architecture)
    assert same_weights(snapshot["model"], straight["model"])


def test_fruit3d_log_has_the_detection_rate(runs):
    rows = read_log(runs.straight / "log.csv")
    assert list(rows[0]) == FRUIT3D_LOG_COLUMNS and len(rows) == 2
    for row in rows:
        assert 0 < float(row["mean_detection_rate"]) <= 1
        assert float(row["success_rate"]) == 1.0
        assert all(np.isfinite(float(row[key])) for key in ("policy_loss", "value_loss", "entropy", "lr"))


def test_reward_scale_scales_the_update_not_the_log(tmp_path):
    """Round 1 plays the same seeded initial network either way: same logged returns; the
    update sees rewards x reward_scale, so its value loss is of the scaled targets."""
    logs = {}
    for scale in (1.0, 0.01):
        train_ppo(tiny(total_episodes=4, reward_scale=scale), tmp_path / str(scale), progress=False)
        logs[scale] = read_log(tmp_path / str(scale) / "log.csv")[0]
    assert logs[1.0]["mean_return"] == logs[0.01]["mean_return"] and float(logs[1.0]["mean_return"]) < -10
    assert float(logs[0.01]["value_loss"]) < 1e-2 * float(logs[1.0]["value_loss"])


def test_trained_checkpoint_plays_through_the_planner(runs):
    planner = make_planner(f"catnipp:{runs.straight / 'last.pt'}", task="fruit3d")
    assert play(planner, seed=7)[1]["success"]


# ---------------------------------------------------------------- command line
def test_cli_trains_fruit3d_and_plots(tmp_path, capsys, monkeypatch):
    config = tmp_path / "tiny.json"
    RUN_CONFIG.replace(total_episodes=4).save(config)
    run = tmp_path / "run"
    assert main(["train", "--algo", "ppo", "--task", "fruit3d", "--config", str(config), "--out", str(run),
                 "--quiet"]) == 0
    assert load_checkpoint(run / "last.pt")["architecture"] == Catnipp3DNet.architecture
    assert main(["train", "--algo", "ppo", "--task", "fruit3d", "--resume", str(run), "--quiet"]) == 0
    assert main(["plot", str(run)]) == 0 and (run / "learning_curve.png").stat().st_size > 0
    capsys.readouterr()
    assert main(["train", "--algo", "ppo", "--task", "light", "--resume", str(run), "--quiet"]) == 2
    assert "is a run of task fruit3d" in capsys.readouterr().err
    assert main(["train", "--algo", "ppo", "--task", "light", "--preset", "fruit3d-quick",
                 "--out", str(tmp_path / "x")]) == 2
    assert "preset 'fruit3d-quick' is for task fruit3d" in capsys.readouterr().err
    # Offline training takes its task from the dataset (tests/test_fruit3d_data.py); no dataset here.
    assert main(["train", "--algo", "bc", "--task", "fruit3d", "--dataset", str(tmp_path), "--out",
                 str(tmp_path / "y")]) == 2
    assert "not a dataset" in capsys.readouterr().err
