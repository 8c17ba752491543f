"""Online PPO for the CAtNIPP network (the expert and medium behaviour policies).

Reads top to bottom: config and presets, rollout of one round of episodes in lock-step (one
batched forward pass per decision), advantages, the PPO update, checkpoints and the
training loop with exact resume.

Presets: ``fast`` (the command line's default; 2 epochs of 256-transition minibatches per
batch, GAE 0.95, rollout-time log-probabilities: about 3x the episodes per CPU hour and a
better policy after the same training time, see ``models/light/README.md``), ``reference``
and ``quick`` (a smoke test); for the 3D fruit task ``fruit3d`` and ``fruit3d-quick``.

Reference recipe (preset ``reference`` and the defaults of :class:`PPOConfig`; CAtNIPP):
Adam lr 1e-4 decayed x0.96 every 32 PPO updates; gamma 1; one-step TD advantages
r + V(s') - V(s) from rollout-time values; batches of 1024 transitions, 8 full-batch epochs each, clip 0.2, value coefficient 0.5, entropy 0,
gradient norm clipped at 10; training graphs of 200-399 nodes (one size per round),
budgets 6-8, random start and destination; "old" log-probabilities recomputed by the
learner just before the epochs; leftover transitions of a round dropped.

Tasks (``PPOConfig.task``): "light" plays ``LightIntensityEnv`` (graph size drawn per round
from ``nodes_range``) with :class:`~offripp.nets.CatnippNet`; "fruit3d" plays
``make_env(config.fruit3d)`` with :class:`~offripp.nets.Catnipp3DNet`.
Both store the same per-step data (node features, the current node's neighbour row, mask,
budget feature), which is what fruit3d's per-step resampled graph needs; only the light
positional encoding is static per episode (stored once; none on fruit3d).

fruit3d recipe (preset ``fruit3d``; docs/design/fruit3d-reference.md §7), kept from the
reference: 12 episodes per round (its 12 workers), Adam lr 1e-4 x0.96 every 32 updates of
one 64-transition batch, 8 epochs per batch, clip 0.2, value coefficient 0.5, entropy 0,
gradient norm 10, gamma 1, one-step TD advantages (not normalised), return-to-go targets,
learner-recomputed old log-probabilities, episode-order shuffle, leftover transitions
dropped, budgets 7-9 on the 50^3 x 4 lattice with the reference rewards. Changed: the
update is our working PPO (every 64-transition batch takes its 8 Adam steps; the
reference's gradient accumulation over 1024 trains only a round's last minibatch,
fruit3d-reference §9.11); the update sees the rewards x 0.01 (``reward_scale``; the env's rewards and the
logged returns stay the reference's): with value targets of order -100 (the terminal
"-missed fruit voxels", fruit3d-reference §9.10) the value loss of ~1e4 grows the shared decision
embedding until the pointer's tanh saturates, a uniform policy with no gradient (measured
on ``fruit3d-quick`` without the scale: raw logits 53-64 after 256 episodes, approx_kl
exactly 0 from round 6 on); with gamma 1 a constant scale leaves the optimal policy as it
is. The env follows ``Fruit3DEnv``'s documented decisions (module docstring of
``offripp.envs.fruit3d.env``); the run has a length (``total_episodes``) instead of an
endless loop, and snapshots every 96 episodes (a multiple of the round) instead of 32.

LSTM state: the reference's way, kept: every transition stores the (h, c) *before* its
decision from the rollout, and the update feeds those as fixed inputs for one LSTM step, so
there is no back-propagation through time.

Determinism and resume: round r draws its graph size and instances from a generator seeded
by (seed, r), episode i of the round samples its actions from one seeded by (seed, r, i), and
a checkpoint is written only between rounds, so a run resumed from its last checkpoint
continues exactly as if it had never stopped, and rollouts split among worker processes
(``train_ppo(workers=...)``, ``offripp train --workers``) play the same episodes.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, ClassVar

import numpy as np
import torch
from tqdm.auto import tqdm

from offripp.config import (FIELD_ORDERS, LEGACY_FIELD_ORDER, REFERENCE_FIELD_ORDER, TASKS, ConfigBase, ConfigError,
                            Fruit3DConfig, LightConfig)
from offripp.envs import make_env
from offripp.envs.fruit3d import Fruit3DEnv
from offripp.envs.light import LightIntensityEnv
from offripp.io import exclusive_folder
from offripp.nets import TASK_NETWORKS, CatnippNet, NetInput, observations_to_input
from offripp.nets.checkpoint import load_checkpoint, load_model_state, save_checkpoint
from offripp.parallel import TaskPool


# ----------------------------------------------------------------------------- config
@dataclass
class PPOConfig(ConfigBase):
    """Online PPO training (defaults: the CAtNIPP reference recipe on the light task).

    ``nodes_range``, ``budget_range``, ``k`` and ``max_steps`` configure the light env;
    task "fruit3d" takes its env from ``fruit3d`` instead. Config files written before
    ``task`` existed load as light runs.
    """

    total_episodes: int = 51200
    episodes_per_round: int = 32
    nodes_range: tuple[int, ...] = (200, 399)
    budget_range: tuple[float, ...] = (6.0, 8.0)
    k: int = 20
    max_steps: int = 256
    # Draw order of the light training instances' fields (LightConfig.field_order); a config
    # written before the order was recorded trained on "blocked" ones and resumes on them.
    field_order: str = REFERENCE_FIELD_ORDER
    task: str = "light"  # "light" or "fruit3d"
    fruit3d: Fruit3DConfig = field(default_factory=Fruit3DConfig)
    lr: float = 1e-4
    lr_decay: float = 0.96
    lr_decay_every: int = 32  # PPO updates
    gamma: float = 1.0
    reward_scale: float = 1.0  # rewards x this for advantages and value targets (the log keeps the env's)
    gae_lambda: float | None = None  # None: one-step TD advantage (reference)
    batch_size: int = 1024
    epochs: int = 8
    minibatch_size: int | None = None  # None: full-batch gradient steps (reference)
    clip: float = 0.2
    value_coef: float = 0.5
    entropy_coef: float = 0.0
    grad_clip: float = 10.0
    old_logp: str = "learner"  # "learner" (reference) or "behaviour" (rollout-time)
    snapshot_every: int = 32  # episodes between kept weight snapshots
    seed: int = 0
    threads: int = 0  # torch intra-op threads (0 = leave torch's default)
    device: str = "cpu"  # learner and rollout forward passes ("cuda" on a GPU; exact resume is CPU-only)
    # A checkpoint of this task's network whose weights start a new run (fine-tuning, e.g. a
    # learning-rate restart from a shipped expert); the optimizer and schedule start afresh.
    # A resumed run keeps its own state and does not read it again.
    init_from: str | None = None

    LEGACY_VALUES: ClassVar[dict[str, Any]] = {"field_order": LEGACY_FIELD_ORDER}

    def validate(self) -> None:
        if self.total_episodes < 1 or self.episodes_per_round < 1:
            raise ConfigError("PPOConfig.total_episodes and episodes_per_round must be >= 1")
        if self.field_order not in FIELD_ORDERS:
            raise ConfigError(f"PPOConfig.field_order must be one of {', '.join(FIELD_ORDERS)}, "
                              f"got {self.field_order!r}")
        if self.task not in TASKS:
            raise ConfigError(f"PPOConfig.task must be one of {', '.join(TASKS)}, got {self.task!r}")
        _TASK_TRAINING[self.task].validate(self)
        self.fruit3d.validate()
        if self.batch_size < 1 or self.epochs < 1 or (self.minibatch_size is not None and self.minibatch_size < 1):
            raise ConfigError("PPOConfig.batch_size, epochs and minibatch_size must be >= 1")
        if self.old_logp not in ("learner", "behaviour"):
            raise ConfigError("PPOConfig.old_logp must be 'learner' or 'behaviour'")
        if not (math.isfinite(self.reward_scale) and self.reward_scale > 0):
            raise ConfigError(f"PPOConfig.reward_scale must be a positive number, got {self.reward_scale}")
        if self.gae_lambda is not None and not 0 <= self.gae_lambda <= 1:
            raise ConfigError("PPOConfig.gae_lambda must be in [0, 1] or null")
        if self.snapshot_every < 1 or self.snapshot_every % self.episodes_per_round:
            raise ConfigError("PPOConfig.snapshot_every must be a positive multiple of episodes_per_round")


PPO_PRESETS: dict[str, PPOConfig] = {
    "reference": PPOConfig(),
    # The command line's default: more learning per CPU hour than "reference" (measured in
    # models/light/README.md): the update is >90% of a reference round's time, so 2 epochs of 256-transition
    # minibatches make the same 8 gradient steps per batch at a quarter of the cost; GAE
    # lowers the variance of the one-step TD advantage; rollout-time log-probabilities
    # save the learner's extra forward pass (they equal the learner's when one update
    # follows each round).
    "fast": PPOConfig(epochs=2, minibatch_size=256, gae_lambda=0.95, old_logp="behaviour"),
    # A few minutes on 2 cores: small graphs, small batches; for smoke tests and demos.
    # A round yields ~145-175 transitions (16 short episodes), so the batch must be well
    # below that or no update ever happens (a round's leftover transitions are dropped).
    "quick": PPOConfig(total_episodes=128, episodes_per_round=16, nodes_range=(40, 60),
                       budget_range=(2.0, 3.0), batch_size=64, epochs=4, lr=3e-4,
                       snapshot_every=32),
    # The fruit3d reference recipe (module docstring): one 64-transition batch = the
    # reference's minibatch, 8 epochs on it, the LR decayed every 32 of them; 12 episodes
    # a round. ~30-37 steps per budget-8 episode, so a round makes ~5-7 updates. Rewards
    # x 0.01 for the update (module docstring: without it the policy dies).
    "fruit3d": PPOConfig(task="fruit3d", total_episodes=12000, episodes_per_round=12, batch_size=64, epochs=8,
                         reward_scale=0.01, snapshot_every=96, fruit3d=Fruit3DConfig()),
    # Minutes on one core: a 10^3 x 4 lattice, budgets 2-3 (~10-12 steps an episode), GAE and
    # rollout-time log-probabilities (as "fast"). Measured: the mean detection rate of a
    # round rises from ~0.17 (rounds 1-8) to ~0.28 (rounds 41-64); at lr 3e-4 it rose as
    # fast but collapsed once to a uniform policy (one update of approx_kl 0.27).
    "fruit3d-quick": PPOConfig(task="fruit3d", total_episodes=1024, episodes_per_round=16, batch_size=64,
                               epochs=4, gae_lambda=0.95, old_logp="behaviour", reward_scale=0.01,
                               snapshot_every=128, fruit3d=Fruit3DConfig(lattice_size=10, budget_range=(2.0, 3.0))),
}


# The preset `offripp train --algo ppo` takes on each task when none is named.
DEFAULT_PPO_PRESETS: dict[str, str] = {"light": "fast", "fruit3d": "fruit3d"}


def ppo_preset(name: str) -> PPOConfig:
    """A fresh copy of the PPO preset ``name`` (a key of :data:`PPO_PRESETS`); ConfigError otherwise."""
    if name not in PPO_PRESETS:
        raise ConfigError(f"unknown PPO preset {name!r}; choose from {', '.join(PPO_PRESETS)}")
    return PPOConfig.from_dict(PPO_PRESETS[name].to_dict())


class TrainingDiverged(RuntimeError):
    """A loss or gradient norm became NaN or infinite; no checkpoint is written from that state."""


# ----------------------------------------------------------------------------- rollout
@dataclass
class Episode:
    """One rollout episode: per-step tensors stacked along the first axis."""

    node_features: torch.Tensor  # (T, n, F): per step (fruit3d: the node poses change every step)
    budget_feature: torch.Tensor  # (T, n, 1)
    pos_encoding: torch.Tensor | None  # (n, 32), static per episode (light); None on fruit3d
    current: torch.Tensor  # (T,)
    neighbor_slots: torch.Tensor  # (T, k): the current node's neighbour row at each step
    action_mask: torch.Tensor  # (T, k) bool
    hidden: torch.Tensor  # (T, D) LSTM state before each decision
    cell: torch.Tensor
    action: torch.Tensor  # (T,)
    logp: torch.Tensor  # (T,) behaviour log-probability of the action
    value: torch.Tensor  # (T,)
    reward: torch.Tensor  # (T,)
    next_value: torch.Tensor  # (T,) V(s') from the rollout; 0 after the terminal step
    final_cov_trace: float = 0.0
    success: bool = False
    detection_rate: float | None = None  # fruit3d: final detected fruit voxels / fruit voxels

    def __len__(self) -> int:
        return len(self.action)


def round_generators(seed: int, round_index: int) -> tuple[np.random.Generator, torch.Generator]:
    """Per-round generators: numpy for sizes and instance seeds, torch for action sampling."""
    sequence = np.random.SeedSequence([seed, round_index])
    numpy_rng = np.random.default_rng(sequence)
    torch_rng = torch.Generator().manual_seed(int(sequence.generate_state(1, np.uint64)[0] % (2**63)))
    return numpy_rng, torch_rng


def _forward_on_cpu(net: CatnippNet, x: NetInput):
    """Forward ``x`` (built on the CPU) on the net's device; results back on the CPU, where
    the environments, the sampling generator and the stored transitions live."""
    device = next(net.parameters()).device
    if device.type == "cpu":
        return net(x)
    log_probs, values, out = net(x.to(device))
    out.hidden, out.cell = out.hidden.cpu(), out.cell.cpu()
    return log_probs.cpu(), values.cpu(), out


def lane_generator(seed: int, round_index: int, lane: int) -> torch.Generator:
    """Action-sampling generator of episode ``lane`` of round ``round_index``. Each episode
    samples from its own stream, so a round's episodes do not depend on how its lanes are
    split among worker processes."""
    state = np.random.SeedSequence([seed, round_index, lane]).generate_state(1, np.uint64)[0]
    return torch.Generator().manual_seed(int(state % (2**63)))


def rollout_round(net: CatnippNet, config: PPOConfig, round_index: int, pool: TaskPool | None = None) -> list[Episode]:
    """Play the round's ``episodes_per_round`` episodes: in this process in lock-step (one
    batched forward per decision), or, given a :class:`~offripp.parallel.TaskPool` of several
    workers, split into contiguous groups of lanes, each group in lock-step in one worker on
    a CPU copy of the weights. Episodes come back in lane order; the same episodes for any
    split, up to the last bits of batched floating-point arithmetic."""
    numpy_rng, _ = round_generators(config.seed, round_index)
    num_nodes = _TASK_TRAINING[config.task].round_graph_size(config, numpy_rng)  # drawn before the seeds
    seeds = numpy_rng.integers(2**31 - 1, size=config.episodes_per_round)
    lanes = [(lane, int(seed)) for lane, seed in enumerate(seeds)]
    if pool is None or pool.size <= 1:
        return rollout_lanes(net, config, round_index, num_nodes, lanes)
    weights = {key: value.detach().cpu() for key, value in net.state_dict().items()}
    groups = [group.tolist() for group in np.array_split(np.arange(len(lanes)), min(pool.size, len(lanes)))]
    tasks = [(weights, config.to_dict(), round_index, num_nodes, [lanes[i] for i in group]) for group in groups]
    return [episode for part in pool.map(_rollout_task, tasks) for episode in part]


def _rollout_task(weights: dict[str, torch.Tensor], config_dict: dict[str, Any], round_index: int,
                  num_nodes: int | None, lanes: list[tuple[int, int]]) -> list[Episode]:
    """A group of lanes in a worker process (picklable task)."""
    torch.set_num_threads(1)
    config = PPOConfig.from_dict(config_dict)
    net = TASK_NETWORKS[config.task]()
    net.load_state_dict(weights)
    return rollout_lanes(net, config, round_index, num_nodes, lanes)


def training_env(config: PPOConfig, num_nodes: int | None) -> LightIntensityEnv | Fruit3DEnv:
    """A training environment of the config's task, built by :func:`offripp.envs.make_env`
    (a masked action raises: the policy never takes one). ``num_nodes``: the round's light
    graph size (None on fruit3d, whose graphs always have 80 action-nodes)."""
    return make_env(_TASK_TRAINING[config.task].env_config(config, num_nodes), invalid_action="raise")


@dataclass(frozen=True)
class _TaskTraining:
    """What online PPO does differently per task: the checks of the task's own PPOConfig
    fields, the graph size of a round (drawn from the round's generator before its episode
    seeds; None where the task's graphs have one size) and the env config of a round."""

    validate: Callable[[PPOConfig], None]
    round_graph_size: Callable[[PPOConfig, np.random.Generator], int | None]
    env_config: Callable[[PPOConfig, int | None], LightConfig | Fruit3DConfig]


def _validate_light_fields(config: PPOConfig) -> None:
    if len(config.nodes_range) != 2 or not 1 <= config.nodes_range[0] <= config.nodes_range[1]:
        raise ConfigError(f"PPOConfig.nodes_range must be (low, high) with 1 <= low <= high, got {config.nodes_range}")
    if config.k > config.nodes_range[0] + 2:
        raise ConfigError(f"PPOConfig.k = {config.k} needs graphs of at least {config.k} nodes")
    if len(config.budget_range) != 2 or not 0 < config.budget_range[0] <= config.budget_range[1]:
        raise ConfigError("PPOConfig.budget_range must be (low, high) with 0 < low <= high")


# Light draws one graph size per round and takes PPOConfig's own env fields; fruit3d graphs
# always have 80 action-nodes, and its env is the Fruit3DConfig section.
_TASK_TRAINING: dict[str, _TaskTraining] = {
    "light": _TaskTraining(
        validate=_validate_light_fields,
        round_graph_size=lambda config, rng: int(rng.integers(config.nodes_range[0], config.nodes_range[1] + 1)),
        env_config=lambda config, num_nodes: LightConfig(num_nodes=num_nodes, k=config.k,
                                                         budget_range=tuple(config.budget_range),
                                                         max_steps=config.max_steps, field_order=config.field_order)),
    "fruit3d": _TaskTraining(validate=lambda config: None, round_graph_size=lambda config, rng: None,
                             env_config=lambda config, num_nodes: config.fruit3d),
}


@torch.no_grad()
def rollout_lanes(net: CatnippNet, config: PPOConfig, round_index: int, num_nodes: int | None,
                  lanes: list[tuple[int, int]]) -> list[Episode]:
    """Play episodes ``lanes`` ((lane index, instance seed) pairs) of a round in lock-step."""
    count = len(lanes)
    envs = [training_env(config, num_nodes) for _ in range(count)]
    observations = [env.reset(seed=seed)[0] for env, (_, seed) in zip(envs, lanes)]
    generators = [lane_generator(config.seed, round_index, lane) for lane, _ in lanes]
    hidden, cell = net.initial_state(count)
    steps: list[list[dict[str, Any]]] = [[] for _ in range(count)]
    active = list(range(count))
    final_info: list[dict[str, Any]] = [{} for _ in range(count)]
    truncated_ids = []
    while active:
        index = torch.as_tensor(active)
        x = observations_to_input([observations[i] for i in active], hidden[index], cell[index])
        log_probs, values, out = _forward_on_cpu(net, x)
        probs = log_probs.exp()
        still_active = []
        for j, i in enumerate(active):
            action = int(torch.multinomial(probs[j], 1, generator=generators[i]))
            steps[i].append({
                "node_features": x.node_features[j], "budget_feature": x.budget_feature[j],
                "current": x.current[j], "neighbor_slots": x.neighbor_slots[j], "action_mask": x.action_mask[j],
                "hidden": x.hidden[j], "cell": x.cell[j], "action": action,
                "logp": float(log_probs[j, action]), "value": float(values[j])})
            observations[i], reward, terminated, truncated, info = envs[i].step(action)
            steps[i][-1]["reward"] = float(reward)
            if terminated or truncated:
                final_info[i] = info
                if truncated:
                    truncated_ids.append(i)
            else:
                still_active.append(i)
        hidden[index], cell[index] = out.hidden, out.cell
        active = still_active
    # Truncated episodes bootstrap from V(s_T), evaluated once all lanes have stopped.
    bootstrap = {i: 0.0 for i in range(count)}
    if truncated_ids:
        index = torch.as_tensor(truncated_ids)
        x = observations_to_input([observations[i] for i in truncated_ids], hidden[index], cell[index])
        _, values, _ = _forward_on_cpu(net, x)
        bootstrap.update({i: float(v) for i, v in zip(truncated_ids, values)})
    episodes = []
    for i in range(count):
        record = steps[i]
        values = torch.tensor([s["value"] for s in record])
        next_values = torch.cat([values[1:], torch.tensor([bootstrap[i]])])
        pos_encoding = observations[i].get("pos_encoding")
        episodes.append(Episode(
            node_features=torch.stack([s["node_features"] for s in record]),
            budget_feature=torch.stack([s["budget_feature"] for s in record]),
            pos_encoding=None if pos_encoding is None else torch.as_tensor(pos_encoding),
            current=torch.stack([s["current"] for s in record]),
            neighbor_slots=torch.stack([s["neighbor_slots"] for s in record]),
            action_mask=torch.stack([s["action_mask"] for s in record]),
            hidden=torch.stack([s["hidden"] for s in record]), cell=torch.stack([s["cell"] for s in record]),
            action=torch.tensor([s["action"] for s in record]), logp=torch.tensor([s["logp"] for s in record]),
            value=values, reward=torch.tensor([s["reward"] for s in record]), next_value=next_values,
            final_cov_trace=float(final_info[i]["cov_trace"]), success=bool(final_info[i]["success"]),
            detection_rate=final_info[i].get("detection_rate")))
    return episodes


# ----------------------------------------------------------------------------- advantages
def advantages_and_returns(episode: Episode, gamma: float, gae_lambda: float | None) -> tuple[torch.Tensor, torch.Tensor]:
    """(advantage, value target) per step.

    Reference (gae_lambda None): advantage = r + gamma V(s') - V(s); target = discounted
    return-to-go plus the bootstrap value of a truncated episode. With gae_lambda: GAE and
    target = advantage + V(s).
    """
    deltas = episode.reward + gamma * episode.next_value - episode.value
    if gae_lambda is None:
        returns = torch.empty_like(episode.reward)
        running = float(episode.next_value[-1])  # 0 at a terminal step, V(s_T) if truncated
        for t in range(len(episode) - 1, -1, -1):
            running = float(episode.reward[t]) + gamma * running
            returns[t] = running
        return deltas, returns
    advantages = torch.empty_like(deltas)
    running = 0.0
    for t in range(len(episode) - 1, -1, -1):
        running = float(deltas[t]) + gamma * gae_lambda * running
        advantages[t] = running
    return advantages, advantages + episode.value


def batch_input(episodes: list[Episode], rows: list[tuple[int, int]]) -> NetInput:
    """Network input for transitions ``rows`` = [(episode index, step), ...] (padded)."""
    sizes = [episodes[e].node_features.shape[1] for e, _ in rows]
    n = max(sizes)
    b = len(rows)
    first = episodes[rows[0][0]]
    node_features = torch.zeros(b, n, first.node_features.shape[2])
    budget = torch.zeros(b, n, 1)
    pos = None if first.pos_encoding is None else torch.zeros(b, n, first.pos_encoding.shape[1])
    for j, (e, t) in enumerate(rows):
        size = sizes[j]
        node_features[j, :size] = episodes[e].node_features[t]
        budget[j, :size] = episodes[e].budget_feature[t]
        if pos is not None:
            pos[j, :size] = episodes[e].pos_encoding
    valid = None if min(sizes) == n else torch.arange(n)[None, :] < torch.tensor(sizes)[:, None]
    pick = lambda name: torch.stack([getattr(episodes[e], name)[t] for e, t in rows])  # noqa: E731
    return NetInput(node_features=node_features, pos_encoding=pos, budget_feature=budget,
                    current=pick("current"), neighbor_slots=pick("neighbor_slots"),
                    action_mask=pick("action_mask"), hidden=pick("hidden"), cell=pick("cell"), node_valid=valid)


# ----------------------------------------------------------------------------- update
def ppo_update(net: CatnippNet, optimizer: torch.optim.Optimizer, config: PPOConfig, x: NetInput,
               actions: torch.Tensor, behaviour_logp: torch.Tensor, advantages: torch.Tensor,
               returns: torch.Tensor, generator: torch.Generator) -> dict[str, float]:
    """``epochs`` passes of clipped PPO over one batch; returns mean losses."""
    if config.old_logp == "learner":
        with torch.no_grad():
            old_logp = net(x)[0].gather(1, actions[:, None])[:, 0]
    else:
        old_logp = behaviour_logp
    size = len(actions)
    minibatch = config.minibatch_size or size
    totals = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0}
    count = 0
    for _ in range(config.epochs):
        order = torch.randperm(size, generator=generator) if minibatch < size else torch.arange(size)
        for start in range(0, size, minibatch):
            idx = order[start:start + minibatch]
            sub = NetInput(**{name: (None if value is None else value[idx]) for name, value in vars(x).items()})
            log_probs, values, _ = net(sub)
            new_logp = log_probs.gather(1, actions[idx, None])[:, 0]
            ratio = torch.exp(new_logp - old_logp[idx])
            adv = advantages[idx]
            policy_loss = -torch.min(ratio * adv, ratio.clamp(1 - config.clip, 1 + config.clip) * adv).mean()
            value_loss = torch.mean((values - returns[idx]) ** 2)
            probs = log_probs.exp()
            entropy = -(probs * log_probs).sum(dim=-1).mean()
            loss = policy_loss + config.value_coef * value_loss - config.entropy_coef * entropy
            if not torch.isfinite(loss):
                raise TrainingDiverged(f"PPO loss became {loss.item()} (policy {policy_loss.item()}, "
                                       f"value {value_loss.item()}); stopping without writing a checkpoint")
            optimizer.zero_grad()
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
            if not torch.isfinite(grad_norm):
                # Clipping an infinite norm scales the gradient by 0 (inf * 0 = NaN): the
                # step would write NaN weights into the next checkpoint.
                raise TrainingDiverged(f"PPO gradient norm became {grad_norm.item()} (loss {loss.item()}); "
                                       "stopping without writing a checkpoint")
            optimizer.step()
            totals["policy_loss"] += policy_loss.item()
            totals["value_loss"] += value_loss.item()
            totals["entropy"] += entropy.item()
            totals["approx_kl"] += (old_logp[idx] - new_logp).mean().item()
            count += 1
    return {key: value / count for key, value in totals.items()}


