"""Collect an offline dataset with any behaviour (a Planner), in crash-safe shards.

Episode e is fully determined by (config seed, e): its instance (random start and
destination, a budget drawn from the range, ``num_nodes`` PRM points) and the behaviour's
own randomness. Shard i holds episodes [i E, (i + 1) E). A shard is one task (a worker
process or a Ray task); it is written atomically and entered in the manifest only when
complete, so an interrupted collection resumed with the same command recollects only the
unfinished shards and produces exactly the dataset an uninterrupted run would have.

Behaviours: any method spec of :func:`offripp.planners.make_planner` (``greedy``, ``raor``,
``catnipp:PATH``, ``module:Class``), plus ``expert`` (the shipped expert policy) and
``medium`` (episodes spread round-robin over the shipped checkpoints trained for 256-512
episodes). Network behaviours run all episodes of a shard in lock-step with one batched
forward pass per decision and record the behaviour's action probabilities.

Task fruit3d (``CollectConfig.task``, the env configured by ``CollectConfig.fruit3d``):
episode e is ``Fruit3DEnv.reset(seed=episode_seed(seed, e))`` played by the behaviour; the
shard stores the seed and the actions (the env is deterministic given both; see
:mod:`offripp.data.format`). Behaviours: the method specs that support fruit3d (``greedy``,
``random``, ``catnipp:PATH`` of a fruit3d network, ``module:Class``), plus ``expert`` and
``medium``: the shipped fruit3d PPO snapshots (1,440 episodes; 288, 384 and 480 in turn)
sampling their actions (:data:`FRUIT3D_BEHAVIOURS`); every episode is
played on its own, also for networks: a lock-step shard would hold one lattice GP per
episode (~100-200 MB each at lattice 50). A planner's ``last_action_probs`` (the catnipp
planner sets it) is recorded as for light.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
from tqdm.auto import tqdm

from offripp import __version__
from offripp.config import CollectConfig, ConfigError, task_config
from offripp.data.cache import Fruit3DStateRows, write_fruit3d_cache
from offripp.data.format import (DATASET_FORMAT, DatasetError, load_shard, manifest_field_order, manifest_task,
                                 read_manifest, shard_name, write_manifest, write_shard)
from offripp.envs import make_env
from offripp.envs.fruit3d import Fruit3DEnv
from offripp.envs.light import LightIntensityEnv
from offripp.io import exclusive_folder
from offripp.parallel import run_tasks
from offripp.planners import make_planner, validate_method, weights_digests
from offripp.shipped import models_dir

MODELS_DIR = models_dir() / "light"  # the checkout's models/ or the wheel's (offripp/shipped.py)
FRUIT3D_MODELS_DIR = MODELS_DIR.parent / "fruit3d"
# The fruit3d behaviours (models/fruit3d/README.md): snapshots of one PPO run, played sampling
# as the reference tests them; "medium" takes the paper's 256-512-episode window in turn, one
# checkpoint per episode as on light (their arg-max mostly turns on the spot).
FRUIT3D_BEHAVIOURS = {"expert": ("ppo-ep001440.pt",),
                      "medium": ("ppo-ep000288.pt", "ppo-ep000384.pt", "ppo-ep000480.pt")}


def episode_seed(seed: int, episode: int) -> int:
    """Seed of episode ``episode`` (instance and behaviour randomness)."""
    return int(np.random.SeedSequence([int(seed), int(episode)]).generate_state(1)[0])


def medium_checkpoints() -> list[Path]:
    """The shipped checkpoints trained for 256-512 episodes (the 'medium' behaviour)."""
    paths = sorted((MODELS_DIR / "medium").glob("*.pt"))
    if not paths:
        raise ConfigError(f"no medium checkpoints in {MODELS_DIR / 'medium'}")
    return paths


def resolve_behaviour(spec: str, episode: int, task: str = "light") -> str:
    """Method spec used for ``episode`` (expands 'expert' and 'medium': on light the shipped
    expert and the medium checkpoints in turn, on fruit3d the shipped snapshots, sampling)."""
    return COLLECTION[task].resolve_behaviour(spec, episode)


def _resolve_fruit3d_behaviour(spec: str, episode: int) -> str:
    if spec in FRUIT3D_BEHAVIOURS:
        files = FRUIT3D_BEHAVIOURS[spec]
        path = FRUIT3D_MODELS_DIR / files[episode % len(files)]
        if not path.exists():
            raise ConfigError(f"the fruit3d {spec} policy {path} is not shipped")
        return f"catnipp:path={path},mode=sample"
    return spec


def _resolve_light_behaviour(spec: str, episode: int) -> str:
    if spec == "expert":
        path = MODELS_DIR / "catnipp-expert.pt"
        if not path.exists():
            raise ConfigError(f"the expert policy is not at {path}: {MODELS_DIR.parent} holds no light/catnipp-expert.pt "
                              "(set OFFRIPP_MODELS_DIR to a folder laid out like the repository's models/)")
        return f"catnipp:{path}"
    if spec == "medium":
        paths = medium_checkpoints()
        return f"catnipp:{paths[episode % len(paths)]}"
    return spec


def behaviour_weights(spec: str, task: str = "light") -> dict[str, str]:
    """SHA-256 of every weights file the behaviour ``spec`` plays, by file name; empty for a
    planner without weights files (greedy, RAOr, a user class).

    The manifest keeps it so that resuming or reusing a dataset after the weights behind a
    name changed (a new shipped expert, a retrained run) is refused instead of silently
    mixing two policies in one dataset."""
    return {name: digest for one in behaviour_specs(spec, task) for name, digest in weights_digests(one).items()}


def behaviour_specs(spec: str, task: str = "light") -> list[str]:
    """Every method spec the behaviour ``spec`` plays (the checkpoints a "medium" takes in
    turn; one spec otherwise)."""
    turns = COLLECTION[task].behaviour_turns(spec)
    return [resolve_behaviour(spec, e, task) for e in range(turns)]


def _light_behaviour_turns(spec: str) -> int:
    return len(medium_checkpoints()) if spec == "medium" else 1


def _fruit3d_behaviour_turns(spec: str) -> int:
    return len(FRUIT3D_BEHAVIOURS[spec]) if spec in FRUIT3D_BEHAVIOURS else 1


# ----------------------------------------------------------------------------- one shard
class _EpisodeRecorder:
    """Accumulates one episode's arrays while it is played (either task's env: ``k`` is its
    number of action slots; measurements are counted for the light env only, fruit3d
    datasets do not store them)."""

    def __init__(self, env: LightIntensityEnv | Fruit3DEnv, index: int, seed: int) -> None:
        self.env, self.index, self.seed = env, index, seed
        self.k = int(env.action_space.n)
        self.light = isinstance(env, LightIntensityEnv)
        self.actions: list[int] = []
        self.nodes: list[int] = []
        self.rewards: list[float] = []
        self.probs: list[np.ndarray] = []
        self.scores: list[np.ndarray] | None = []  # None once a step had no solver scores
        self.labels: list[int] = []  # the labeller's slot per step (labelled collections only)
        self.measure_counts: list[int] = []
        self.last_measurement = 0
        self.env_arrays: dict[str, Any] | None = None  # set by finish()

    def record(self, action: int, reward: float, probs: np.ndarray | None,
               scores: np.ndarray | None = None) -> None:
        env = self.env
        self.actions.append(action)
        self.nodes.append(env.current_node)
        self.rewards.append(reward)
        if probs is None:
            probs = np.zeros(self.k)
        else:  # a copy: a planner may update its array in place at the next step
            probs = np.array(probs, dtype=np.float64)
            if probs.shape != (self.k,):
                raise ValueError(f"behaviour action probabilities must have shape ({self.k},), got {probs.shape}")
        self.probs.append(probs)
        if scores is None:
            self.scores = None
        elif self.scores is not None:
            scores = np.array(scores, dtype=np.float64)
            if scores.shape != (self.k,):
                raise ValueError(f"solver scores must have shape ({self.k},), got {scores.shape}")
            self.scores.append(scores)
        if self.light:
            self.measure_counts.append(env.gp.count - self.last_measurement)
            self.last_measurement = env.gp.count

    def finish(self) -> None:
        """The episode has ended: keep copies of what the light shard reads from the env and
        let the env go. A shard's recorders live until the shard is written, and a fruit3d env
        at lattice 50 holds ~100 MB of GP buffers: a 100-episode shard that kept its envs held
        about 10 GB per worker."""
        env = self.env
        if self.light:
            self.env_arrays = {
                "budget": float(env.total_budget), "num_nodes": int(env.num_nodes),
                "node_coords": np.array(env.graph.coords), "pos_encoding": np.array(env.graph.positional_encoding),
                "field_means": np.array(env.instance.field_means), "field_sigmas": np.array(env.instance.field_sigmas),
                "measurement_points": np.array(env.measurement_points),
                "measurement_values": np.array(env.measurement_values),
            }
        self.env = None


def _offsets(counts) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


def _shard_arrays(records: list[_EpisodeRecorder], has_probs: list[bool], infos: list[dict]) -> dict[str, np.ndarray]:
    """The light shard (:data:`offripp.data.format.SHARD_KEYS`) of played episodes."""
    if any(r.env_arrays is None for r in records):
        raise RuntimeError("a light shard's episode was not finished (_EpisodeRecorder.finish)")
    envs = [r.env_arrays for r in records]
    lengths = [len(r.actions) for r in records]
    # A solver behaviour's per-slot scores, kept only when every step of the shard has them.
    optional = ({"solver_scores": np.concatenate([np.reshape(r.scores, (-1, r.k)) for r in records])}
                if all(r.scores is not None for r in records) else {})
    if records and all(len(r.labels) == len(r.actions) and r.labels for r in records):  # a labelled collection
        optional["solver_action"] = np.concatenate([r.labels for r in records])
    return {**optional,
        "episode_index": np.array([r.index for r in records]),
        "episode_seed": np.array([r.seed for r in records]),
        "budget": np.array([e["budget"] for e in envs]),
        "node_offsets": _offsets([e["num_nodes"] for e in envs]),
        "node_coords": np.concatenate([e["node_coords"] for e in envs]),
        "pos_encoding": np.concatenate([e["pos_encoding"] for e in envs]),
        "field_offsets": _offsets([len(e["field_means"]) for e in envs]),
        "field_means": np.concatenate([e["field_means"] for e in envs]),
        "field_sigmas": np.concatenate([e["field_sigmas"] for e in envs]),
        "step_offsets": _offsets(lengths),
        "action": np.concatenate([r.actions for r in records]),
        "node": np.concatenate([r.nodes for r in records]),
        "reward": np.concatenate([r.rewards for r in records]),
        "behaviour_probs": np.concatenate([np.stack(r.probs) for r in records]),
        "has_probs": np.array(has_probs),
        "measurement_offsets": _offsets(np.concatenate([r.measure_counts for r in records])),
        "measurement_points": np.concatenate([e["measurement_points"] for e in envs]),
        "measurement_values": np.concatenate([e["measurement_values"] for e in envs]),
        "terminated": np.array([bool(i["success"]) for i in infos]),
        "truncated": np.array([not i["success"] for i in infos]),
        "final_cov_trace": np.array([i["cov_trace"] for i in infos]),
        "final_rmse": np.array([i["rmse"] for i in infos]),
        "remaining_budget": np.array([i["remaining_budget"] for i in infos]),
    }


def _fruit3d_shard_arrays(records: list[_EpisodeRecorder], has_probs: list[bool],
                          infos: list[dict]) -> dict[str, np.ndarray]:
    """The fruit3d shard (:data:`offripp.data.format.FRUIT3D_SHARD_KEYS`): seeds, actions and
    what the replay checks; everything else is rebuilt from the seed."""
    return {
        "episode_index": np.array([r.index for r in records]),
        "episode_seed": np.array([r.seed for r in records]),
        "budget": np.array([i["budget"] for i in infos]),
        "step_offsets": _offsets([len(r.actions) for r in records]),
        "action": np.concatenate([r.actions for r in records]),
        "node": np.concatenate([r.nodes for r in records]),
        "reward": np.concatenate([r.rewards for r in records]),
        "behaviour_probs": np.concatenate([np.stack(r.probs) for r in records]),
        "has_probs": np.array(has_probs),
        # An episode ends one way or the other: no affordable move (success) or the step cap.
        "terminated": np.array([bool(i["success"]) for i in infos]),
        "truncated": np.array([not i["success"] for i in infos]),
        "final_detection_rate": np.array([i["detection_rate"] for i in infos]),
        "final_cov_trace": np.array([i["cov_trace"] for i in infos]),
        "remaining_budget": np.array([i["remaining_budget"] for i in infos]),
    }


def make_collect_env(config: CollectConfig) -> LightIntensityEnv | Fruit3DEnv:
    """The env a collection of ``config`` plays (masked actions raise): the env the reader
    replays in (:func:`offripp.data.fruit3d.replay_env` for fruit3d)."""
    return make_env(task_config(config), invalid_action="raise")


def collect_shard(config_dict: dict[str, Any], shard: int, directory: str,
                  state_cache: bool = False) -> dict[str, Any]:
    """Play and write shard ``shard``; returns its manifest entry (picklable task).

    ``state_cache`` (fruit3d): also write the shard's state cache from the observations the
    episodes were played on, after the shard itself (the arrays a replay of the written
    shard would give, :func:`~offripp.data.cache.build_fruit3d_shard_cache`), so that the
    dataset needs no replay before training."""
    config = CollectConfig.from_dict(config_dict)
    start = shard * config.episodes_per_shard
    stop = min(start + config.episodes_per_shard, config.episodes)
    episodes = list(range(start, stop))
    seeds = [episode_seed(config.seed, e) for e in episodes]
    started = time.perf_counter()
    specs = [resolve_behaviour(config.behaviour, e, config.task) for e in episodes]
    rows = Fruit3DStateRows() if state_cache else None  # fruit3d only: collect() refuses it otherwise
    if (COLLECTION[config.task].lockstep_networks and not config.labeller
            and all(spec.startswith("catnipp:") for spec in specs)):
        records, has_probs, infos = _play_network_lockstep(config, episodes, seeds, specs)
    else:
        records, has_probs, infos = [], [], []
        for e, s, spec in zip(episodes, seeds, specs):
            record, probs_known, info = _play_single(config, e, s, spec, rows)
            records.append(record)
            has_probs.append(probs_known)
            infos.append(info)
    arrays = COLLECTION[config.task].shard_arrays(records, has_probs, infos)
    name = shard_name(shard)
    checksum, size = write_shard(Path(directory) / name, arrays, config.task)
    entry = {"shard": shard, "file": name, "sha256": checksum, "bytes": size, "episodes": [start, stop],
             "transitions": int(arrays["step_offsets"][-1])}
    if rows is not None:
        write_fruit3d_cache(directory, entry, rows)
    return {**entry, "seconds": time.perf_counter() - started}


def labeller_seed(seed: int) -> int:
    """Seed of an episode's labeller (and of its drive draws), from the episode's seed: apart
    from the behaviour's own."""
    return int(np.random.SeedSequence([int(seed), 1]).generate_state(1)[0])


