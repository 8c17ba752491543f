"""OffRIPP: batch-constrained Q-learning on the CAtNIPP network (paper Sec. III-B).

Reads top to bottom: config, the TD target, the losses, the update (:class:`OffRIPP`: what
the shared fit loop of :mod:`offripp.algos.trainer` runs, with checkpoints, resume, logging
and DDP). The network (shared trunk + behaviour pointer head + Q head) and the threshold
rule of Eq. 5 (:func:`~offripp.nets.offripp.allowed_slots`, ``constrained_argmax``) are in
:mod:`offripp.nets.offripp`, because the planner that deploys the result
(:class:`offripp.planners.offripp.OffRIPPPlanner`) and the ONNX export act with them too.

* Behaviour policy approximator pi_beta(a|s): the CAtNIPP pointer head on the shared trunk,
  trained by negative log-likelihood on the dataset's actions (masked slots excluded), and
  pre-trained alone for the first ``pretrain_fraction`` of the training transitions (or
  exactly ``pretrain_steps`` gradient steps when set) before policy learning.
* Q(s, a) over the k neighbour slots: a small MLP head on the same trunk (the two modules
  share everything but their final layers).
* Policy (Eq. 5): pi(s) = argmax over {a : allowed(a, s)} of Q(s, a), where with
  ``threshold_rule="absolute"`` (the paper's Eq. 5 as written) allowed means
  pi_beta(a|s) > tau, and with ``"relative"`` (discrete BCQ of Fujimoto et al.)
  pi_beta(a|s) / max_a' pi_beta(a'|s) > tau, where tau is ``OffRIPPConfig.threshold`` (the
  paper's symbol; the field was called ``tau`` before, and saved configs with that key still
  load). Under both rules tau -> 0 admits every slot the
  behaviour model gives any mass (greedy Q-learning) and tau -> 1 admits only the
  behaviour's most likely slot (imitation): the reverse of what the paper's prose says.
  Masked slots are never allowed; if no slot passes, the arg-max of pi_beta is taken.
* TD target (Eq. 6): c * r + gamma * max over allowed a' of Q_target(s', a'), 0 after the
  terminal step, where c is ``OffRIPPConfig.reward_scale`` (default 1: the rewards as logged);
  the constraint uses the online pi_beta at s'. Q_target is a copy of the network refreshed
  every ``target_update_every`` gradient steps. Option ``target_action="online"``: double
  Q-learning as discrete BCQ (the online Q picks a', Q_target values it).
* LSTM state: computed by our own network over each episode from its start
  (``CatnippTrunk.forward_sequence``), never taken from the behaviour policy; training
  batches are whole episodes.
* Tasks: ``OffRIPPConfig.task`` "light" trains ``OffRIPPNet`` on the light trunk,
  "fruit3d" ``OffRIPP3DNet`` on the fruit3d trunk (6 node features, no destination,
  no positional encoding, 80 slots); the loss, the rule and the loop are the same.
* Data-parallel training: launched by ``torchrun`` (``WORLD_SIZE`` > 1), every process
  takes a disjoint share of each batch's episodes and DistributedDataParallel averages the
  gradients; the losses are normalised by the whole batch's transition count, so the
  result is that of one process up to floating-point reduction order (see
  :func:`offripp.algos.trainer.fit`).

Choices the paper leaves open, all in :class:`OffRIPPConfig`: discount (default 1, as the
reference, on finite episodes), Huber or squared TD loss, the reward's scale (default: as
logged), whether TD gradients reach the trunk (default yes; the quick preset: no), the
relative weight of the two losses, and which network picks the next action in the TD target (Eq. 6 as written, or double Q).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from offripp.algos.trainer import EpisodeSource, FitOptions, OfflineAlgorithm, Parallel, Progress, fit
from offripp.config import TASKS, ConfigBase, ConfigError
from offripp.nets.batch import SequenceBatch
from offripp.nets.offripp import OFFRIPP_NETWORKS, OffRIPPNet, allowed_slots, constrained_argmax


# ----------------------------------------------------------------------------- config
@dataclass
class OffRIPPConfig(ConfigBase):
    """OffRIPP training (defaults: the paper's Adam, ~256-transition batches, target update
    every 100 steps, one epoch).

    ``reward_scale``: the TD target (Eq. 6) uses the logged rewards x this (the dataset, the
    logs and the evaluations keep the env's rewards). A fruit3d episode earns 0.02-0.13 per
    step and about -135 at its terminal step (the missed fruit voxels), so with unscaled
    targets the Huber loss (delta 1) is an L1 loss on almost every target; x 0.01 brings
    them to the order of 1, as ``PPOConfig.reward_scale`` does for online PPO. With
    ``gamma`` 1 a constant scale multiplies every Q value by the same positive factor, so
    the arg-max (the policy of Eq. 5) is the same; only the loss's shape changes. The
    default is 1.0 on both tasks (and every config saved before the field existed loads as
    1.0): on the quick fruit3d datasets, 3 seeds, held-out instances, 0.01 scored 0.9-6.0
    points of detection rate below 1.0 in all 9 cells (docs/fruit3d.md, "OffRIPP reward
    scale, measured"); whether it helps where Q can fit its targets (paper scale, longer
    training) is not measured.
    """

    RENAMED_KEYS = {"tau": "threshold"}
    # Saved configs without the key were trained on the rewards as logged (light and fruit3d).
    LEGACY_VALUES: ClassVar[dict[str, Any]] = {"reward_scale": 1.0}

    epochs: float = 1.0
    batch_transitions: int = 256  # episodes are added to a batch until it holds this many
    lr: float = 1e-4
    pretrain_fraction: float = 0.1  # share of the training transitions spent on pi_beta alone
    pretrain_steps: int | None = None  # exact number of pre-training steps (overrides the fraction)
    target_update_every: int = 100
    threshold: float = 0.3  # tau of Eq. 5, the BCQ threshold (saved configs before the rename: "tau")
    threshold_rule: str = "relative"  # "absolute" (Eq. 5 as written) or "relative" (discrete BCQ)
    gamma: float = 1.0
    # TD targets use the rewards x this (the data keep the env's); saved configs without
    # the key load as 1.0.
    reward_scale: float = 1.0
    td_loss: str = "huber"  # "huber" or "mse"
    bc_weight: float = 1.0
    td_through_trunk: bool = True
    # Which network picks a' in the TD target: "target" (Eq. 6 as written: max of the target
    # Q over the allowed slots) or "online" (double Q-learning, as discrete BCQ: the online Q
    # picks the allowed a', the target network values it; less overestimation).
    target_action: str = "target"
    grad_clip: float = 10.0
    seed: int = 0
    threads: int = 0
    device: str = "cpu"  # "cpu" or "cuda" (under torchrun: the GPU of LOCAL_RANK)
    # The dataset's task, which picks the network; config files written before it existed are light.
    task: str = "light"

    def validate(self) -> None:
        if self.task not in TASKS:
            raise ConfigError(f"OffRIPPConfig.task must be one of {', '.join(TASKS)}, got {self.task!r}")
        if self.device not in ("cpu", "cuda"):
            raise ConfigError(f"OffRIPPConfig.device must be 'cpu' or 'cuda', got {self.device!r}")
        if not 0.0 < self.threshold < 1.0:
            raise ConfigError(f"OffRIPPConfig.threshold must lie in (0, 1), got {self.threshold}")
        if self.threshold_rule not in ("absolute", "relative"):
            raise ConfigError("OffRIPPConfig.threshold_rule must be 'absolute' or 'relative'")
        if self.target_action not in ("target", "online"):
            raise ConfigError("OffRIPPConfig.target_action must be 'target' (Eq. 6) or 'online' (double Q)")
        if self.td_loss not in ("huber", "mse"):
            raise ConfigError("OffRIPPConfig.td_loss must be 'huber' or 'mse'")
        if not (math.isfinite(self.reward_scale) and self.reward_scale > 0):
            raise ConfigError(f"OffRIPPConfig.reward_scale must be a positive number, got {self.reward_scale}")
        if not 0.0 <= self.pretrain_fraction < 1.0:
            raise ConfigError("OffRIPPConfig.pretrain_fraction must lie in [0, 1)")
        if self.epochs <= 0 or self.batch_transitions < 1 or self.target_update_every < 1:
            raise ConfigError("OffRIPPConfig.epochs, batch_transitions and target_update_every must be positive")


OFFRIPP_PRESETS: dict[str, OffRIPPConfig] = {
    "paper": OffRIPPConfig(),
    # Datasets of a few hundred episodes: one epoch of 256-transition batches is ~40 gradient
    # steps, too few for the TD targets to move (the target network would be refreshed once).
    # Smaller batches, a higher learning rate and a faster target refresh give ~450 steps and
    # ~20 target refreshes in the same compute. TD gradients stop at the Q head: on 300-episode
    # datasets the TD error through the shared trunk made some seeds unlearn pi_beta (3 seeds
    # each, on held-out instances: greedy data 40 / 24 / 33 against 61 / 54 / 53 at B = 6/8/10,
    # medium data a tie; README, "OffRIPP variants"). The threshold is Eq. 5 as written
    # (absolute, tau = 0.05): against the relative rule at 0.3, on held-out instances with 3
    # seeds, greedy data 32 / 19 / 15 against 40 / 24 / 33, medium 30 / 14 / 9 against
    # 32 / 15 / 10, expert 25 / 12 / 7.4 against 24 / 11 / 7.0 (README, "tau sweep").
    "quick": OffRIPPConfig(epochs=3.0, batch_transitions=64, lr=3e-4, target_update_every=20,
                           td_through_trunk=False, threshold=0.05, threshold_rule="absolute"),
}


def offripp_preset(name: str, task: str = "light") -> OffRIPPConfig:
    """A fresh copy of the named preset ("paper" or "quick") with its ``task`` set."""
    if name not in OFFRIPP_PRESETS:
        raise ConfigError(f"unknown OffRIPP preset {name!r}; choose from {', '.join(OFFRIPP_PRESETS)}")
    if task not in TASKS:
        raise ConfigError(f"unknown task {task!r}; choose from {', '.join(TASKS)}")
    return OffRIPPConfig.from_dict({**OFFRIPP_PRESETS[name].to_dict(), "task": task})


# ----------------------------------------------------------------------------- TD target
def td_targets(rewards: torch.Tensor, next_q_target: torch.Tensor, next_allowed: torch.Tensor,
               last_step: torch.Tensor, terminated: torch.Tensor, gamma: float,
               next_q_online: torch.Tensor | None = None, reward_scale: float = 1.0) -> torch.Tensor:
    """reward_scale * r_t + gamma * max_{allowed a'} Q_target(s_{t+1}, a') (Eq. 6); no
    bootstrap after a terminal step. ``last_step`` (N,) marks each episode's final decision,
    ``terminated`` (N,) whether that episode ended at the destination (a truncated one
    bootstraps). ``rewards`` are the logged ones (OffRIPPConfig.reward_scale scales them here).
    With ``next_q_online`` (double Q), a' = argmax over the allowed slots of the online Q
    instead, valued by Q_target."""
    if next_q_online is None:
        best_next = next_q_target.masked_fill(~next_allowed, float("-inf")).max(dim=-1).values
    else:
        picked = constrained_argmax(next_q_online, next_allowed)
        best_next = next_q_target.gather(1, picked[:, None])[:, 0]
        best_next = best_next.masked_fill(~next_allowed.any(dim=-1), float("-inf"))
    best_next = torch.where(torch.isfinite(best_next), best_next, torch.zeros_like(best_next))
    no_bootstrap = last_step & terminated
    scaled = rewards if reward_scale == 1.0 else rewards * reward_scale
    return scaled + gamma * torch.where(no_bootstrap, torch.zeros_like(best_next), best_next)


# ----------------------------------------------------------------------------- update
def offripp_losses(net: OffRIPPNet, target: OffRIPPNet, config: OffRIPPConfig, batch: SequenceBatch,
                   policy_learning: bool, normalizer: float | None = None) -> dict[str, torch.Tensor]:
    """Behaviour NLL and TD loss on a batch of whole episodes.

    ``normalizer`` None: every loss (and ``q_mean``) is the plain mean over the batch's real
    decisions. A number: their sums over the batch's real decisions divided by it.
    Data-parallel training passes (real decisions of the whole batch) / (world size), so that
    the average DDP takes of the processes' gradients is the gradient of the whole batch's
    mean; ``math.inf`` gives zero losses that still reach every parameter a real batch's
    losses reach (a process with no episode of its own in a batch).
    """
    def reduce(values: torch.Tensor) -> torch.Tensor:
        return values.mean() if normalizer is None else values.sum() / normalizer

    x, steps = batch.x, batch.steps
    out = net.trunk.forward_sequence(x, steps, batch.encoded_rows, batch.encoded_index)
    log_beta, q = net.heads(out.decision, out.slots, x.action_mask, detach_q=not config.td_through_trunk)
    valid = batch.step_valid.reshape(-1)
    actions = batch.actions.reshape(-1)
    nll = reduce(-log_beta.gather(1, actions[:, None])[:, 0][valid])
    losses = {"nll": nll}
    if not policy_learning:
        losses["loss"] = config.bc_weight * nll
        return losses
    with torch.no_grad():
        target_out = target.trunk.forward_sequence(x, steps, batch.encoded_rows, batch.encoded_index)
        # Only the target's Q is used (the constraint at s' is the online pi_beta's).
        q_target = target.q_values(target_out.decision, target_out.slots, x.action_mask)
        allowed = allowed_slots(log_beta.detach(), x.action_mask, config.threshold, config.threshold_rule)
        # s_{t+1} of row (b, t) is row (b, t + 1); the padding repeats s_T, so the shift is safe.
        next_index = torch.arange(len(valid), device=valid.device).view(-1, steps)
        next_index = torch.cat([next_index[:, 1:], next_index[:, -1:]], dim=1).reshape(-1)
        last_step = (torch.arange(steps, device=valid.device)[None, :] == (batch.lengths[:, None] - 1)).reshape(-1)
        terminated = batch.terminated[:, None].expand(-1, steps).reshape(-1)
        next_q_online = q.detach()[next_index] if config.target_action == "online" else None
        targets = td_targets(batch.rewards.reshape(-1), q_target[next_index], allowed[next_index],
                             last_step, terminated, config.gamma, next_q_online, config.reward_scale)
    q_taken = q.gather(1, actions[:, None])[:, 0]
    error = q_taken[valid] - targets[valid]
    if config.td_loss == "huber":
        td = reduce(F.smooth_l1_loss(error, torch.zeros_like(error), reduction="none"))
    else:
        td = reduce(error ** 2)
    losses.update(td=td, q_mean=reduce(q_taken[valid].detach()), loss=td + config.bc_weight * nll)
    return losses


class OffRIPPLoss(nn.Module):
    """The loss computation as a module: ``forward(batch, policy_learning, normalizer=None)``
    returns :func:`offripp_losses` of the online network ``net`` against the frozen
    ``target``, so that DistributedDataParallel's forward and backward hooks see it."""

    def __init__(self, net: OffRIPPNet, target: OffRIPPNet, config: OffRIPPConfig) -> None:
        super().__init__()
        self.net = net
        self.target = target
        self.config = config

    def forward(self, batch: SequenceBatch, policy_learning: bool,
                normalizer: float | None = None) -> dict[str, torch.Tensor]:
        return offripp_losses(self.net, self.target, self.config, batch, policy_learning, normalizer)


class OffRIPP(OfflineAlgorithm):
    """OffRIPP for the shared fit loop (:func:`offripp.algos.trainer.fit`): the network and
    its target copy, Adam, and one update = pre-training (NLL) or policy learning (NLL + TD),
    gradient clipping, and the target refresh every ``target_update_every`` updates."""

    name = "offripp"
    metrics = ("phase", "nll", "td", "q_mean")

    def build(self, parallel: Parallel) -> None:
        config = self.config
        self.parallel = parallel
        self.net = OFFRIPP_NETWORKS[config.task]().to(parallel.device)
        self.target = copy.deepcopy(self.net)
        for p in self.target.parameters():
            p.requires_grad_(False)
        self.loss = parallel.wrap(OffRIPPLoss(self.net, self.target, config))
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=config.lr)

    def network(self) -> OffRIPPNet:
        return self.net

    def update(self, batches: list[SequenceBatch], normalizer: float | None, progress: Progress) -> dict[str, Any]:
        config = self.config
        policy_learning = (progress.step >= config.pretrain_steps if config.pretrain_steps is not None
                           else progress.seen >= config.pretrain_fraction * progress.budget)
        self.optimizer.zero_grad()
        totals: dict[str, torch.Tensor | float] = {}
        for index, batch in enumerate(batches):  # micro-batches: their normalised losses add up
            with self.parallel.accumulate(self.loss, len(batches), index):
                losses = self.loss(batch, policy_learning, normalizer)
                losses["loss"].backward()
            for name in ("loss", "nll", "td", "q_mean"):
                totals[name] = totals.get(name, 0.0) + losses.get(name, torch.tensor(math.nan)).detach()
        # The whole batch's values (all processes), before the step: every process raises together.
        stats = self.parallel.mean(totals)
        if not math.isfinite(stats["loss"]):
            raise RuntimeError(f"OffRIPP loss became {stats['loss']} at step {progress.step}")
        torch.nn.utils.clip_grad_norm_(self.net.parameters(), config.grad_clip)
        self.optimizer.step()
        if (progress.step + 1) % config.target_update_every == 0:
            self.target.load_state_dict(self.net.state_dict())
        return {"phase": "policy" if policy_learning else "pretrain", "nll": stats["nll"], "td": stats["td"],
                "q_mean": stats["q_mean"]}

    def training_state(self) -> dict[str, Any]:
        return {"optimizer": self.optimizer.state_dict(),
                "target": {name: value.detach().cpu() for name, value in self.target.state_dict().items()}}

    def load_training_state(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.target.load_state_dict(state["target"])


# ----------------------------------------------------------------------------- training
LOG_COLUMNS = ["step", "epoch", *OffRIPP.metrics, "transitions", "wall_s"]


def train_offripp(config: OffRIPPConfig, episodes_per_epoch: EpisodeSource, run_dir: str | Path,
                  num_transitions: int, progress: bool = True, metadata: dict[str, Any] | None = None,
                  options: FitOptions | None = None) -> Path:
    """Train OffRIPP for ``config.epochs`` passes over ``num_transitions`` transitions of
    ``episodes_per_epoch(epoch) -> iterable of EpisodeSequence`` with the shared fit loop
    (:func:`offripp.algos.trainer.fit`: run folder ``config.json``, ``log.csv``,
    ``model.pt``; periodic resumable checkpoints; DDP under ``torchrun``; a killed run
    continues when trained again into the same ``run_dir``). Returns the model path.
    ``progress`` is the progress bar (``options.progress`` when ``options`` is given)."""
    options = options or FitOptions(progress=progress)
    return fit(OffRIPP(config), episodes_per_epoch, run_dir, num_transitions, config.epochs, metadata, options)