# ----------------------------------------------------------------------------- run state
LOG_COLUMNS = ["round", "episodes", "updates", "mean_final_cov_trace", "success_rate", "mean_return",
               "mean_length", "policy_loss", "value_loss", "entropy", "approx_kl", "lr", "transitions",
               "rollout_s", "update_s", "wall_s"]
# fruit3d logs the round's mean final detection rate too; a light log keeps its columns.
FRUIT3D_LOG_COLUMNS = LOG_COLUMNS[:4] + ["mean_detection_rate"] + LOG_COLUMNS[4:]


def log_columns(task: str) -> list[str]:
    """The ``log.csv`` columns of a run of ``task``."""
    return _TASK_LOGS[task][0]


# Per task: the log.csv columns, and the task's own values of a round's episodes.
_TASK_LOGS: dict[str, tuple[list[str], Callable[[list], dict[str, float]]]] = {
    "light": (LOG_COLUMNS, lambda episodes: {}),
    "fruit3d": (FRUIT3D_LOG_COLUMNS,
                lambda episodes: {"mean_detection_rate": float(np.mean([ep.detection_rate for ep in episodes]))}),
}


def _checkpoint_payload(net, optimizer, scheduler, config, state) -> dict[str, Any]:
    return {"architecture": net.architecture, "model": net.state_dict(),
            "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
            "config": config.to_dict(), "algo": "ppo", **state}


