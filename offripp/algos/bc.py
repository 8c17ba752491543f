"""Behaviour cloning (paper Sec. V-C baseline): the CAtNIPP network trained by negative
log-likelihood of the dataset's actions only.

Whole episodes per batch, the LSTM state recomputed by the network from each episode's
start, masked slots excluded by the network's own mask. The result is a CAtNIPP checkpoint
of the config's task (``BCConfig.task``: architecture "catnipp-v1" for light, "catnipp3d-v1"
for fruit3d), so it deploys with ``catnipp:RUN/model.pt`` or ``bc:RUN``.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from offripp.algos.trainer import EpisodeSource, FitOptions, OfflineAlgorithm, Parallel, Progress, fit
from offripp.config import TASKS, ConfigBase, ConfigError
from offripp.data.sequences import ACTION_SOURCES
from offripp.nets import TASK_NETWORKS, CatnippNet
from offripp.nets.catnipp import LOGIT_CLIP, NetInput, select_rows
from offripp.nets.checkpoint import load_checkpoint, load_model_state
from offripp.io import checkpoint_file
from offripp.shipped import resolve_model_path
from offripp.nets.batch import SequenceBatch


SCORE_LOSSES = ("cross_entropy", "logit_mse", "good_set")


@dataclass
class BCConfig(ConfigBase):
    epochs: float = 1.0
    batch_transitions: int = 256
    lr: float = 1e-4
    grad_clip: float = 10.0
    seed: int = 0
    threads: int = 0
    device: str = "cpu"  # "cpu" or "cuda" (under torchrun: the GPU of LOCAL_RANK)
    # The dataset's task, which picks the network; config files written before it existed are light.
    task: str = "light"
    # What BC imitates: the executed moves ("action"), or a solver's labels where the data has
    # them ("solver": a labelled collection's solver_action, e.g. DAgger rounds; elsewhere the
    # executed move, which in a solver's own data is the solver's choice).
    actions: str = "action"
    # A CAtNIPP checkpoint of the task's architecture to start from (None: random weights), e.g.
    # a shipped expert or BC model fine-tuned on solver data, or the previous DAgger round's.
    init_from: str | None = None
    # Imitate a solver's per-slot scores instead of its single move, where the data has them
    # (solver_scores): cross-entropy against probabilities exp(-(q / q_min - 1) / T) over the
    # scored slots (offripp.data.sequences.score_targets). None: the hard labels only.
    score_temperature: float | None = None
    # Weight of a penalty on the square of each decision's mean pointer score over its allowed
    # slots (before the 10 tanh clip). A common offset of the scores does not change the policy
    # except through the clip, where it flattens every slot at once; where the targets disagree
    # with the network (its own states in a labelled round) the loss can fall fastest that way,
    # into the flat part of the tanh, where the policy is uniform and no longer learns.
    # 0: no penalty (the loss before this option existed).
    offset_penalty: float = 0.0
    # Decay d of an exponential moving average of the weights, updated after every step
    # (average <- d * average + (1 - d) * weights; 0: none, the model is the trained weights).
    # With d > 0 the average is the model: checkpoints' and snapshots' weights and what ships,
    # while the optimizer goes on training its own copy (kept in the checkpoint's training
    # state). Against noisy targets the trained weights' arg-max policy can change from one
    # update to the next; the average (about 1 / (1 - d) updates of memory) moves slowly.
    weight_average: float = 0.0
    # What the policy is fit to: "cross_entropy" (the NLL of the actions, or the cross-entropy
    # against the soft targets), or "logit_mse": the squared distance between the network's
    # clipped logits and the targets' log-probabilities relative to their best slot, floored
    # at -LOGIT_CLIP, both centred over the allowed slots (a move without a target probability
    # counts as the floor). Cross-entropy converges to the average of the targets, whose arg-max
    # is the slot most often near the best; the squared distance to their log-probabilities,
    # linear in the solver's relative scores down to the floor, converges to the slot with the
    # best mean (floored) score. "good_set": the NLL of the set of good moves, minus the log of
    # the policy's total probability over the slots whose target probability is at least
    # GOOD_SET_RATIO of the best one's (with soft targets at temperature T: whose route leaves
    # at most T relatively more Tr(P) than the best route; with hard labels, the label).
    # Both losses above cover every near-best move, so a solver with many near-ties teaches a
    # flat policy; this one is met by any policy that keeps its mass inside the set, so the
    # network may pick one good move and put a margin behind it (mode-seeking).
    score_loss: str = "cross_entropy"
    # Waypoint targets: 0 imitates the next move (a neighbour slot). N > 0 imitates where the
    # trajectory is N moves later: the network decides only at every N-th state (its LSTM
    # steps once per decision), and its pointer scores every node of the graph instead of the
    # neighbour slots (offripp.data.sequences.waypoint_sequence; the planner ``waypoint:RUN``
    # drives the shortest path to the node it points at, then decides again). The executed
    # trajectory is the teacher, so it needs actions "action" and no soft targets.
    waypoint_steps: int = 0

    def validate(self) -> None:
        if self.task not in TASKS:
            raise ConfigError(f"BCConfig.task must be one of {', '.join(TASKS)}, got {self.task!r}")
        if self.score_temperature is not None and not self.score_temperature > 0:
            raise ConfigError(f"BCConfig.score_temperature must be positive or null, got {self.score_temperature}")
        if not self.offset_penalty >= 0:
            raise ConfigError(f"BCConfig.offset_penalty must be >= 0, got {self.offset_penalty}")
        if not 0.0 <= self.weight_average < 1.0:
            raise ConfigError(f"BCConfig.weight_average must be in [0, 1), got {self.weight_average}")
        if self.score_loss not in SCORE_LOSSES:
            raise ConfigError(f"BCConfig.score_loss must be one of {', '.join(SCORE_LOSSES)}, got {self.score_loss!r}")
        if isinstance(self.waypoint_steps, bool) or int(self.waypoint_steps) != self.waypoint_steps \
                or self.waypoint_steps < 0:
            raise ConfigError(f"BCConfig.waypoint_steps must be a whole number >= 0, got {self.waypoint_steps!r}")
        if self.waypoint_steps and (self.actions != "action" or self.score_temperature is not None
                                    or self.score_loss != "cross_entropy" or self.task != "light"):
            raise ConfigError("BCConfig.waypoint_steps imitates the executed trajectory of a light dataset: it "
                              "needs actions \"action\", no score_temperature, score_loss \"cross_entropy\" "
                              "and task \"light\"")
        if self.actions not in ACTION_SOURCES:
            raise ConfigError(f"BCConfig.actions must be one of {', '.join(ACTION_SOURCES)}, got {self.actions!r}")
        if self.device not in ("cpu", "cuda"):
            raise ConfigError(f"BCConfig.device must be 'cpu' or 'cuda', got {self.device!r}")
        if self.epochs <= 0 or self.batch_transitions < 1 or self.lr <= 0:
            raise ConfigError("BCConfig.epochs, batch_transitions and lr must be positive")


BC_PRESETS: dict[str, BCConfig] = {
    "paper": BCConfig(),
    # Small datasets: the same step budget as OffRIPP's quick preset.
    "quick": BCConfig(epochs=3.0, batch_transitions=64, lr=3e-4),
}


def bc_preset(name: str) -> BCConfig:
    if name not in BC_PRESETS:
        raise ConfigError(f"unknown BC preset {name!r}; choose from {', '.join(BC_PRESETS)}")
    return BCConfig.from_dict(BC_PRESETS[name].to_dict())


def init_checkpoint(path: str | Path) -> Path:
    """The checkpoint file behind an ``init_from`` as a user names it: a file, a run folder
    (its ``model.pt``), or a shipped name (``models/...``, ``expert``)."""
    return checkpoint_file(resolve_model_path(str(path)))


# score_loss="good_set": a slot is in a decision's good set when its target probability is at
# least this fraction of the largest one's: at temperature T, a route within T (relative) of the
# best route's Tr(P) (score_targets' weight exp(-(q / q_min - 1) / T) >= e^-1).
GOOD_SET_RATIO = math.exp(-1.0)

# A pointer score beyond +-2 has tanh' < 0.071: its logit barely moves any more.
SATURATED_SCORE = 2.0


def logit_targets(target_probs: torch.Tensor, action_mask: torch.Tensor) -> torch.Tensor:
    """(N, k) the ``logit_mse`` targets of soft targets (or one-hots): per decision the log of
    each allowed slot's probability relative to the largest, floored at -LOGIT_CLIP (a slot
    with probability 0 takes the floor), centred over the allowed slots; 0 where not allowed."""
    floor = -LOGIT_CLIP
    relative = torch.log(target_probs.clamp_min(1e-30)) - torch.log(target_probs.amax(dim=1, keepdim=True).clamp_min(1e-30))
    relative = torch.where(target_probs > 0, relative, torch.full_like(relative, floor)).clamp_min(floor)
    allowed = action_mask.to(relative.dtype)
    mean = (relative * allowed).sum(dim=1, keepdim=True) / allowed.sum(dim=1, keepdim=True).clamp_min(1.0)
    return (relative - mean) * allowed


def waypoint_losses(net: CatnippNet, batch: SequenceBatch, normalizer: float | None = None,
                    offset_penalty: float = 0.0) -> dict[str, torch.Tensor]:
    """BC's terms for a batch of waypoint sequences (:func:`~offripp.data.sequences.waypoint_sequence`):
    decision t's target is the node of observation t + 1, and its policy the pointer's
    log-softmax over every valid node but the current one (each node's context-aware
    embedding against the decision embedding). ``nll``, ``offset`` and ``saturated`` as in
    :func:`bc_losses`, over those nodes, each summed and divided by the batch's decisions (or
    ``normalizer``); a decision whose target is its own node (the trajectory came back to it)
    adds 0."""
    x = batch.x
    out = net.trunk.forward_sequence(x, batch.steps, batch.encoded_rows, batch.encoded_index)
    current = x.current.view(-1, batch.steps)
    steps = torch.arange(batch.steps, device=current.device)
    following = torch.minimum(steps[None, :] + 1, batch.step_valid.sum(dim=1, keepdim=True))
    targets = torch.gather(current, 1, following).reshape(-1)
    valid = batch.step_valid.reshape(-1) & (targets != x.current)
    rows = valid.nonzero()[:, 0]
    chosen = select_rows(x, rows)
    scores = net.pointer.scores(out.decision[rows], net.trunk.node_embeddings(chosen))
    allowed = waypoint_mask(chosen)
    log_probs = net.pointer.log_probs(scores, allowed)
    taken = log_probs.gather(1, targets[rows, None])[:, 0]
    allowed_f = allowed.to(scores.dtype)
    count = allowed_f.sum(dim=1).clamp(min=1.0)
    offset = ((scores * allowed_f).sum(dim=1) / count) ** 2
    saturated = ((scores.detach().abs() > SATURATED_SCORE).to(scores.dtype) * allowed_f).sum(dim=1) / count
    # divided by every decision of the batch (the skipped ones count as 0), which is what the
    # fit loop's normalizer counts too: one batch or its micro-batches give the same loss
    total = float(normalizer) if normalizer is not None else batch.step_valid.sum().clamp(min=1).to(scores.dtype)
    terms = {"nll": -taken.sum() / total, "offset": offset.sum() / total, "saturated": saturated.sum() / total}
    terms["loss"] = terms["nll"] + offset_penalty * terms["offset"] if offset_penalty else terms["nll"]
    return terms


def waypoint_mask(x: NetInput) -> torch.Tensor:
    """(B, n) the nodes a waypoint decision may point at: every valid node but the current one."""
    n = x.node_features.shape[1]
    allowed = (x.node_valid.clone() if x.node_valid is not None
               else torch.ones(len(x.current), n, dtype=torch.bool, device=x.current.device))
    allowed[torch.arange(len(x.current)), x.current] = False
    return allowed


def bc_losses(net: CatnippNet, batch: SequenceBatch, normalizer: float | None = None,
              offset_penalty: float = 0.0, score_loss: str = "cross_entropy") -> dict[str, torch.Tensor]:
    """BC's terms over the batch's real decisions, each their mean or (given ``normalizer``,
    as data-parallel processes do, see :func:`~offripp.algos.trainer.rank_share`) their sum
    divided by it: ``nll``, the NLL of the dataset actions (with the batch's soft targets,
    ``target_probs`` from a solver's scores, their cross-entropy instead; the NLL of the
    one-hot targets equals the former); ``offset``, the square of each decision's mean pointer
    score over its allowed slots (:meth:`~offripp.nets.catnipp.PointerHead.scores`);
    ``saturated``, per decision the fraction of its allowed slots whose score lies beyond
    :data:`SATURATED_SCORE` (no gradient); ``loss`` = nll + ``offset_penalty`` * offset. With
    ``score_loss="logit_mse"`` there is also ``logit_mse``, per decision the mean over its allowed
    slots of the squared difference between the centred clipped logits and
    :func:`logit_targets`, and it replaces the nll in ``loss``. With ``score_loss="good_set"``
    there is ``good_set_nll``, minus the log of the policy's probability summed over the
    decision's good slots (:data:`GOOD_SET_RATIO`), which replaces the nll in ``loss``."""
    out = net.trunk.forward_sequence(batch.x, batch.steps, batch.encoded_rows, batch.encoded_index)
    mask = batch.x.action_mask
    scores = net.pointer.scores(out.decision, out.slots)
    log_probs = net.pointer.log_probs(scores, mask)
    valid = batch.step_valid.reshape(-1)
    if batch.target_probs is not None:
        targets = batch.target_probs.reshape(log_probs.shape)
        # masked slots have target 0 (their log-probability is the mask's large negative
        # logit, or -inf): their term is exactly 0, never -inf * 0 = nan
        terms = torch.where(targets > 0, targets * log_probs, torch.zeros_like(log_probs))
        taken = terms.sum(dim=1)[valid]
    else:
        taken = log_probs.gather(1, batch.actions.reshape(-1, 1))[:, 0][valid]
    allowed = mask[valid].to(scores.dtype)
    count = allowed.sum(dim=1).clamp(min=1.0)  # a decision has an allowed slot; padding rows are not valid
    real = scores[valid]
    offset = ((real * allowed).sum(dim=1) / count) ** 2
    saturated = ((real.detach().abs() > SATURATED_SCORE).to(scores.dtype) * allowed).sum(dim=1) / count
    reduce = (lambda x: x.mean()) if normalizer is None else (lambda x: x.sum() / normalizer)
    terms = {"nll": reduce(-taken), "offset": reduce(offset), "saturated": reduce(saturated)}
    fitted = terms["nll"]
    if score_loss == "logit_mse":
        targets = (batch.target_probs.reshape(log_probs.shape) if batch.target_probs is not None else
                   F.one_hot(batch.actions.reshape(-1), log_probs.shape[1]).to(log_probs.dtype))[valid]
        logits = LOGIT_CLIP * torch.tanh(real)
        centred = (logits - (logits * allowed).sum(dim=1, keepdim=True) / count[:, None]) * allowed
        terms["logit_mse"] = reduce(((centred - logit_targets(targets, mask[valid])) ** 2).sum(dim=1) / count)
        fitted = terms["logit_mse"]
    if score_loss == "good_set":
        targets = (batch.target_probs.reshape(log_probs.shape) if batch.target_probs is not None else
                   F.one_hot(batch.actions.reshape(-1), log_probs.shape[1]).to(log_probs.dtype))[valid]
        good = (targets > 0) & (targets >= GOOD_SET_RATIO * targets.amax(dim=1, keepdim=True))
        in_set = torch.logsumexp(torch.where(good, log_probs[valid], torch.full_like(targets, -math.inf)), dim=1)
        terms["good_set_nll"] = reduce(-in_set)
        fitted = terms["good_set_nll"]
    terms["loss"] = fitted + offset_penalty * terms["offset"] if offset_penalty else fitted
    return terms


