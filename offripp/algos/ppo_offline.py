"""CAtNIPP trained offline (paper Sec. V-C baseline): the online PPO update of
:mod:`offripp.algos.ppo`, run on a dataset's trajectories as if they were its own rollouts,
with no environment interaction.

Faithful on purpose (the paper uses it to show that naive offline RL fails): each batch of
whole episodes is treated like a PPO rollout batch. The network computes, without gradient,
its LSTM states (the pre-step (h, c) of every decision, which then enter the update as
fixed inputs, as in online PPO), its values V(s_t) and V(s_{t+1}); advantages are the
reference's one-step TD r + gamma V(s') - V(s), value targets the return-to-go; "old"
log-probabilities are the learner's own (the reference's choice), so the importance ratio
never sees the behaviour policy. Then the clipped PPO epochs of ``ppo_update``.

Both tasks: the network is the config's task's (``CatnippNet`` on light,
``Catnipp3DNet`` on fruit3d), and the update sees the rewards x ``reward_scale`` as online
PPO's does (the fruit3d preset's 0.01, without which its value loss saturates the pointer).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from offripp.algos.ppo import PPOConfig, ppo_update
from offripp.algos.trainer import EpisodeSource, FitOptions, OfflineAlgorithm, Parallel, Progress, fit
from offripp.config import ConfigError
from offripp.nets import TASK_NETWORKS, CatnippNet, NetInput
from offripp.nets.batch import SequenceBatch


def batch_as_rollout(net: CatnippNet, batch: SequenceBatch, gamma: float, reward_scale: float = 1.0):
    """(NetInput of the real decisions with pre-step LSTM states, actions, advantages, returns);
    the advantages and returns are of the rewards x ``reward_scale`` (as online PPO's update)."""
    x, steps = batch.x, batch.steps
    rewards = batch.rewards * reward_scale
    with torch.no_grad():
        out = net.trunk.forward_sequence(x, steps, batch.encoded_rows, batch.encoded_index)
        values = net.value(out.decision).view(-1, steps)
        hidden = out.hidden.view(-1, steps, out.hidden.shape[-1])
        cell = out.cell.view(-1, steps, out.cell.shape[-1])
        # the state *before* decision t is the state after decision t - 1 (zeros at t = 0)
        pre_hidden = torch.cat([torch.zeros_like(hidden[:, :1]), hidden[:, :-1]], dim=1).reshape(-1, hidden.shape[-1])
        pre_cell = torch.cat([torch.zeros_like(cell[:, :1]), cell[:, :-1]], dim=1).reshape(-1, cell.shape[-1])
    valid = batch.step_valid
    last = torch.arange(steps)[None, :] == (batch.lengths[:, None] - 1)
    next_values = torch.cat([values[:, 1:], values[:, -1:]], dim=1)
    next_values = torch.where(last & batch.terminated[:, None], torch.zeros_like(next_values), next_values)
    advantages = rewards + gamma * next_values - values
    returns = torch.zeros_like(values)
    running = torch.where(batch.terminated, torch.zeros(len(values)),
                          values.gather(1, batch.lengths[:, None].clamp(max=steps - 1))[:, 0])
    for t in range(steps - 1, -1, -1):
        running = torch.where(valid[:, t], rewards[:, t] + gamma * running, running)
        returns[:, t] = running
    rows = valid.reshape(-1)
    picked = NetInput(node_features=x.node_features[rows],
                      pos_encoding=None if x.pos_encoding is None else x.pos_encoding[rows],
                      budget_feature=x.budget_feature[rows], current=x.current[rows],
                      neighbor_slots=x.neighbor_slots[rows], action_mask=x.action_mask[rows],
                      hidden=pre_hidden[rows], cell=pre_cell[rows],
                      node_valid=None if x.node_valid is None else x.node_valid[rows])
    return picked, batch.actions.reshape(-1)[rows], advantages.reshape(-1)[rows], returns.reshape(-1)[rows]


class PPOOffline(OfflineAlgorithm):
    """Offline PPO for the shared fit loop (:func:`offripp.algos.trainer.fit`): each batch
    of whole episodes becomes a rollout (:func:`batch_as_rollout`) for ``ppo_update``'s
    clipped PPO epochs, then the learning-rate schedule steps. One process only: the
    minibatch passes of ``ppo_update`` are not split among processes."""

    name = "ppo-offline"
    counter_column = "update"
    metrics = ("policy_loss", "value_loss", "entropy")
    supports_ddp = False
    micro_batches = False  # ppo_update makes its own minibatch passes over the whole batch

    @property
    def batch_transitions(self) -> int:
        return int(self.config.batch_size)

    def build(self, parallel: Parallel) -> None:
        config = self.config
        if config.old_logp != "learner":
            # The batches carry no behaviour log-probabilities (zeros are passed below).
            raise ConfigError("ppo-offline needs PPOConfig.old_logp = 'learner' (the dataset batches carry no "
                              "behaviour log-probabilities)")
        self.net = TASK_NETWORKS[config.task]().to(parallel.device)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=config.lr)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, step_size=config.lr_decay_every,
                                                         gamma=config.lr_decay)
        self.generator = torch.Generator().manual_seed(config.seed)  # minibatch order

    def network(self) -> CatnippNet:
        return self.net

    def update(self, batches: list[SequenceBatch], normalizer: float | None, progress: Progress) -> dict[str, Any]:
        config = self.config
        (batch,) = batches
        x, actions, advantages, returns = batch_as_rollout(self.net, batch, config.gamma, config.reward_scale)
        losses = ppo_update(self.net, self.optimizer, config, x, actions, torch.zeros_like(advantages), advantages,
                            returns, self.generator)
        self.scheduler.step()
        return {name: losses[name] for name in self.metrics}

    def training_state(self) -> dict[str, Any]:
        return {"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "generator": self.generator.get_state()}

    def load_training_state(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.generator.set_state(state["generator"])


def train_ppo_offline(config: PPOConfig, episodes_per_epoch: EpisodeSource, run_dir: str | Path,
                      num_transitions: int, epochs: float = 1.0, progress: bool = True,
                      metadata: dict[str, Any] | None = None, options: FitOptions | None = None) -> Path:
    """PPO on dataset batches of about ``config.batch_size`` transitions for ``epochs`` passes
    over the data (``config.epochs`` are PPO epochs per batch), with the shared fit loop;
    returns the model path."""
    options = options or FitOptions(progress=progress)
    return fit(PPOOffline(config), episodes_per_epoch, run_dir, num_transitions, epochs, metadata, options)