def _play_single(config: CollectConfig, index: int, seed: int, spec: str,
                 rows: Fruit3DStateRows | None = None) -> tuple[_EpisodeRecorder, bool, dict]:
    """Play episode ``index`` with the behaviour ``spec``; ``rows`` (fruit3d) gathers the
    state cache rows of its observations s_0 ... s_T."""
    env = make_collect_env(config)
    planner = make_planner(spec, seed=seed, task=config.task)
    obs, info = env.reset(seed=seed)
    if rows is not None:
        rows.add(obs)
    planner.reset(obs, env)
    labeller = make_planner(config.labeller, seed=labeller_seed(seed), task=config.task) if config.labeller else None
    if labeller is not None:
        labeller.reset(obs, env)
        drives = np.random.default_rng([labeller_seed(seed), 2])
    record = _EpisodeRecorder(env, index, seed)
    # with a labeller that drives, the executed moves come from a mixture, not from the
    # behaviour's recorded probabilities
    probs_known = config.labeller_drives == 0.0
    while True:
        action = planner.act(obs)
        probs = getattr(planner, "last_action_probs", None)
        probs_known = probs_known and probs is not None  # meaningful only if given at every step
        scores = getattr(planner, "last_slot_scores", None)
        if labeller is not None:  # the labeller plans on the same belief; it drives with labeller_drives
            label = labeller.act(obs)
            scores = getattr(labeller, "last_slot_scores", None)
            record.labels.append(label)
            if drives.random() < config.labeller_drives:
                action = label
        obs, reward, terminated, truncated, info = env.step(action)
        record.record(action, reward, probs, scores)
        if rows is not None:
            rows.add(obs)
        if terminated or truncated:
            if rows is not None:
                rows.end_episode()
            record.finish()
            return record, probs_known, info


