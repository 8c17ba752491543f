"""Turn environment observations into network input tensors (padding mixed graph sizes)."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from offripp.nets.catnipp import NetInput


def observations_to_input(observations: Sequence[dict[str, Any]], hidden: torch.Tensor, cell: torch.Tensor,
                          device: torch.device | str = "cpu") -> NetInput:
    """Batch a list of observation dicts with LSTM states.

    Light observations (``LightIntensityEnv``: 4 node features, ``pos_encoding``) and fruit3d
    ones (``Fruit3DEnv``: 6 node features, no ``pos_encoding``, so ``NetInput.pos_encoding``
    is None) alike; every observation brings its own neighbour table, of which the current
    node's row is taken, so per-step graphs (fruit3d) need nothing special. Graphs of
    different sizes are zero-padded to the largest; padded nodes are excluded from the
    encoder's attention through ``node_valid``.
    """
    sizes = [len(obs["node_features"]) for obs in observations]
    n = max(sizes)
    batch = len(observations)
    same = all(size == n for size in sizes)
    with_pos = "pos_encoding" in observations[0]
    if any(("pos_encoding" in obs) != with_pos for obs in observations):
        raise ValueError("cannot batch observations with and without 'pos_encoding'")
    pos_encoding = None
    if same:
        node_features = np.stack([obs["node_features"] for obs in observations])
        if with_pos:
            pos_encoding = np.stack([obs["pos_encoding"] for obs in observations])
        budget = np.stack([obs["budget_feature"] for obs in observations])
    else:
        node_features = np.zeros((batch, n, observations[0]["node_features"].shape[1]), np.float32)
        if with_pos:
            pos_encoding = np.zeros((batch, n, observations[0]["pos_encoding"].shape[1]), np.float32)
        budget = np.zeros((batch, n, 1), np.float32)
        for i, obs in enumerate(observations):
            size = sizes[i]
            node_features[i, :size] = obs["node_features"]
            if with_pos:
                pos_encoding[i, :size] = obs["pos_encoding"]
            budget[i, :size] = obs["budget_feature"]
    current = np.array([int(obs["current_node"]) for obs in observations], dtype=np.int64)
    slots = np.stack([obs["neighbors"][c] for obs, c in zip(observations, current)])
    mask = np.stack([obs["action_mask"] for obs in observations]) > 0
    valid = None
    if not same:
        valid = torch.as_tensor(np.arange(n)[None, :] < np.asarray(sizes)[:, None], device=device)
    return NetInput(
        node_features=torch.as_tensor(node_features, device=device),
        pos_encoding=None if pos_encoding is None else torch.as_tensor(pos_encoding, device=device),
        budget_feature=torch.as_tensor(budget, device=device),
        current=torch.as_tensor(current, device=device),
        neighbor_slots=torch.as_tensor(slots, device=device),
        action_mask=torch.as_tensor(mask, device=device),
        hidden=hidden.to(device), cell=cell.to(device), node_valid=valid)
