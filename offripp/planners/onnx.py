"""What every planner running an exported network on onnxruntime shares: opening the
session and feeding it one observation. numpy only, no torch (``pip install 'offripp[deploy]'``);
onnxruntime itself is imported when a model is opened.

The inputs are those of ``offripp export``'s decision graphs (:mod:`offripp.deploy.export`):
the observation's node features, positional encoding and budget feature, the current node,
its neighbour row and action mask, and the LSTM state before the decision.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def onnx_session(path: str | Path, threads: int = 1) -> Any:
    """An onnxruntime CPU session of the model at ``path`` with ``threads`` intra-op threads
    (default 1: a robot's planner shares its CPU) and every graph optimisation on."""
    import onnxruntime as ort  # the optional deploy dependency, needed only when a model opens

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ONNX model not found: {path}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def zero_state(session: Any) -> tuple[np.ndarray, np.ndarray]:
    """The LSTM state (hidden, cell) at an episode's start, as wide as the model's ``cell`` input."""
    width = int(next(node for node in session.get_inputs() if node.name == "cell").shape[-1])
    return np.zeros((1, width), np.float32), np.zeros((1, width), np.float32)


def decision_feeds(obs: dict[str, Any], hidden: np.ndarray, cell: np.ndarray) -> dict[str, np.ndarray]:
    """The inputs of one decision at batch 1: ``obs`` (a light observation) and the LSTM state."""
    current = int(obs["current_node"])
    return {
        "node_features": np.asarray(obs["node_features"], np.float32)[None],
        "pos_encoding": np.asarray(obs["pos_encoding"], np.float32)[None],
        "budget_feature": np.asarray(obs["budget_feature"], np.float32)[None],
        "current": np.array([current], np.int64),
        "neighbor_slots": np.asarray(obs["neighbors"], np.int64)[current][None],
        "action_mask": (np.asarray(obs["action_mask"]) > 0)[None],
        "hidden": hidden, "cell": cell,
    }


__all__ = ["decision_feeds", "onnx_session", "zero_state"]