def _play_network_lockstep(config: CollectConfig, episodes: list[int], seeds: list[int],
                           specs: list[str]) -> tuple[list[_EpisodeRecorder], list[bool], list[dict]]:
    """All episodes of the shard in lock-step: one batched forward per checkpoint per decision."""
    import torch

    from offripp.nets import observations_to_input
    from offripp.planners.catnipp import load_catnipp

    nets = {spec: load_catnipp(spec.split(":", 1)[1]) for spec in sorted(set(specs))}
    envs = [make_collect_env(config) for _ in episodes]
    observations = [env.reset(seed=s)[0] for env, s in zip(envs, seeds)]
    records = [_EpisodeRecorder(env, e, s) for env, e, s in zip(envs, episodes, seeds)]
    infos: list[dict] = [{} for _ in episodes]
    hidden = torch.zeros(len(episodes), 128)
    cell = torch.zeros(len(episodes), 128)
    active = list(range(len(episodes)))
    with torch.no_grad():
        while active:
            still = []
            for spec, net in nets.items():
                lanes = [i for i in active if specs[i] == spec]
                if not lanes:
                    continue
                index = torch.as_tensor(lanes)
                x = observations_to_input([observations[i] for i in lanes], hidden[index], cell[index])
                log_probs, _, out = net(x)
                hidden[index], cell[index] = out.hidden, out.cell
                probs = log_probs.exp().numpy()
                actions = probs.argmax(axis=1)  # the greedy variant, as the paper's datasets
                for j, i in enumerate(lanes):
                    observations[i], reward, terminated, truncated, info = envs[i].step(int(actions[j]))
                    records[i].record(int(actions[j]), reward, probs[j])
                    if terminated or truncated:
                        infos[i] = info
                        records[i].finish()
                    else:
                        still.append(i)
            active = sorted(still)
    return records, [True] * len(episodes), infos


