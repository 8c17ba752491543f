"""An exported network (:mod:`offripp.deploy.export`) as a planner on onnxruntime: numpy
and onnxruntime only, no torch (``pip install 'offripp[deploy]'``).

The decision rule is that of the planner the network came from: a policy network
(``catnipp:`` / ``bc:``) takes the arg-max slot (``mode="greedy"``) or samples from its
own seeded generator (``mode="sample"``); an OffRIPP network applies the BCQ rule (Eq. 5)
with the ``threshold`` and ``threshold_rule`` stored in the model, exactly as
:func:`offripp.algos.offripp.allowed_slots` and ``constrained_argmax`` do (tested equal).
Ties go to the first slot, as ``torch.argmax``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from offripp.planners.onnx import decision_feeds, onnx_session, zero_state

MODES = ("greedy", "sample")


def bcq_allowed(log_beta: np.ndarray, mask: np.ndarray, threshold: float, rule: str) -> np.ndarray:
    """(B, k) bool: feasible slots supported by pi_beta (Eq. 5), else pi_beta's arg-max."""
    beta = np.exp(log_beta) * mask
    if rule == "absolute":
        allowed = beta > np.float32(threshold)
    else:
        allowed = beta > np.float32(threshold) * beta.max(axis=-1, keepdims=True)
    allowed &= mask
    fallback = np.zeros_like(allowed)
    fallback[np.arange(len(beta)), beta.argmax(axis=-1)] = True
    fallback &= mask
    none = ~allowed.any(axis=-1, keepdims=True)
    return np.where(none, fallback, allowed)


class OnnxPlanner:
    """A light-task :class:`~offripp.planners.base.Planner` running an ONNX decision graph.

    Args:
        path: the ``.onnx`` file written by ``offripp export``.
        mode: ``"greedy"`` or ``"sample"`` (policy networks; OffRIPP always uses its rule).
        seed: seeds sampling (reseeded on every ``reset``).
        threads: onnxruntime intra-op threads (default 1: a robot's planner shares its CPU).
    """

    uses_pos_encoding = True

    def __init__(self, path: str | Path, mode: str = "greedy", seed: int = 0, threads: int = 1) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.path = Path(path)
        self.session = onnx_session(self.path, threads)
        meta = self.session.get_modelmeta().custom_metadata_map
        self.kind = meta.get("offripp_kind")
        if self.kind == "waypoint":
            raise ValueError(f"{self.path}: a waypoint network (it points at nodes, not neighbour slots); "
                             f"play it as waypoint:{self.path}")
        if self.kind not in ("policy", "offripp"):
            raise ValueError(f"{self.path}: not an offripp export (no offripp_kind metadata); "
                             "write it with `offripp export`")
        self.metadata = dict(meta)
        # Models exported before the rename store the threshold as "tau".
        self.threshold = float(meta.get("threshold", meta.get("tau", "0.3")))
        self.rule = meta.get("threshold_rule", "relative")
        self.mode = mode
        self.seed = int(seed)
        self.output_names = [o.name for o in self.session.get_outputs()]
        self.name = f"onnx:{self.path}"
        self.last: dict[str, np.ndarray] = {}
        self.reset({})

    def reset(self, obs: dict[str, Any], env: Any = None) -> None:
        self.hidden, self.cell = zero_state(self.session)
        self.rng = np.random.default_rng(self.seed)

    def forward(self, obs: dict[str, Any]) -> dict[str, np.ndarray]:
        """Run one decision on ``obs`` with the carried LSTM state (not advanced)."""
        feeds = decision_feeds(obs, self.hidden, self.cell)
        return dict(zip(self.output_names, self.session.run(None, feeds)))

    def act(self, obs: dict[str, Any]) -> int:
        out = self.forward(obs)
        self.hidden, self.cell = out["hidden_out"], out["cell_out"]
        self.last = out
        log_probs = out["log_probs"]
        if self.kind == "offripp":
            allowed = bcq_allowed(log_probs, (np.asarray(obs["action_mask"]) > 0)[None], self.threshold, self.rule)
            return int(np.argmax(np.where(allowed, out["q"], -np.inf)[0]))
        if self.mode == "greedy":
            return int(np.argmax(log_probs[0]))
        probs = np.exp(log_probs[0].astype(np.float64))
        return int(self.rng.choice(len(probs), p=probs / probs.sum()))


__all__ = ["MODES", "OnnxPlanner", "bcq_allowed"]