def train_ppo(config: PPOConfig, run_dir: str | Path, resume: bool = False, progress: bool = True,
              max_rounds: int | None = None, workers: int = 1, ray_address: str | None = None) -> Path:
    """Train (or resume) a PPO run in ``run_dir``; returns the path of the last checkpoint.

    ``run_dir`` holds ``config.json``, ``log.csv``, ``last.pt`` (full state, rewritten
    atomically after every round) and ``snapshots/ep{episodes:06d}.pt`` (weights every
    ``snapshot_every`` episodes; the medium policy is picked from these). ``max_rounds``
    stops early (tests, time-boxed sessions); resuming continues exactly. ``workers`` > 1
    (or ``ray_address``) plays each round's rollouts in that many worker processes (or Ray
    tasks), kept alive for the whole run; the update stays in this process. Raises
    :class:`~offripp.io.FolderBusyError` while another process trains into ``run_dir``.
    """
    run = Path(run_dir)
    if resume and not (run / "last.pt").exists():
        raise ConfigError(f"{run}: nothing to resume (no last.pt)")
    if not resume:
        config.validate()  # before the folder is made
    with exclusive_folder(run, "trains into"):  # the checks below see no run that is still going
        return _train_ppo(config, run, resume, progress, max_rounds, workers, ray_address)