# ----------------------------------------------------------------------------- driver
def collect(config: CollectConfig, directory: str | Path, ray_address: str | None = None,
            progress: bool = True, state_cache: bool = False) -> dict[str, Any]:
    """Collect (or resume collecting) ``config`` into ``directory``; returns the manifest.
    Raises :class:`~offripp.io.FolderBusyError` while another process collects into it.

    ``state_cache`` (fruit3d only): write each new shard's state cache as it is collected
    (``DIR/cache/``, :mod:`offripp.data.cache`), from the observations the episodes were
    played on, which saves the replay of ``offripp dataset cache`` (about as long again
    as the env's share of the collection). It changes nothing in the dataset; shards
    collected before without it are left to ``offripp dataset cache``."""
    config.validate()
    if state_cache and config.task != "fruit3d":
        raise ConfigError(f"a state cache during collection is for fruit3d datasets; build a {config.task} "
                          "dataset's cache after collecting it with `offripp dataset cache DIR`")
    validate_method(resolve_behaviour(config.behaviour, 0, config.task), task=config.task)
    if config.labeller:
        validate_method(config.labeller, task=config.task)
    with exclusive_folder(directory, "collects into"):
        return _collect(config, directory, ray_address, progress, state_cache)


def _collect(config: CollectConfig, directory: str | Path, ray_address: str | None, progress: bool,
             state_cache: bool) -> dict[str, Any]:
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    weights = behaviour_weights(config.behaviour, config.task)
    if config.labeller:  # a labeller with weights files (catnipp:, bc:, guided:) is checked the same way
        weights.update({f"labeller:{name}": digest for name, digest in weights_digests(config.labeller).items()})
    if (out / "manifest.json").exists():
        manifest = read_manifest(out)
        if manifest_task(manifest) != config.task:
            raise DatasetError(f"{out} holds a {manifest_task(manifest)} dataset, this collection is {config.task}; "
                               "use another --out")
        COLLECTION[config.task].check_resume(out, manifest, config)
        saved_config = manifest.get("config")
        try:  # fields added since the manifest was written take their legacy values, which keep its meaning
            saved_config = CollectConfig.from_dict(saved_config).identity()
        except ConfigError as err:
            raise DatasetError(f"{out}/manifest.json: its collection config is unreadable: {err}") from None
        # Compare in JSON form: the manifest holds lists where the config has tuples.
        wanted = json.loads(json.dumps(config.identity()))
        saved = json.loads(json.dumps(saved_config))
        resized = saved != wanted and {**saved, "episodes": wanted["episodes"]} == wanted
        if saved != wanted and not resized:
            raise DatasetError(f"{out} holds a dataset collected with another configuration; "
                               "use the same options to resume, or another --out")
        _check_behaviour_weights(out, manifest, weights)
        manifest["shards"] = _verified_shards(out, manifest)
        if resized:
            _resize(out, manifest, config)
        # a damaged shard dropped above (recollected below) makes the dataset incomplete meanwhile
        manifest["complete"] = len(manifest["shards"]) == config.num_shards
    else:
        manifest = {"format": DATASET_FORMAT, "created_by": f"offripp {__version__}", "task": config.task,
                    "behaviour": config.behaviour, "behaviour_weights": weights, "config": config.identity(),
                    "num_shards": config.num_shards, "episodes": config.episodes, "shards": {},
                    "complete": False, **COLLECTION[config.task].manifest_extras(config)}
    write_manifest(out, manifest)
    config.save(out / "collect_config.json")
    todo = [i for i in range(config.num_shards) if f"{i:05d}" not in manifest["shards"]]
    bar = tqdm(total=config.episodes, initial=config.episodes - sum(_shard_size(config, i) for i in todo),
               desc=f"collect {config.behaviour}", unit="ep", disable=not progress)
    started = time.perf_counter()
    done_now = 0

    def finished(entry: dict[str, Any]) -> None:
        nonlocal done_now
        manifest["shards"][f"{entry['shard']:05d}"] = entry
        write_manifest(out, manifest)
        count = entry["episodes"][1] - entry["episodes"][0]
        done_now += count
        bar.update(count)
        bar.set_postfix(ep_per_s=f"{done_now / max(time.perf_counter() - started, 1e-9):.2f}")

    config_dict = config.to_dict()
    try:
        for entry in run_tasks(collect_shard, [(config_dict, shard, str(out), state_cache) for shard in todo],
                               config.workers, ray_address):
            finished(entry)
    finally:
        bar.close()
    manifest["complete"] = len(manifest["shards"]) == config.num_shards
    write_manifest(out, manifest)
    return manifest


