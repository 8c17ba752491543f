"""OffRIPP: batch-constrained Q-learning on the CAtNIPP network (paper Sec. III-B).

Reads top to bottom: config, network (shared trunk + behaviour pointer head + Q head), the
threshold rule, the TD target, the losses and update, the training loop, and the planner
that deploys the result.

* Behaviour policy approximator pi_beta(a|s): the CAtNIPP pointer head on the shared trunk,
  trained by negative log-likelihood on the dataset's actions (masked slots excluded), and
  pre-trained alone for ``pretrain_steps`` gradient steps before policy learning.
* Q(s, a) over the k neighbour slots: a small MLP head on the same trunk (the two modules
  share everything but their final layers).
* Policy (Eq. 5): pi(s) = argmax over {a : allowed(a, s)} of Q(s, a), where with
  ``threshold_rule="absolute"`` (the paper's Eq. 5 as written) allowed means
  pi_beta(a|s) > tau, and with ``"relative"`` (discrete BCQ of Fujimoto et al.)
  pi_beta(a|s) / max_a' pi_beta(a'|s) > tau. Under both rules tau -> 0 admits every slot the
  behaviour model gives any mass (greedy Q-learning) and tau -> 1 admits only the
  behaviour's most likely slot (imitation): the reverse of what the paper's prose says.
  Masked slots are never allowed; if no slot passes, the arg-max of pi_beta is taken.
* TD target (Eq. 6): r + gamma * max over allowed a' of Q_target(s', a'), 0 after the
  terminal step; the constraint uses the online pi_beta at s'. Q_target is a copy of the
  network refreshed every ``target_update_every`` gradient steps.
* LSTM state: computed by our own network over each episode from its start
  (``CatnippTrunk.forward_sequence``), never taken from the behaviour policy; training
  batches are whole episodes.

Choices the paper leaves open, all in :class:`OffRIPPConfig`: discount (default 1, as the
reference, on finite episodes), Huber or squared TD loss, reward as logged, whether TD
gradients reach the trunk (default yes), the relative weight of the two losses.
"""

from __future__ import annotations

import copy
import csv
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm.auto import tqdm

from offripp.config import ConfigBase, ConfigError
from offripp.data.sequences import EpisodeSequence, SequenceBatch, make_sequence_batch
from offripp.nets import CatnippTrunk, NetInput, PointerHead, QHead, observations_to_input
from offripp.nets.checkpoint import load_checkpoint, load_model_state, save_checkpoint


# ----------------------------------------------------------------------------- config
@dataclass
class OffRIPPConfig(ConfigBase):
    """OffRIPP training (defaults: the paper's Adam, ~256-transition batches, target update
    every 100 steps, one epoch)."""

    epochs: float = 1.0
    batch_transitions: int = 256  # episodes are added to a batch until it holds this many
    lr: float = 1e-4
    pretrain_steps: int = 200  # behaviour-model-only steps before policy learning
    target_update_every: int = 100
    tau: float = 0.3
    threshold_rule: str = "relative"  # "absolute" (Eq. 5 as written) or "relative" (discrete BCQ)
    gamma: float = 1.0
    td_loss: str = "huber"  # "huber" or "mse"
    bc_weight: float = 1.0
    td_through_trunk: bool = True
    grad_clip: float = 10.0
    seed: int = 0
    threads: int = 0

    def validate(self) -> None:
        if not 0.0 < self.tau < 1.0:
            raise ConfigError(f"OffRIPPConfig.tau must lie in (0, 1), got {self.tau}")
        if self.threshold_rule not in ("absolute", "relative"):
            raise ConfigError("OffRIPPConfig.threshold_rule must be 'absolute' or 'relative'")
        if self.td_loss not in ("huber", "mse"):
            raise ConfigError("OffRIPPConfig.td_loss must be 'huber' or 'mse'")
        if self.epochs <= 0 or self.batch_transitions < 1 or self.target_update_every < 1:
            raise ConfigError("OffRIPPConfig.epochs, batch_transitions and target_update_every must be positive")


