"""The CAtNIPP attention network as a shared trunk plus small heads.

Trunk (docs/design/catnipp-reference.md §5): node and destination embeddings plus the Laplacian
positional encoding; one pre-LayerNorm encoder layer (4 heads, full attention over all
nodes, padded nodes masked out); per-node fusion with the budget feature and the constant
0.4 (the adaptive-threshold channel); an LSTM step over the current node's embedding; a
query from [LSTM output, destination embedding]; one pre-LayerNorm decoder layer that
cross-attends from the query to the current node's k neighbour-slot embeddings (masked by
the action mask; the decoder's first LayerNorm normalises both query and memory).

Two variants of the same trunk (``CatnippTrunk(node_dim, destination, pos_encoding)``):

* light (:class:`CatnippNet`, architecture "catnipp-v1"): 4 node features [x, y, mean,
  std], node 0 is the destination with its own embedding, the query sees it, the
  positional encoding is added;
* fruit3d (:class:`Catnipp3DNet`, "catnipp3d-v1"; docs/design/fruit3d-reference.md §6): 6
  node features [x, y, z, yaw, mean, std], no destination (one ``node_embedding`` for all
  80 action-nodes, the query is Linear(D -> D) of the LSTM output only) and no positional
  encoding (the graph is complete, its Laplacian eigenspace degenerate). The graph is
  resampled every step, which changes nothing here: every decision brings its own node
  features and neighbour row.

A decision reads the context-aware embeddings of 2 + k nodes only (destination, current
node, its k slots), so the trunk computes the encoder's keys and values over all nodes and
everything after them for those rows (``CatnippTrunk.rows_needed``, the default; the same
function as the all-nodes encoder up to float32 rounding, about 6x fewer FLOPs at 402
nodes).

The trunk returns the *decision embedding* (B, D) and the *neighbour-slot embeddings*
(B, k, D, un-normalised, as the pointer expects). Heads: :class:`PointerHead` (policy
logits, tanh-clipped at 10), :class:`ValueHead` (state value) and, for OffRIPP,
:class:`QHead` (one Q-value per slot). CAtNIPP = trunk + pointer + value
(:class:`CatnippNet`); OffRIPP reuses the same trunk and adds a Q head beside the pointer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

EMBEDDING_DIM = 128
NUM_HEADS = 4
POS_ENCODING_DIM = 32
ADAPTIVE_THRESHOLD = 0.4
LOGIT_CLIP = 10.0
MASKED_LOGIT = -1e4


class MultiHeadAttention(nn.Module):
    """Multi-head attention without projection biases, attention-matrix init uniform(+-1/sqrt(d)).

    ``fused=True`` uses ``torch.nn.functional.scaled_dot_product_attention``; ``False`` the
    plain softmax(QK^T / sqrt(d_head)) V. Both give the same result (tested). ``key_mask``
    (B, K) or (B, Q, K) is True where attention is allowed; queries with no allowed key
    return zeros (the reference zeroes masked weights).
    """

    def __init__(self, dim: int = EMBEDDING_DIM, heads: int = NUM_HEADS, fused: bool = True) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"embedding dim {dim} is not divisible by {heads} heads")
        self.dim, self.heads, self.head_dim = dim, heads, dim // heads
        self.fused = fused
        self.w_query = nn.Parameter(torch.empty(heads, dim, self.head_dim))
        self.w_key = nn.Parameter(torch.empty(heads, dim, self.head_dim))
        self.w_value = nn.Parameter(torch.empty(heads, dim, self.head_dim))
        self.w_out = nn.Parameter(torch.empty(heads, self.head_dim, dim))
        for weight in self.parameters():
            bound = 1.0 / math.sqrt(weight.size(-1))
            nn.init.uniform_(weight, -bound, bound)

    def forward(self, query: torch.Tensor, memory: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        # (B, L, D) x (H, D, d) -> (B, H, L, d)
        q = torch.einsum("bld,hde->bhle", query, self.w_query)
        k = torch.einsum("bld,hde->bhle", memory, self.w_key)
        v = torch.einsum("bld,hde->bhle", memory, self.w_value)
        mask = None
        if key_mask is not None:
            mask = key_mask[:, None, None, :] if key_mask.dim() == 2 else key_mask[:, None, :, :]
        if self.fused:
            if mask is not None:
                # Rows with no allowed key would give NaN; let them attend to everything and
                # zero them below, which is what the plain path computes.
                empty = ~mask.any(dim=-1, keepdim=True)
                attended = F.scaled_dot_product_attention(q, k, v, attn_mask=mask | empty)
                attended = attended.masked_fill(empty, 0.0)
            else:
                attended = F.scaled_dot_product_attention(q, k, v)
        else:
            scores = torch.matmul(q, k.transpose(-1, -2)) / math.sqrt(self.head_dim)
            if mask is not None:
                scores = scores.masked_fill(~mask, float("-inf"))
            weights = torch.softmax(scores, dim=-1)
            if mask is not None:
                weights = torch.nan_to_num(weights, nan=0.0).masked_fill(~mask, 0.0)
            attended = torch.matmul(weights, v)
        return torch.einsum("bhle,hed->bld", attended, self.w_out)


class _FeedForward(nn.Sequential):
    def __init__(self, dim: int, hidden: int = 512) -> None:
        super().__init__(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, dim))


class EncoderLayer(nn.Module):
    """Pre-LayerNorm self-attention block: h = x + MHA(LN1 x); out = h + FFN(LN2 h)."""

    def __init__(self, dim: int = EMBEDDING_DIM, heads: int = NUM_HEADS, fused: bool = True) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attention = MultiHeadAttention(dim, heads, fused)
        self.feed_forward = _FeedForward(dim)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        normed = self.norm1(x)
        h = x + self.attention(normed, normed, key_mask)
        return h + self.feed_forward(self.norm2(h))


class DecoderLayer(nn.Module):
    """Pre-LayerNorm cross-attention block; LN1 normalises both the query and the memory."""

    def __init__(self, dim: int = EMBEDDING_DIM, heads: int = NUM_HEADS, fused: bool = True) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attention = MultiHeadAttention(dim, heads, fused)
        self.feed_forward = _FeedForward(dim)

    def forward(self, query: torch.Tensor, memory: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        h = query + self.attention(self.norm1(query), self.norm1(memory), key_mask)
        return h + self.feed_forward(self.norm2(h))


@dataclass
class NetInput:
    """A batch of observations as tensors (see :func:`offripp.nets.batch.observations_to_input`).

    node_features (B, n, F) (F = 4 light, 6 fruit3d); pos_encoding (B, n, 32), None for a
    network without positional encoding (fruit3d); budget_feature (B, n, 1);
    current (B,) long; neighbor_slots (B, k) long: the current node's neighbour row;
    action_mask (B, k) bool (True = allowed); node_valid (B, n) bool or None (padding);
    hidden, cell (B, D): the LSTM state *before* this decision.
    """

    node_features: torch.Tensor
    pos_encoding: torch.Tensor | None
    budget_feature: torch.Tensor
    current: torch.Tensor
    neighbor_slots: torch.Tensor
    action_mask: torch.Tensor
    hidden: torch.Tensor
    cell: torch.Tensor
    node_valid: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> "NetInput":
        """The same batch on ``device``."""
        return NetInput(**{name: None if value is None else value.to(device) for name, value in vars(self).items()})


@dataclass
class TrunkOutput:
    decision: torch.Tensor  # (B, D)
    slots: torch.Tensor  # (B, k, D) neighbour-slot embeddings (un-normalised)
    hidden: torch.Tensor  # (B, D) LSTM state after this decision
    cell: torch.Tensor


class CatnippTrunk(nn.Module):
    """Everything of the CAtNIPP network except its final layers.

    Args:
        node_dim: node features per node (4 light, 6 fruit3d).
        destination: node 0 is the destination: its own embedding, and the query sees it
            (light). False: one embedding for all nodes, query from the LSTM output only.
        pos_encoding: add the embedded 32-d Laplacian positional encoding (light).

    The defaults are the light network; its parameter names, shapes and creation order
    (hence seeded initial weights) are those of every shipped light checkpoint.
    """

    def __init__(self, dim: int = EMBEDDING_DIM, heads: int = NUM_HEADS, fused: bool = True, node_dim: int = 4,
                 destination: bool = True, pos_encoding: bool = True, rows_needed: bool = True) -> None:
        super().__init__()
        self.dim = dim
        self.node_dim = node_dim
        # Not a parameter: switching it changes float rounding only (see decision_rows_embeddings).
        self.rows_needed = rows_needed
        self.destination_embedding = nn.Linear(node_dim, dim) if destination else None
        self.node_embedding = nn.Linear(node_dim, dim)
        self.pos_embedding = nn.Linear(POS_ENCODING_DIM, dim) if pos_encoding else None
        self.encoder = EncoderLayer(dim, heads, fused)
        self.budget_fusion = nn.Linear(dim + 2, dim)
        self.lstm = nn.LSTMCell(dim, dim)
        self.query = nn.Linear(2 * dim if destination else dim, dim)
        self.decoder = DecoderLayer(dim, heads, fused)

    def _embedded(self, x: NetInput) -> torch.Tensor:
        """(B, n, D) node embeddings before the encoder (+ the positional encoding)."""
        features = x.node_features
        if features.shape[-1] != self.node_dim:
            raise ValueError(f"this network takes {self.node_dim} node features, the input has {features.shape[-1]} "
                             "(a light network on fruit3d observations or vice versa?)")
        if self.destination_embedding is not None:
            embedded = torch.cat([self.destination_embedding(features[:, :1]),
                                  self.node_embedding(features[:, 1:])], dim=1)
        else:
            embedded = self.node_embedding(features)
        if self.pos_embedding is not None:
            if x.pos_encoding is None:
                raise ValueError("this network needs the positional encoding (observations with 'pos_encoding')")
            embedded = embedded + self.pos_embedding(x.pos_encoding)
        return embedded

    def _fuse(self, encoded: torch.Tensor, budget_feature: torch.Tensor) -> torch.Tensor:
        threshold = torch.full_like(budget_feature, ADAPTIVE_THRESHOLD)
        return self.budget_fusion(torch.cat([encoded, budget_feature, threshold], dim=-1))

    def node_embeddings(self, x: NetInput) -> torch.Tensor:
        """(B, n, D) context-aware node embeddings E of every node: embeddings (+ positional
        encoding), the encoder, and the fusion with the budget feature and the 0.4 channel."""
        return self._fuse(self.encoder(self._embedded(x), x.node_valid), x.budget_feature)

    def decision_rows(self, x: NetInput) -> torch.Tensor:
        """(B, m) the nodes a decision reads: [destination (light only), current node, its k
        neighbour slots]."""
        parts = [x.current[:, None], x.neighbor_slots]
        if self.destination_embedding is not None:
            parts.insert(0, torch.zeros_like(x.current)[:, None])
        return torch.cat(parts, dim=1)

    def decision_rows_embeddings(self, x: NetInput) -> torch.Tensor:
        """(B, m, D): ``node_embeddings(x)`` at the rows of :meth:`decision_rows`.

        With ``rows_needed`` (the default) only those m = k + 2 rows are computed past the
        encoder's keys and values: everything after them is per row (the residual, the
        LayerNorms, the feed-forward, the budget fusion) or per query row (attention). So
        keys and values come from all n nodes and queries, feed-forward and fusion from m
        rows: at 402 nodes and k = 20 about 6x fewer FLOPs, the same function up to float32
        rounding (tested against the all-nodes path). Where m >= n (fruit3d: 80 slots of 80
        nodes) nothing is saved and the all-nodes path runs.
        """
        return self.rows_embeddings(x, self.decision_rows(x))

    def rows_embeddings(self, x: NetInput, rows: torch.Tensor) -> torch.Tensor:
        """(B, m, D): ``node_embeddings(x)`` at the node indices ``rows`` (B, m), computing
        only those rows past the encoder's keys and values (see
        :meth:`decision_rows_embeddings`; with ``rows_needed`` off, or m >= n, all nodes)."""
        if not self.rows_needed or rows.shape[1] >= x.node_features.shape[1]:
            nodes = self.node_embeddings(x)
            return torch.gather(nodes, 1, rows[:, :, None].expand(-1, -1, nodes.shape[-1]))
        embedded = self._embedded(x)
        index = rows[:, :, None].expand(-1, -1, embedded.shape[-1])
        encoder = self.encoder
        normed = encoder.norm1(embedded)
        h = torch.gather(embedded, 1, index) + encoder.attention(torch.gather(normed, 1, index), normed, x.node_valid)
        encoded = h + encoder.feed_forward(encoder.norm2(h))
        return self._fuse(encoded, torch.gather(x.budget_feature, 1, rows[:, :, None]))

    def _split_rows(self, nodes: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor]:
        """(destination or None, current node, slots) of (B, m, D) decision-row embeddings."""
        if self.destination_embedding is None:
            return None, nodes[:, 0], nodes[:, 1:]
        return nodes[:, 0], nodes[:, 1], nodes[:, 2:]

    def _decide(self, destination: torch.Tensor | None, hidden: torch.Tensor, slots: torch.Tensor,
                action_mask: torch.Tensor) -> torch.Tensor:
        """Decision embedding from the LSTM output (and the destination embedding E[0]) and
        the neighbour-slot memory (decoder cross-attention)."""
        context = torch.cat([hidden, destination], dim=-1) if destination is not None else hidden
        query = self.query(context)[:, None, :]
        return self.decoder(query, slots, action_mask)[:, 0]

    def forward_with_nodes(self, x: NetInput, nodes: torch.Tensor) -> tuple[TrunkOutput, torch.Tensor]:
        """:meth:`forward` and the embeddings (B, m, D) of the nodes ``nodes`` (B, m) from one
        encoder pass (:meth:`rows_embeddings` of the decision rows and those nodes together),
        for a decision that scores nodes beyond the neighbour slots (the waypoint planner);
        the same outputs as ``forward`` and ``node_embeddings`` up to float32 rounding."""
        decision_rows = self.decision_rows(x)
        both = self.rows_embeddings(x, torch.cat([decision_rows, nodes], dim=1))
        return self.decide_from_rows(x, both[:, : decision_rows.shape[1]]), both[:, decision_rows.shape[1]:]

    def decide_from_rows(self, x: NetInput, rows: torch.Tensor) -> TrunkOutput:
        """The decision from the embeddings (B, m, D) of :meth:`decision_rows`: the LSTM
        steps on the current node's row, the decoder reads the neighbour slots."""
        destination, current, slots = self._split_rows(rows)
        hidden, cell = self.lstm(current, (x.hidden, x.cell))
        return TrunkOutput(self._decide(destination, hidden, slots, x.action_mask), slots, hidden, cell)

    def forward(self, x: NetInput) -> TrunkOutput:
        return self.decide_from_rows(x, self.decision_rows_embeddings(x))

    def forward_sequence(self, x: NetInput, steps: int, encoded_rows: torch.Tensor | None = None,
                         encoded_index: torch.Tensor | None = None) -> TrunkOutput:
        """Run whole sequences: ``x`` holds B*T decisions laid out (B, T) row-major, and
        ``x.hidden``/``x.cell`` (B, D) are the states before each sequence's first step.

        The encoder and decoder run on all decisions at once; only the LSTM runs step by
        step, so the state at every step is computed by this network from the sequence
        itself (no stored behaviour state). Equals calling ``forward`` step by step.
        Returns per-decision outputs (B*T rows; ``hidden``/``cell`` after each step).

        Packing (``encoded_rows`` and ``encoded_index``, as
        :func:`~offripp.nets.batch.make_sequence_batch` builds them): the encoder, which
        needs no time order and is nearly all of the cost, runs only on the rows
        ``encoded_rows`` of ``x`` (each episode's real observations, not the padding that
        repeats its last one), and row i of the layout takes the embeddings of encoded row
        ``encoded_index[i]``. The result is that of the unpacked call up to float32
        rounding: a padding row is a copy of its episode's last observation (the same
        current node and slots), so it gets that observation's embeddings.
        """
        total = len(x.current)
        batch = total // steps
        if encoded_rows is None:
            nodes = self.decision_rows_embeddings(x)
        else:
            nodes = self.decision_rows_embeddings(select_rows(x, encoded_rows))[encoded_index]
        destination, current, slots = self._split_rows(nodes)
        lstm_input = current.view(batch, steps, -1)
        hidden, cell = x.hidden, x.cell
        hiddens, cells = [], []
        for t in range(steps):
            hidden, cell = self.lstm(lstm_input[:, t], (hidden, cell))
            hiddens.append(hidden)
            cells.append(cell)
        hidden_all = torch.stack(hiddens, dim=1).reshape(total, -1)
        cell_all = torch.stack(cells, dim=1).reshape(total, -1)
        return TrunkOutput(self._decide(destination, hidden_all, slots, x.action_mask), slots, hidden_all, cell_all)