def _check_field_order(directory: Path, manifest: dict[str, Any], config: CollectConfig) -> None:
    """Refuse to resume a light dataset whose instances were drawn in another field order
    than ``config``'s (one dataset, one version), with a message naming the flag; a manifest
    written before the version existed holds "blocked" ones (LightConfig's legacy value)."""
    saved_order = manifest_field_order(manifest)
    wanted = config.env.field_order
    if saved_order != wanted:
        raise DatasetError(
            f"{directory} holds a dataset whose light fields were drawn in the {saved_order!r} order"
            f"{' (written before offripp recorded the order)' if 'field_order' not in manifest else ''}, "
            f"this collection draws them in the {wanted!r} order; resuming would mix two versions of the "
            f"instances in one dataset. Resume it with --field-order {saved_order} (or env.field_order in the "
            "config), or collect into another --out")


@dataclass(frozen=True)
class TaskCollection:
    """What collecting differs in between the tasks (:data:`COLLECTION`)."""

    resolve_behaviour: Callable[[str, int], str]  # (behaviour spec, episode) -> method spec
    behaviour_turns: Callable[[str], int]  # how many method specs a behaviour takes in turn
    shard_arrays: Callable[[list, list[bool], list[dict]], dict[str, np.ndarray]]  # played episodes -> shard
    # Network behaviours play a shard's episodes in lock-step, one batched forward per decision
    # (light); fruit3d plays each episode alone (a lock-step shard would hold one lattice GP
    # per episode, ~100-200 MB each at lattice 50).
    lockstep_networks: bool
    check_resume: Callable[[Path, dict[str, Any], CollectConfig], None]  # refuse an incompatible folder
    manifest_extras: Callable[[CollectConfig], dict[str, Any]]  # task-specific manifest keys
    # the named behaviours that sample their moves (fruit3d's snapshots, as the reference tests them)
    sampling_behaviours: frozenset[str] = frozenset()