def _train_ppo(config: PPOConfig, run: Path, resume: bool, progress: bool, max_rounds: int | None, workers: int,
               ray_address: str | None) -> Path:
    last = run / "last.pt"
    if resume:
        config = PPOConfig.load(run / "config.json")
        config.validate()
    elif last.exists():
        raise ConfigError(f"{run} already holds a run; use --resume to continue it or choose another --out")
    if config.threads:
        torch.set_num_threads(config.threads)
    run.mkdir(parents=True, exist_ok=True)
    config.save(run / "config.json")

    torch.manual_seed(config.seed)
    device = torch.device(config.device)
    net = TASK_NETWORKS[config.task]()
    state = {"round": 0, "episodes": 0, "updates": 0, "wall_s": 0.0}
    if resume:
        payload = load_checkpoint(last, net.architecture)
        load_model_state(net, payload, last)
    elif config.init_from:
        load_model_state(net, load_checkpoint(config.init_from, net.architecture), config.init_from)
    net.to(device)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=config.lr_decay_every, gamma=config.lr_decay)
    if resume:
        optimizer.load_state_dict(payload["optimizer"])
        scheduler.load_state_dict(payload["scheduler"])
        state = {key: payload[key] for key in state}
    log_path = run / "log.csv"
    columns = log_columns(config.task)
    _truncate_log(log_path, state["round"], columns)

    total_rounds = math.ceil(config.total_episodes / config.episodes_per_round)
    bar = tqdm(total=total_rounds * config.episodes_per_round, initial=state["episodes"], desc="ppo",
               unit="ep", disable=not progress)
    rounds_done = 0
    pool = TaskPool(workers, ray_address) if workers != 1 or ray_address else None
    try:
        while state["round"] < total_rounds and (max_rounds is None or rounds_done < max_rounds):
            started = time.perf_counter()
            round_index = state["round"]
            episodes = rollout_round(net, config, round_index, pool)
            rollout_s = time.perf_counter() - started

            # Episode-level shuffle, then time order inside each episode (as the reference).
            _, torch_rng = round_generators(config.seed + 1_000_003, round_index)
            order = torch.randperm(len(episodes), generator=torch_rng).tolist()
            rows, advantages, returns = [], [], []
            scaled = episodes if config.reward_scale == 1.0 else [
                replace(ep, reward=ep.reward * config.reward_scale) for ep in episodes]
            per_episode = [advantages_and_returns(ep, config.gamma, config.gae_lambda) for ep in scaled]
            for e in order:
                rows.extend((e, t) for t in range(len(episodes[e])))
                advantages.append(per_episode[e][0])
                returns.append(per_episode[e][1])
            advantages_all, returns_all = torch.cat(advantages), torch.cat(returns)
            losses: list[dict[str, float]] = []
            update_started = time.perf_counter()
            for start in range(0, len(rows) - config.batch_size + 1, config.batch_size):
                chunk = rows[start:start + config.batch_size]
                x = batch_input(episodes, chunk).to(device)
                actions = torch.stack([episodes[e].action[t] for e, t in chunk]).to(device)
                behaviour = torch.stack([episodes[e].logp[t] for e, t in chunk]).to(device)
                losses.append(ppo_update(net, optimizer, config, x, actions, behaviour,
                                         advantages_all[start:start + config.batch_size].to(device),
                                         returns_all[start:start + config.batch_size].to(device), torch_rng))
                state["updates"] += 1
                scheduler.step()
            update_s = time.perf_counter() - update_started

            state["round"] += 1
            state["episodes"] += len(episodes)
            state["wall_s"] += time.perf_counter() - started
            detection = _TASK_LOGS[config.task][1](episodes)
            _append_log(log_path, columns, {
                "round": state["round"], "episodes": state["episodes"], "updates": state["updates"],
                "mean_final_cov_trace": float(np.mean([ep.final_cov_trace for ep in episodes])), **detection,
                "success_rate": float(np.mean([ep.success for ep in episodes])),
                "mean_return": float(np.mean([float(ep.reward.sum()) for ep in episodes])),
                "mean_length": float(np.mean([len(ep) for ep in episodes])),
                **{key: float(np.mean([l[key] for l in losses])) if losses else float("nan")
                   for key in ("policy_loss", "value_loss", "entropy", "approx_kl")},
                "lr": optimizer.param_groups[0]["lr"], "transitions": len(rows),
                "rollout_s": rollout_s, "update_s": update_s, "wall_s": state["wall_s"]})
            payload = _checkpoint_payload(net, optimizer, scheduler, config, state)
            if state["episodes"] % config.snapshot_every == 0:
                save_checkpoint({"architecture": net.architecture, "model": net.state_dict(),
                                 "config": config.to_dict(), "algo": "ppo", "episodes": state["episodes"],
                                 "wall_s": state["wall_s"]},
                                run / "snapshots" / f"ep{state['episodes']:06d}.pt")
            save_checkpoint(payload, last)
            bar.update(len(episodes))
            bar.set_postfix(trace=f"{np.mean([ep.final_cov_trace for ep in episodes]):.1f}",
                            **{"detected": f"{rate:.3f}" for rate in detection.values()})
            rounds_done += 1
    finally:
        bar.close()
        if pool is not None:
            pool.close()
    return last


def _append_log(path: Path, columns: list[str], row: dict[str, Any]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        if new:
            writer.writeheader()
        writer.writerow(row)
        handle.flush()


def _truncate_log(path: Path, rounds: int, columns: list[str]) -> None:
    """Drop log rows past the checkpointed round (written by a run killed before its
    checkpoint), so a resumed run's log has each round exactly once."""
    if not path.exists():
        return
    with path.open() as handle:
        rows = list(csv.DictReader(handle))
    kept = [row for row in rows if int(row["round"]) <= rounds]
    if len(kept) != len(rows):
        with path.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=columns)
            writer.writeheader()
            writer.writerows(kept)