def select_rows(x: NetInput, rows: torch.Tensor) -> NetInput:
    """The observations ``rows`` of ``x`` (the LSTM states, one per sequence, are kept)."""
    def pick(value: torch.Tensor | None) -> torch.Tensor | None:
        return None if value is None else value[rows]

    return NetInput(node_features=x.node_features[rows], pos_encoding=pick(x.pos_encoding),
                    budget_feature=x.budget_feature[rows], current=x.current[rows],
                    neighbor_slots=x.neighbor_slots[rows], action_mask=x.action_mask[rows], hidden=x.hidden,
                    cell=x.cell, node_valid=pick(x.node_valid))


class PointerHead(nn.Module):
    """Single-head pointer: logits_j = 10 tanh((q W_q) . (M_j W_k) / sqrt(D)), masked, log-softmax."""

    def __init__(self, dim: int = EMBEDDING_DIM) -> None:
        super().__init__()
        self.w_query = nn.Parameter(torch.empty(dim, dim))
        self.w_key = nn.Parameter(torch.empty(dim, dim))
        for weight in (self.w_query, self.w_key):
            bound = 1.0 / math.sqrt(weight.size(-1))
            nn.init.uniform_(weight, -bound, bound)

    def forward(self, decision: torch.Tensor, slots: torch.Tensor, action_mask: torch.Tensor) -> torch.Tensor:
        return self.log_probs(self.scores(decision, slots), action_mask)

    def scores(self, decision: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        """(B, k) the slots' scores before the clip, (q W_q) . (M_j W_k) / sqrt(D). Where they
        all sit far from 0 the tanh is flat: the policy is near uniform and barely learns
        (BC logs the fraction beyond +-2 and can penalise their per-state mean)."""
        query = decision @ self.w_query  # (B, D)
        keys = slots @ self.w_key  # (B, k, D)
        return torch.einsum("bd,bkd->bk", query, keys) / math.sqrt(query.size(-1))

    @staticmethod
    def log_probs(scores: torch.Tensor, action_mask: torch.Tensor) -> torch.Tensor:
        """Log-probabilities of the slots from their :meth:`scores`: clip, mask, log-softmax."""
        logits = LOGIT_CLIP * torch.tanh(scores)
        logits = logits.masked_fill(~action_mask, MASKED_LOGIT)
        return torch.log_softmax(logits, dim=-1)


class ValueHead(nn.Linear):
    """State value V(s) = Linear(D -> 1)(decision embedding)."""

    def __init__(self, dim: int = EMBEDDING_DIM) -> None:
        super().__init__(dim, 1)

    def forward(self, decision: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        return super().forward(decision)[:, 0]


class QHead(nn.Module):
    """Q(s, slot) for every slot: an MLP on [decision embedding, slot embedding]."""

    def __init__(self, dim: int = EMBEDDING_DIM, hidden: int = 128) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(2 * dim, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, decision: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        expanded = decision[:, None, :].expand_as(slots)
        return self.mlp(torch.cat([expanded, slots], dim=-1))[..., 0]


class CatnippNet(nn.Module):
    """CAtNIPP: trunk + pointer (policy) + value. Returns (log_probs (B, k), value (B,), trunk output).

    The light-task network; :class:`Catnipp3DNet` is the fruit3d variant. The class
    attributes say which task, trunk and architecture name (stored in checkpoints) it is.
    """

    architecture = "catnipp-v1"
    task = "light"
    node_dim = 4
    destination = True
    uses_pos_encoding = True

    def __init__(self, dim: int = EMBEDDING_DIM, heads: int = NUM_HEADS, fused: bool = True) -> None:
        super().__init__()
        self.trunk = CatnippTrunk(dim, heads, fused, node_dim=self.node_dim, destination=self.destination,
                                  pos_encoding=self.uses_pos_encoding)
        self.pointer = PointerHead(dim)
        self.value = ValueHead(dim)

    def forward(self, x: NetInput) -> tuple[torch.Tensor, torch.Tensor, TrunkOutput]:
        out = self.trunk(x)
        return self.pointer(out.decision, out.slots, x.action_mask), self.value(out.decision), out

    def initial_state(self, batch: int, device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
        zeros = torch.zeros(batch, self.trunk.dim, device=device)
        return zeros, zeros.clone()


class Catnipp3DNet(CatnippNet):
    """The fruit3d variant (docs/design/fruit3d-reference.md §6): 6 node features, no destination
    node, no positional encoding; 80 neighbour slots (the complete action graph)."""

    architecture = "catnipp3d-v1"
    task = "fruit3d"
    node_dim = 6
    destination = False
    uses_pos_encoding = False


# One network class per task and per checkpoint architecture name.
TASK_NETWORKS: dict[str, type[CatnippNet]] = {net.task: net for net in (CatnippNet, Catnipp3DNet)}
ARCHITECTURES: dict[str, type[CatnippNet]] = {net.architecture: net for net in (CatnippNet, Catnipp3DNet)}
