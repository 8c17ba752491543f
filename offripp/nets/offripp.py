"""The OffRIPP network and its action rule (paper Sec. III-B, Eq. 5).

:class:`OffRIPPNet` is the CAtNIPP trunk shared by two heads: the behaviour pointer head
pi_beta(a|s) and a Q head over the same k neighbour slots (:class:`OffRIPP3DNet`: the same
on the fruit3d trunk). :func:`allowed_slots` and :func:`constrained_argmax` are the
batch-constrained policy: the arg-max of Q over the slots pi_beta supports. They live here,
beside the network, because three layers act with them: the training loss
(:mod:`offripp.algos.offripp`, for the TD target's next action), the planner
(:mod:`offripp.planners.offripp`) and the ONNX export (:mod:`offripp.deploy.export`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from offripp.nets.catnipp import TASK_NETWORKS, CatnippTrunk, NetInput, PointerHead, QHead
from offripp.nets.checkpoint import load_checkpoint, load_model_state


# ----------------------------------------------------------------------------- network
class OffRIPPNet(nn.Module):
    """Shared CAtNIPP trunk + behaviour pointer head (pi_beta) + Q head (the light task;
    :class:`OffRIPP3DNet` is the fruit3d variant)."""

    architecture = "offripp-v1"
    task = "light"

    def __init__(self, dim: int = 128) -> None:
        super().__init__()
        # The trunk of the task's CAtNIPP network (light: the defaults, so the parameters and
        # their seeded initial values are those of every earlier OffRIPP checkpoint).
        network = TASK_NETWORKS[self.task]
        self.trunk = CatnippTrunk(dim, node_dim=network.node_dim, destination=network.destination,
                                  pos_encoding=network.uses_pos_encoding)
        self.behaviour = PointerHead(dim)
        self.q = QHead(dim)

    def heads(self, decision: torch.Tensor, slots: torch.Tensor, mask: torch.Tensor,
              detach_q: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(log pi_beta (N, k), Q (N, k)); masked slots of Q are -inf."""
        log_beta = self.behaviour(decision, slots, mask)
        if detach_q:
            decision, slots = decision.detach(), slots.detach()
        return log_beta, self.q_values(decision, slots, mask)

    def q_values(self, decision: torch.Tensor, slots: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Q (N, k); masked slots are -inf."""
        return self.q(decision, slots).masked_fill(~mask, float("-inf"))

    def forward(self, x: NetInput):
        out = self.trunk(x)
        log_beta, q = self.heads(out.decision, out.slots, x.action_mask)
        return log_beta, q, out

    def initial_state(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        zeros = torch.zeros(batch, self.trunk.dim)
        return zeros, zeros.clone()


class OffRIPP3DNet(OffRIPPNet):
    """OffRIPP on the fruit3d trunk (that of :class:`~offripp.nets.Catnipp3DNet`)."""

    architecture = "offripp3d-v1"
    task = "fruit3d"


# One OffRIPP network class per task and per checkpoint architecture name.
OFFRIPP_NETWORKS: dict[str, type[OffRIPPNet]] = {net.task: net for net in (OffRIPPNet, OffRIPP3DNet)}
OFFRIPP_ARCHITECTURES: dict[str, type[OffRIPPNet]] = {net.architecture: net for net in (OffRIPPNet, OffRIPP3DNet)}


# ----------------------------------------------------------------------------- the rule
def allowed_slots(log_beta: torch.Tensor, mask: torch.Tensor, threshold: float, rule: str) -> torch.Tensor:
    """Slots the policy may pick: feasible and supported by pi_beta (Eq. 5); if none passes
    the threshold, the arg-max of pi_beta alone (fallback).

    ``rule`` "absolute" (Eq. 5 as written): pi_beta(a|s) > threshold; "relative" (discrete
    BCQ): pi_beta(a|s) / max_a' pi_beta(a'|s) > threshold."""
    beta = log_beta.exp() * mask
    if rule == "absolute":
        allowed = beta > threshold
    else:
        allowed = beta > threshold * beta.max(dim=-1, keepdim=True).values
    allowed &= mask
    fallback = F.one_hot(beta.argmax(dim=-1), beta.shape[-1]).bool() & mask
    none = ~allowed.any(dim=-1, keepdim=True)
    return torch.where(none, fallback, allowed)


def constrained_argmax(q: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """argmax_a Q(s, a) over allowed slots (Eq. 5)."""
    return q.masked_fill(~allowed, float("-inf")).argmax(dim=-1)


def load_offripp(path: str | Path) -> tuple[OffRIPPNet, dict[str, Any], Path]:
    """The OffRIPP network of a run folder (its ``model.pt``) or checkpoint file, in eval
    mode, with the checkpoint's payload and the file read; CheckpointError naming the file
    if it is no OffRIPP checkpoint or its weights do not fit."""
    path = Path(path)
    if path.is_dir():
        path = path / "model.pt"
    payload = load_checkpoint(path, tuple(OFFRIPP_ARCHITECTURES))
    net = OFFRIPP_ARCHITECTURES[payload["architecture"]]()
    load_model_state(net, payload, path)
    net.eval()
    return net, payload, path