# ----------------------------------------------------------------------------- network
class OffRIPPNet(nn.Module):
    """Shared CAtNIPP trunk + behaviour pointer head (pi_beta) + Q head."""

    architecture = "offripp-v1"

    def __init__(self, dim: int = 128) -> None:
        super().__init__()
        self.trunk = CatnippTrunk(dim)
        self.behaviour = PointerHead(dim)
        self.q = QHead(dim)

    def heads(self, decision: torch.Tensor, slots: torch.Tensor, mask: torch.Tensor,
              detach_q: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(log pi_beta (N, k), Q (N, k)); masked slots of Q are -inf."""
        log_beta = self.behaviour(decision, slots, mask)
        if detach_q:
            decision, slots = decision.detach(), slots.detach()
        q = self.q(decision, slots).masked_fill(~mask, float("-inf"))
        return log_beta, q

    def forward(self, x: NetInput):
        out = self.trunk(x)
        log_beta, q = self.heads(out.decision, out.slots, x.action_mask)
        return log_beta, q, out

    def initial_state(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        zeros = torch.zeros(batch, self.trunk.dim)
        return zeros, zeros.clone()


# ----------------------------------------------------------------------------- the rule
def allowed_slots(log_beta: torch.Tensor, mask: torch.Tensor, tau: float, rule: str) -> torch.Tensor:
    """Slots the policy may pick: feasible and supported by pi_beta (Eq. 5); if none passes
    the threshold, the arg-max of pi_beta alone (fallback)."""
    beta = log_beta.exp() * mask
    if rule == "absolute":
        allowed = beta > tau
    else:
        allowed = beta > tau * beta.max(dim=-1, keepdim=True).values
    allowed &= mask
    fallback = F.one_hot(beta.argmax(dim=-1), beta.shape[-1]).bool() & mask
    none = ~allowed.any(dim=-1, keepdim=True)
    return torch.where(none, fallback, allowed)


def constrained_argmax(q: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """argmax_a Q(s, a) over allowed slots (Eq. 5)."""
    return q.masked_fill(~allowed, float("-inf")).argmax(dim=-1)


def td_targets(rewards: torch.Tensor, next_q_target: torch.Tensor, next_allowed: torch.Tensor,
               last_step: torch.Tensor, terminated: torch.Tensor, gamma: float) -> torch.Tensor:
    """r_t + gamma * max_{allowed a'} Q_target(s_{t+1}, a') (Eq. 6); no bootstrap after a
    terminal step. ``last_step`` (N,) marks each episode's final decision, ``terminated``
    (N,) whether that episode ended at the destination (a truncated one bootstraps)."""
    best_next = next_q_target.masked_fill(~next_allowed, float("-inf")).max(dim=-1).values
    best_next = torch.where(torch.isfinite(best_next), best_next, torch.zeros_like(best_next))
    no_bootstrap = last_step & terminated
    return rewards + gamma * torch.where(no_bootstrap, torch.zeros_like(best_next), best_next)


# ----------------------------------------------------------------------------- update
def offripp_losses(net: OffRIPPNet, target: OffRIPPNet, config: OffRIPPConfig, batch: SequenceBatch,
                   policy_learning: bool) -> dict[str, torch.Tensor]:
    """Behaviour NLL and TD loss on a batch of whole episodes."""
    x, steps = batch.x, batch.steps
    out = net.trunk.forward_sequence(x, steps)
    log_beta, q = net.heads(out.decision, out.slots, x.action_mask, detach_q=not config.td_through_trunk)
    valid = batch.step_valid.reshape(-1)
    actions = batch.actions.reshape(-1)
    nll = -log_beta.gather(1, actions[:, None])[:, 0][valid].mean()
    losses = {"nll": nll}
    if not policy_learning:
        losses["loss"] = config.bc_weight * nll
        return losses
    with torch.no_grad():
        target_out = target.trunk.forward_sequence(x, steps)
        _, q_target = target.heads(target_out.decision, target_out.slots, x.action_mask)
        allowed = allowed_slots(log_beta.detach(), x.action_mask, config.tau, config.threshold_rule)
        # s_{t+1} of row (b, t) is row (b, t + 1); the padding repeats s_T, so the shift is safe.
        next_index = torch.arange(len(valid)).view(-1, steps)
        next_index = torch.cat([next_index[:, 1:], next_index[:, -1:]], dim=1).reshape(-1)
        last_step = (torch.arange(steps)[None, :] == (batch.lengths[:, None] - 1)).reshape(-1)
        terminated = batch.terminated[:, None].expand(-1, steps).reshape(-1)
        targets = td_targets(batch.rewards.reshape(-1), q_target[next_index], allowed[next_index],
                             last_step, terminated, config.gamma)
    q_taken = q.gather(1, actions[:, None])[:, 0]
    error = q_taken[valid] - targets[valid]
    td = F.smooth_l1_loss(error, torch.zeros_like(error)) if config.td_loss == "huber" else (error ** 2).mean()
    losses.update(td=td, q_mean=q_taken[valid].mean().detach(), loss=td + config.bc_weight * nll)
    return losses


# ----------------------------------------------------------------------------- training
LOG_COLUMNS = ["step", "epoch", "phase", "nll", "td", "q_mean", "transitions", "wall_s"]


def episode_batches(episodes: Iterable[EpisodeSequence], batch_transitions: int) -> Iterator[SequenceBatch]:
    """Group episodes into batches of about ``batch_transitions`` decisions."""
    pending: list[EpisodeSequence] = []
    count = 0
    for episode in episodes:
        pending.append(episode)
        count += len(episode.actions)
        if count >= batch_transitions:
            yield make_sequence_batch(pending)
            pending, count = [], 0
    if pending:
        yield make_sequence_batch(pending)


def train_offripp(config: OffRIPPConfig, episodes_per_epoch: "callable", run_dir: str | Path,
                  num_transitions: int, progress: bool = True, metadata: dict[str, Any] | None = None) -> Path:
    """Train OffRIPP from ``episodes_per_epoch(epoch) -> iterable of EpisodeSequence``.

    Writes ``run_dir/config.json``, ``log.csv`` and ``model.pt`` (atomically, at the end and
    after every epoch). ``num_transitions`` (dataset size) drives the progress bar and the
    fractional-epoch budget.
    """
    config.validate()
    if config.threads:
        torch.set_num_threads(config.threads)
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    config.save(run / "config.json")
    torch.manual_seed(config.seed)
    net = OffRIPPNet()
    target = copy.deepcopy(net)
    for p in target.parameters():
        p.requires_grad_(False)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
    budget = int(math.ceil(config.epochs * num_transitions))
    seen = step = 0
    started = time.perf_counter()
    log_path = run / "log.csv"
    with log_path.open("w", newline="") as handle:
        csv.DictWriter(handle, fieldnames=LOG_COLUMNS).writeheader()
    bar = tqdm(total=budget, desc="offripp", unit="tr", disable=not progress)
    epoch = 0
    try:
        while seen < budget:
            for batch in episode_batches(episodes_per_epoch(epoch), config.batch_transitions):
                policy_learning = step >= config.pretrain_steps
                losses = offripp_losses(net, target, config, batch, policy_learning)
                if not torch.isfinite(losses["loss"]):
                    raise RuntimeError(f"OffRIPP loss became {losses['loss'].item()} at step {step}")
                optimizer.zero_grad()
                losses["loss"].backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
                optimizer.step()
                step += 1
                if step % config.target_update_every == 0:
                    target.load_state_dict(net.state_dict())
                seen += batch.num_transitions
                bar.update(batch.num_transitions)
                _log(log_path, {"step": step, "epoch": epoch, "phase": "policy" if policy_learning else "pretrain",
                                "nll": losses["nll"].item(), "td": losses.get("td", torch.tensor(float("nan"))).item(),
                                "q_mean": losses.get("q_mean", torch.tensor(float("nan"))).item(),
                                "transitions": seen, "wall_s": time.perf_counter() - started})
                if seen >= budget:
                    break
            epoch += 1
            _save(net, config, run, step, seen, time.perf_counter() - started, metadata)
    finally:
        bar.close()
    return _save(net, config, run, step, seen, time.perf_counter() - started, metadata)


def _log(path: Path, row: dict[str, Any]) -> None:
    with path.open("a", newline="") as handle:
        csv.DictWriter(handle, fieldnames=LOG_COLUMNS).writerow(row)


def _save(net: OffRIPPNet, config: OffRIPPConfig, run: Path, step: int, seen: int, wall: float,
          metadata: dict[str, Any] | None) -> Path:
    return save_checkpoint({"architecture": OffRIPPNet.architecture, "model": net.state_dict(), "algo": "offripp",
                            "config": config.to_dict(), "steps": step, "transitions": seen, "wall_s": wall,
                            "dataset": metadata or {}}, run / "model.pt")


# ----------------------------------------------------------------------------- deploy
class OffRIPPPlanner:
    """Acts by Eq. 5 with a trained OffRIPP network: argmax of Q over pi_beta-supported slots."""

    uses_pos_encoding = True

    def __init__(self, path: str | Path, tau: float | None = None, threshold_rule: str | None = None) -> None:
        path = Path(path)
        if path.is_dir():
            path = path / "model.pt"
        payload = load_checkpoint(path, OffRIPPNet.architecture)
        self.net = OffRIPPNet()
        load_model_state(self.net, payload, path)
        self.net.eval()
        trained = payload.get("config", {})
        self.tau = float(tau if tau is not None else trained.get("tau", 0.3))
        self.rule = threshold_rule or trained.get("threshold_rule", "relative")
        self.name = f"offripp:{path}"

    def reset(self, obs: dict[str, Any], env: Any = None) -> None:
        self.hidden, self.cell = self.net.initial_state(1)

    @torch.no_grad()
    def act(self, obs: dict[str, Any]) -> int:
        x = observations_to_input([obs], self.hidden, self.cell)
        log_beta, q, out = self.net(x)
        self.hidden, self.cell = out.hidden, out.cell
        allowed = allowed_slots(log_beta, x.action_mask, self.tau, self.rule)
        return int(constrained_argmax(q, allowed)[0])
