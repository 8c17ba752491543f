"""Export a trained light-task network's per-decision forward pass to ONNX (needs torch).

One ONNX graph = one decision at batch 1 (the batch axis and the node count are dynamic):

Inputs (names as in :class:`~offripp.nets.NetInput`): ``node_features`` (B, n, 4) float32,
``pos_encoding`` (B, n, 32) float32, ``budget_feature`` (B, n, 1) float32, ``current`` (B,)
int64, ``neighbor_slots`` (B, k) int64 (the current node's neighbour row), ``action_mask``
(B, k) bool, ``hidden`` and ``cell`` (B, 128) float32: the LSTM state before the decision.

Outputs: a CAtNIPP policy (``catnipp:`` checkpoints and ``bc:`` runs) gives ``log_probs``
(B, k) and ``value`` (B,); an OffRIPP run gives ``log_probs`` (the behaviour model
pi_beta) and ``q`` (B, k; -inf at masked slots); a BC run trained with waypoint targets
(``waypoint:`` runs) gives ``node_scores`` (B, n), the pointer's score of every node
(:class:`WaypointGraph`). All end with ``hidden_out`` and ``cell_out``, the LSTM state
after the decision.

Metadata (``metadata_props``): ``offripp_kind`` ("policy", "offripp" or "waypoint"),
``architecture``, ``source`` and ``source_sha256`` of the checkpoint, and for OffRIPP the
deployed rule's ``threshold`` and ``threshold_rule``.
:class:`~offripp.deploy.onnx_runtime.OnnxPlanner` reads them (policy and OffRIPP), as does
:class:`~offripp.planners.waypoint.OnnxWaypointNetwork` (waypoint).
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from offripp.deploy.onnx_runtime import OnnxPlanner
from offripp.envs.light import Instance, LightIntensityEnv, evaluation_seed
from offripp.io import checkpoint_file, sha256_file
from offripp.nets import ARCHITECTURES, MultiHeadAttention, NetInput, observations_to_input
from offripp.nets.checkpoint import CheckpointError, load_checkpoint
from offripp.nets.offripp import OFFRIPP_ARCHITECTURES, allowed_slots, constrained_argmax
from offripp.planners.base import play_episode
from offripp.planners.catnipp import TorchWaypointNetwork, load_catnipp
from offripp.planners.offripp import OffRIPPPlanner
from offripp.planners.waypoint import OnnxWaypointNetwork, WaypointPlanner

INPUT_NAMES = ["node_features", "pos_encoding", "budget_feature", "current", "neighbor_slots", "action_mask",
               "hidden", "cell"]
OPSET = 18


class MatmulAttention(nn.Module):
    """The same attention as a :class:`~offripp.nets.MultiHeadAttention` (its weights, the
    plain softmax path's masking), written as one (D, 3 H d) projection matmul and
    reshapes instead of per-head einsums: onnxruntime runs Einsum ~4x slower than the
    equivalent MatMul. Export only; the parity tests check the decisions are the same."""

    def __init__(self, attention: MultiHeadAttention) -> None:
        super().__init__()
        heads, dim, head_dim = attention.heads, attention.dim, attention.head_dim
        self.heads, self.head_dim = heads, head_dim
        with torch.no_grad():
            # (H, D, d) -> (D, H d): column block h is head h's projection.
            def flat(weight: torch.Tensor) -> torch.Tensor:
                return weight.permute(1, 0, 2).reshape(dim, heads * head_dim).contiguous()

            self.register_buffer("w_query", flat(attention.w_query))
            self.register_buffer("w_key_value", torch.cat([flat(attention.w_key), flat(attention.w_value)], dim=1))
            self.register_buffer("w_out", attention.w_out.reshape(heads * head_dim, dim).contiguous())

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        batch, length, _ = x.shape
        return x.reshape(batch, length, self.heads, self.head_dim).transpose(1, 2)

    def forward(self, query: torch.Tensor, memory: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        q = self._split(query @ self.w_query)
        k, v = (memory @ self.w_key_value).chunk(2, dim=-1)
        k, v = self._split(k), self._split(v)
        scores = torch.matmul(q, k.transpose(-1, -2)) / math.sqrt(self.head_dim)
        if key_mask is not None:
            mask = key_mask[:, None, None, :] if key_mask.dim() == 2 else key_mask[:, None, :, :]
            scores = scores.masked_fill(~mask, float("-inf"))
            weights = torch.nan_to_num(torch.softmax(scores, dim=-1), nan=0.0).masked_fill(~mask, 0.0)
        else:
            weights = torch.softmax(scores, dim=-1)
        attended = torch.matmul(weights, v).transpose(1, 2)  # (B, L, H, d)
        return attended.reshape(attended.shape[0], attended.shape[1], -1) @ self.w_out


def with_matmul_attention(net: nn.Module) -> nn.Module:
    """``net`` with every MultiHeadAttention replaced by its :class:`MatmulAttention` (in place)."""
    for parent in list(net.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, MultiHeadAttention):
                setattr(parent, name, MatmulAttention(child))
    return net


class DecisionGraph(nn.Module):
    """The network's decision as a function of plain tensors (what ONNX exports).

    It runs the network's own forward, whose trunk computes the encoder past its keys and
    values only for the 2 + k nodes a decision reads (``CatnippTrunk.rows_needed``, at 402
    nodes about 6x fewer FLOPs than all nodes). ``rows_needed=False`` switches the wrapped
    network's trunk to the all-nodes path (the same function up to float32 rounding), which
    the benchmark counts as the network's cost.
    """

    def __init__(self, net: nn.Module, kind: str, rows_needed: bool = True) -> None:
        super().__init__()
        self.net = net
        self.kind = kind
        net.trunk.rows_needed = rows_needed

    def forward(self, node_features: torch.Tensor, pos_encoding: torch.Tensor, budget_feature: torch.Tensor,
                current: torch.Tensor, neighbor_slots: torch.Tensor, action_mask: torch.Tensor,
                hidden: torch.Tensor, cell: torch.Tensor) -> tuple[torch.Tensor, ...]:
        x = NetInput(node_features, pos_encoding, budget_feature, current, neighbor_slots, action_mask, hidden, cell)
        log_probs, second, out = self.net(x)
        return log_probs, second, out.hidden, out.cell


class WaypointGraph(nn.Module):
    """A waypoint network's decision (``BCConfig.waypoint_steps``) as a function of plain
    tensors: the pointer's scores of every node (the encoder over all nodes, the network as
    specified) and the LSTM state after it. The waypoint planner masks the nodes it cannot
    reach; in PyTorch it computes only the reachable ones' rows, the same function up to
    float32 rounding."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, node_features: torch.Tensor, pos_encoding: torch.Tensor, budget_feature: torch.Tensor,
                current: torch.Tensor, neighbor_slots: torch.Tensor, action_mask: torch.Tensor,
                hidden: torch.Tensor, cell: torch.Tensor) -> tuple[torch.Tensor, ...]:
        x = NetInput(node_features, pos_encoding, budget_feature, current, neighbor_slots, action_mask, hidden, cell)
        trunk, pointer = self.net.trunk, self.net.pointer
        nodes = trunk.node_embeddings(x)
        rows = trunk.decision_rows(x)
        out = trunk.decide_from_rows(x, torch.gather(nodes, 1, rows[:, :, None].expand(-1, -1, nodes.shape[-1])))
        # PointerHead.scores, (q W_q) . (E_j W_k) / sqrt(D), as E_j . (W_k (q W_q)) / sqrt(D):
        # one matrix-vector product over the nodes instead of projecting every node's key.
        query = (out.decision @ pointer.w_query) @ pointer.w_key.T
        scores = torch.matmul(nodes, query[:, :, None])[:, :, 0] / math.sqrt(query.shape[-1])
        return scores, out.hidden, out.cell