COLLECTION: dict[str, TaskCollection] = {
    "light": TaskCollection(
        resolve_behaviour=_resolve_light_behaviour, behaviour_turns=_light_behaviour_turns,
        shard_arrays=_shard_arrays, lockstep_networks=True, check_resume=_check_field_order,
        # the instances' version (also in config.env), read without parsing the config
        manifest_extras=lambda config: {"field_order": config.env.field_order}),
    "fruit3d": TaskCollection(
        resolve_behaviour=_resolve_fruit3d_behaviour, behaviour_turns=_fruit3d_behaviour_turns,
        shard_arrays=_fruit3d_shard_arrays, lockstep_networks=False,
        check_resume=lambda directory, manifest, config: None, manifest_extras=lambda config: {},
        sampling_behaviours=frozenset(FRUIT3D_BEHAVIOURS)),
}


def behaviour_samples(spec: str, task: str = "light") -> bool:
    """True when the named behaviour ``spec`` of ``task`` samples its moves (fruit3d's expert
    and medium snapshots); its data's arg-max imitation then deploys differently from it."""
    return spec in COLLECTION[task].sampling_behaviours


def _check_behaviour_weights(directory: Path, manifest: dict[str, Any], weights: dict[str, str]) -> None:
    """Refuse a dataset whose behaviour's weights files are not the ones behind its name now."""
    if "behaviour_weights" not in manifest:
        # Written before offripp recorded weights: nothing to compare against.
        warnings.warn(f"{directory}: the manifest does not record the behaviour's weights, so offripp "
                      "cannot check that they are unchanged since it was collected", stacklevel=3)
        return
    if manifest["behaviour_weights"] != weights:
        changed = sorted(name for name in set(manifest["behaviour_weights"]) | set(weights)
                         if manifest["behaviour_weights"].get(name) != weights.get(name))
        raise DatasetError(f"{directory} was collected with other weights for behaviour "
                           f"{manifest['behaviour']!r} (changed: {', '.join(changed)}); collect it again "
                           "into another --out, or restore those weights")


