"""The OffRIPP planner: a trained OffRIPP run acting by Eq. 5 (arg-max of Q over the slots
the behaviour model supports), as ``offripp:RUN`` in method specs."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import torch

from offripp.nets import TASK_NETWORKS, observations_to_input
from offripp.nets.checkpoint import CheckpointError, training_finished
from offripp.nets.offripp import allowed_slots, constrained_argmax, load_offripp


class OffRIPPPlanner:
    """Acts by Eq. 5 with a trained OffRIPP network: argmax of Q over pi_beta-supported slots.

    The checkpoint's architecture says its task (light or fruit3d); given ``task``, a
    network of the other task is refused (CheckpointError naming the file)."""

    def __init__(self, path: str | Path, threshold: float | None = None, threshold_rule: str | None = None,
                 task: str | None = None, tau: float | None = None) -> None:
        self.net, payload, path = load_offripp(path)
        if task is not None and self.net.task != task:
            raise CheckpointError(f"{path}: holds a {self.net.task} OffRIPP network ({self.net.architecture}), "
                                  f"which cannot play the {task} task")
        if not training_finished(payload) and not payload.get("snapshot"):
            warnings.warn(f"{path} is the epoch checkpoint of an unfinished training ({payload.get('transitions')} "
                          "transitions seen); it is not the trained model", UserWarning, stacklevel=2)
        # Read by the light evaluation to build its env with or without the encoding.
        self.uses_pos_encoding = TASK_NETWORKS[self.net.task].uses_pos_encoding
        trained = payload.get("config", {})
        if threshold is None:
            threshold = tau  # the option's name before it was renamed (``offripp:path=RUN,tau=0.2``)
        # The trained config's threshold; checkpoints written before the rename call it "tau".
        self.threshold = float(threshold if threshold is not None
                               else trained.get("threshold", trained.get("tau", 0.3)))
        self.rule = threshold_rule or trained.get("threshold_rule", "relative")
        self.name = f"offripp:{path}"

    def reset(self, obs: dict[str, Any], env: Any = None) -> None:
        self.hidden, self.cell = self.net.initial_state(1)

    @torch.no_grad()
    def act(self, obs: dict[str, Any]) -> int:
        x = observations_to_input([obs], self.hidden, self.cell)
        log_beta, q, out = self.net(x)
        self.hidden, self.cell = out.hidden, out.cell
        allowed = allowed_slots(log_beta, x.action_mask, self.threshold, self.rule)
        return int(constrained_argmax(q, allowed)[0])