def bc_loss(net: CatnippNet, batch: SequenceBatch, normalizer: float | None = None,
            offset_penalty: float = 0.0) -> torch.Tensor:
    """BC's training loss, :func:`bc_losses`' ``loss`` (without a penalty: the NLL)."""
    return bc_losses(net, batch, normalizer, offset_penalty)["loss"]


class _BCLoss(nn.Module):
    """:func:`bc_losses` as a module, so that DistributedDataParallel's hooks see it."""

    def __init__(self, net: CatnippNet, offset_penalty: float, score_loss: str = "cross_entropy",
                 waypoints: bool = False) -> None:
        super().__init__()
        self.net = net
        self.offset_penalty = offset_penalty
        self.score_loss = score_loss
        self.waypoints = waypoints

    def forward(self, batch: SequenceBatch, normalizer: float | None) -> dict[str, torch.Tensor]:
        if self.waypoints:
            return waypoint_losses(self.net, batch, normalizer, self.offset_penalty)
        return bc_losses(self.net, batch, normalizer, self.offset_penalty, self.score_loss)


class BC(OfflineAlgorithm):
    """BC for the shared fit loop (:func:`offripp.algos.trainer.fit`): the task's CAtNIPP
    network, Adam, one update = the config's ``score_loss`` (the NLL, ``logit_mse`` or ``good_set``) plus
    the optional offset penalty, gradient clipping, step (then, with ``weight_average`` d > 0,
    the average moves towards the new weights by 1 - d); the log has the NLL, the fraction of
    saturated pointer scores and, when fitted, ``logit_mse`` or ``good_set_nll``."""

    name = "bc"
    metrics = ("nll", "saturated")

    def build(self, parallel: Parallel) -> None:
        self.parallel = parallel
        if self.config.score_loss != "cross_entropy":  # the fitted loss, logged beside the NLL
            self.metrics = (*BC.metrics, {"logit_mse": "logit_mse", "good_set": "good_set_nll"}[self.config.score_loss])
        self.net = TASK_NETWORKS[self.config.task]()
        if self.config.init_from and not self.resuming:  # a resumed run loads its own weights
            path = init_checkpoint(self.config.init_from)
            load_model_state(self.net, load_checkpoint(path, self.net.architecture), path)
        self.net = self.net.to(parallel.device)
        self.loss = parallel.wrap(_BCLoss(self.net, self.config.offset_penalty, self.config.score_loss,
                                          waypoints=bool(self.config.waypoint_steps)))
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=self.config.lr)
        # the average starts at the starting weights (a resume then loads the checkpoint's)
        self.average = copy.deepcopy(self.net).requires_grad_(False) if self.config.weight_average else None

    def network(self) -> CatnippNet:
        """The model: the weight average where there is one, else the trained weights."""
        return self.average if self.average is not None else self.net

    @torch.no_grad()
    def _move_average(self) -> None:
        keep = self.config.weight_average
        for average, trained in zip(self.average.parameters(), self.net.parameters()):
            average.lerp_(trained, 1.0 - keep)
        for average, trained in zip(self.average.buffers(), self.net.buffers()):
            average.copy_(trained)

    def update(self, batches: list[SequenceBatch], normalizer: float | None, progress: Progress) -> dict[str, Any]:
        self.optimizer.zero_grad()
        totals: dict[str, torch.Tensor | float] = {name: 0.0 for name in self.metrics}
        for index, batch in enumerate(batches):  # micro-batches: their normalised losses add up
            with self.parallel.accumulate(self.loss, len(batches), index):
                terms = self.loss(batch, normalizer)
                terms["loss"].backward()
            totals = {name: value + terms[name].detach() for name, value in totals.items()}
        values = self.parallel.mean(totals)  # the whole batch's, before the step
        if not math.isfinite(values["nll"]):
            raise RuntimeError(f"BC loss became {values['nll']} at step {progress.step}")
        torch.nn.utils.clip_grad_norm_(self.net.parameters(), self.config.grad_clip)
        self.optimizer.step()
        if self.average is not None:
            self._move_average()
        return values

    def training_state(self) -> dict[str, Any]:
        state = {"optimizer": self.optimizer.state_dict()}
        if self.average is not None:  # the checkpoint's model is the average: keep the trained weights too
            state["trained_weights"] = self.net.state_dict()
        return state

    def load_training_state(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        if self.average is not None:
            self.net.load_state_dict(state["trained_weights"])


def train_bc(config: BCConfig, episodes_per_epoch: EpisodeSource, run_dir: str | Path, num_transitions: int,
             progress: bool = True, metadata: dict[str, Any] | None = None,
             options: FitOptions | None = None) -> Path:
    """Train BC for ``config.epochs`` passes with the shared fit loop (run folder
    ``config.json``, ``log.csv``, ``model.pt``; resumable checkpoints; DDP); returns the
    model path."""
    options = options or FitOptions(progress=progress)
    return fit(BC(config), episodes_per_epoch, run_dir, num_transitions, config.epochs, metadata, options)