def _shard_size(config: CollectConfig, shard: int) -> int:
    start = shard * config.episodes_per_shard
    return min(start + config.episodes_per_shard, config.episodes) - start


def _resize(directory: Path, manifest: dict[str, Any], config: CollectConfig) -> None:
    """Give the dataset in ``directory`` ``config.episodes`` episodes (a dataset-size ladder:
    2,000 episodes, then more, in one folder). Episode e depends only on (seed, e) and shard i
    holds episodes [i E, (i + 1) E), so every finished shard that the new size would write
    with the same episodes is kept as it is. A size that would drop or cut short a finished
    shard is refused (finished work is never thrown away)."""
    done = max((entry["episodes"][1] for entry in manifest["shards"].values()), default=0)
    if config.episodes < done:
        raise DatasetError(f"{directory}: holds finished episodes up to {done}, more than the {config.episodes} "
                           f"asked for; a dataset only grows or shrinks to its finished shards (at least {done})")
    for key, entry in manifest["shards"].items():
        start, stop = entry["episodes"]
        if stop - start != _shard_size(config, int(key)):
            raise DatasetError(f"{directory}: its finished shard {entry['file']} holds episodes [{start}, {stop}), "
                               f"a partial shard that a dataset of {config.episodes} episodes would write with "
                               f"other episodes; grow a dataset from a multiple of {config.episodes_per_shard} "
                               "episodes (or collect into another --out)")
    manifest["config"] = config.identity()
    manifest["episodes"] = config.episodes
    manifest["num_shards"] = config.num_shards
    # until the missing shards are in, a grown dataset is incomplete (a reader refuses it)
    manifest["complete"] = len(manifest["shards"]) == config.num_shards


def _verified_shards(directory: Path, manifest: dict[str, Any]) -> dict[str, Any]:
    """Manifest entries whose shard file is intact; a damaged one is dropped (recollected)."""
    kept = {}
    task = manifest_task(manifest)
    for key, entry in manifest["shards"].items():
        try:
            load_shard(directory, entry, verify=True, task=task)
        except DatasetError:
            continue
        kept[key] = entry
    return kept