def load_for_export(path: str | Path) -> tuple[nn.Module, str, dict[str, str]]:
    """(network, kind, metadata) of a light checkpoint or run: "offripp" for an OffRIPP run,
    "waypoint" for a BC run trained with waypoint targets, "policy" for a CAtNIPP checkpoint
    or another BC run. fruit3d networks are refused (the deploy API plans the light task)."""
    file = checkpoint_file(path)
    payload = load_checkpoint(file, tuple(ARCHITECTURES) + tuple(OFFRIPP_ARCHITECTURES))
    architecture = payload["architecture"]
    metadata = {"architecture": architecture, "source": str(path), "source_sha256": sha256_file(file)}
    if architecture in OFFRIPP_ARCHITECTURES:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an unfinished run still exports; the planner warned at training
            planner = OffRIPPPlanner(file, task="light")
        metadata.update(threshold=repr(planner.threshold), threshold_rule=planner.rule)
        return planner.net, "offripp", metadata
    if (payload.get("config") or {}).get("waypoint_steps"):
        return load_catnipp(file, task="light", waypoints=True), "waypoint", metadata
    return load_catnipp(file, task="light"), "policy", metadata


def example_inputs(num_nodes: int = 402, k: int = 20, dim: int = 128, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """A valid decision input at batch 1 (random features, a random neighbour row)."""
    generator = torch.Generator().manual_seed(seed)
    mask = torch.ones(1, k, dtype=torch.bool)
    mask[0, 0] = False
    return (torch.rand(1, num_nodes, 4, generator=generator), torch.rand(1, num_nodes, 32, generator=generator) - 0.5,
            torch.rand(1, num_nodes, 1, generator=generator), torch.tensor([1]),
            torch.randint(0, num_nodes, (1, k), generator=generator), mask,
            torch.zeros(1, dim), torch.zeros(1, dim))


def export_onnx(path: str | Path, out: str | Path) -> Path:
    """Write the per-decision network of checkpoint or run ``path`` to ``out`` (ONNX)."""
    import onnx  # the export needs the onnx package; running the model needs only onnxruntime

    net, kind, metadata = load_for_export(path)
    dynamic = {"node_features": {0: "batch", 1: "nodes"}, "pos_encoding": {0: "batch", 1: "nodes"},
               "budget_feature": {0: "batch", 1: "nodes"}, "current": {0: "batch"},
               "neighbor_slots": {0: "batch"}, "action_mask": {0: "batch"}, "hidden": {0: "batch"},
               "cell": {0: "batch"}}
    if kind == "waypoint":
        graph: nn.Module = WaypointGraph(with_matmul_attention(net)).eval()
        output_names = ["node_scores", "hidden_out", "cell_out"]
        dynamic["node_scores"] = {0: "batch", 1: "nodes"}
    else:
        graph = DecisionGraph(with_matmul_attention(net), kind).eval()
        output_names = ["log_probs", "q" if kind == "offripp" else "value", "hidden_out", "cell_out"]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's tracer warnings are about Python control flow we do not have
        torch.onnx.export(graph, example_inputs(), str(out), input_names=INPUT_NAMES, output_names=output_names,
                          dynamic_axes=dynamic, opset_version=OPSET, dynamo=False)
    model = onnx.load(str(out))
    for key, value in {"offripp_kind": kind, **metadata, "outputs": json.dumps(output_names)}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    onnx.save(model, str(out))
    return out


def check_export(path: str | Path, onnx_path: str | Path, episodes: int = 1, budget: float = 8.0,
                 num_nodes: int = 400) -> dict[str, float]:
    """Play ``episodes`` evaluation episodes with the PyTorch network of ``path`` and feed
    every observation to the ONNX model too (each with its own carried LSTM state).

    Returns the decision count, how many actions differ (0 for a faithful export) and the
    largest differences: ``max_rel_log_prob`` over allowed slots with probability above
    1e-6, relative to max(1, |log p|); ``max_rel_second`` likewise for Q (OffRIPP) or the
    value (policy networks). A waypoint network plays with the waypoint planner and reports
    ``max_rel_score`` over the scored nodes instead (:func:`_check_waypoint_export`)."""
    net, kind, _ = load_for_export(path)
    if kind == "waypoint":
        return _check_waypoint_export(path, onnx_path, episodes, budget, num_nodes)
    net.eval()
    onnx_planner = OnnxPlanner(onnx_path)
    second_name = "q" if kind == "offripp" else "value"
    stats = {"decisions": 0, "different_actions": 0, "max_rel_log_prob": 0.0, "max_rel_second": 0.0}
    for episode in range(episodes):
        env, obs = _protocol_env(episode, budget, num_nodes)
        hidden, cell = net.initial_state(1)
        onnx_planner.reset(obs)
        done = False
        while not done:
            x = observations_to_input([obs], hidden, cell)
            with torch.no_grad():
                log_probs, second, out = net(x)
            hidden, cell = out.hidden, out.cell
            if kind == "offripp":
                action = int(constrained_argmax(second, allowed_slots(log_probs, x.action_mask, onnx_planner.threshold,
                                                                       onnx_planner.rule))[0])
            else:
                action = int(torch.argmax(log_probs[0]))
            onnx_action = onnx_planner.act(obs)
            reference, exported = log_probs.numpy()[0], onnx_planner.last["log_probs"][0]
            keep = x.action_mask.numpy()[0] & (np.exp(reference) > 1e-6)
            scale = np.maximum(1.0, np.abs(reference[keep]))
            stats["max_rel_log_prob"] = max(stats["max_rel_log_prob"],
                                            float(np.max(np.abs(exported[keep] - reference[keep]) / scale, initial=0)))
            ref2, exp2 = second.numpy()[0], onnx_planner.last[second_name][0]
            if kind == "offripp":
                allowed = x.action_mask.numpy()[0]
                ref2, exp2 = ref2[allowed], exp2[allowed]
            diff2 = np.abs(np.asarray(exp2) - np.asarray(ref2)) / np.maximum(1.0, np.abs(ref2))
            stats["max_rel_second"] = max(stats["max_rel_second"], float(np.max(diff2, initial=0)))
            stats["decisions"] += 1
            stats["different_actions"] += int(action != onnx_action)
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    return stats


class _BothWaypointNetworks:
    """The PyTorch network driving, the ONNX one fed every observation beside it (its own
    carried LSTM state); records how far their scores and choices differ."""

    def __init__(self, reference: TorchWaypointNetwork, exported: OnnxWaypointNetwork) -> None:
        self.reference, self.exported = reference, exported
        self.uses_pos_encoding = reference.uses_pos_encoding
        self.stats = {"decisions": 0, "different_actions": 0, "max_rel_score": 0.0}

    def initial_state(self) -> tuple[Any, Any]:
        return self.reference.initial_state(), self.exported.initial_state()

    def decide(self, obs: dict[str, Any], state: tuple[Any, Any], candidates: np.ndarray) -> tuple[np.ndarray, Any]:
        scores, reference_state = self.reference.decide(obs, state[0], candidates)
        exported, exported_state = self.exported.decide(obs, state[1], candidates)
        self.stats["decisions"] += 1
        if len(candidates):
            scale = np.maximum(1.0, np.abs(scores))
            self.stats["max_rel_score"] = max(self.stats["max_rel_score"],
                                              float(np.max(np.abs(exported - scores) / scale)))
            self.stats["different_actions"] += int(np.argmax(exported) != np.argmax(scores))
        return scores, (reference_state, exported_state)


def _check_waypoint_export(path: str | Path, onnx_path: str | Path, episodes: int, budget: float,
                           num_nodes: int) -> dict[str, float]:
    """:func:`check_export` of a waypoint network: the waypoint planner in PyTorch plays the
    protocol's episodes; returns its decisions, how many the ONNX model would have chosen
    differently, and the largest score difference relative to max(1, |score|)."""
    both = _BothWaypointNetworks(TorchWaypointNetwork(path), OnnxWaypointNetwork(onnx_path))
    planner = WaypointPlanner(both)
    for episode in range(episodes):
        play_episode(planner, *_protocol_env(episode, budget, num_nodes))
    return both.stats


def _protocol_env(episode: int, budget: float, num_nodes: int) -> tuple[LightIntensityEnv, dict[str, Any]]:
    """The evaluation protocol's instance ``episode`` (start (0, 0), destination (1, 1), base
    seed 0) as a fresh env, reset: (env, first observation)."""
    instance = Instance.sample(evaluation_seed(0, episode), num_nodes, budget=budget, start=(0.0, 0.0),
                               destination=(1.0, 1.0))
    env = LightIntensityEnv.from_instance(instance, invalid_action="raise")
    obs, _ = env.reset(seed=episode)
    return env, obs


__all__ = ["CheckpointError", "check_export", "DecisionGraph", "INPUT_NAMES", "checkpoint_file", "example_inputs", "export_onnx",
           "load_for_export", "WaypointGraph"]
