"""Does Q propagate? A trained OffRIPP network's Q against the data's return-to-go.

With gamma = 1 (the default) the TD target of Eq. 6 makes Q(s_t, a_t) an estimate of the
return still to come after s_t. For the behaviour's own action, the dataset's
return-to-go G_t = c * (r_t + ... + r_{T-1}) (c = the run's ``reward_scale``) is a sample
of it, an unbiased one for the behaviour's policy, and a lower bound of what the
constrained arg-max should reach. A training whose target refreshes are too few for the
terminal reward to travel back leaves the early decisions' Q near their immediate reward
instead: Q tracks G at the end of the episode but not at its start.

:func:`q_propagation` reports, at several relative positions of the episode (its first
decision, 25%, 50%, 75% of the way, the last decision), the mean Q(s_t, a_t), the mean G_t
over the same decisions, their mean difference and their correlation across episodes.
``offripp q-check RUN --dataset DIR`` prints it (and writes a CSV with ``--out``).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from offripp.data.reader import OfflineDataset
from offripp.io import atomic_write_bytes
from offripp.nets.batch import make_sequence_batch
from offripp.nets.offripp import load_offripp

POSITIONS = (0.0, 0.25, 0.5, 0.75, 1.0)  # of the way from the first decision (0) to the last (1)


def return_to_go(rewards: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """G_t = scale * sum_{t' >= t} r_t' for every decision t (gamma = 1)."""
    return scale * np.cumsum(np.asarray(rewards, dtype=np.float64)[::-1])[::-1]


def q_propagation(run: str | Path, dataset: str | Path | OfflineDataset, episodes: int = 100,
                  seed: int = 0, batch_episodes: int = 8,
                  positions: Sequence[float] = POSITIONS, threads: int | None = None) -> list[dict[str, Any]]:
    """One row per relative position: ``position``, ``decisions`` (one per episode), ``mean_q``,
    ``mean_return_to_go``, ``mean_difference`` (Q - G), ``correlation`` (Pearson, across the
    episodes; NaN when either side is constant). The ``episodes`` come from the dataset in
    its seeded training order of epoch 0 (``seed``), replayed exactly. ``threads``: torch
    threads for the replay (default: as they are)."""
    if threads is None:
        return _q_propagation(run, dataset, episodes, seed, batch_episodes, positions)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _q_propagation(run, dataset, episodes, seed, batch_episodes, positions)
    finally:
        torch.set_num_threads(previous)


def _q_propagation(run: str | Path, dataset: str | Path | OfflineDataset, episodes: int, seed: int,
                   batch_episodes: int, positions: Sequence[float]) -> list[dict[str, Any]]:
    net, payload, path = load_offripp(run)
    trained = payload.get("config", {})
    if float(trained.get("gamma", 1.0)) != 1.0:
        raise ValueError(f"{path}: trained with gamma {trained['gamma']}; the check compares undiscounted returns")
    scale = float(trained.get("reward_scale", 1.0))
    data = dataset if isinstance(dataset, OfflineDataset) else OfflineDataset(dataset)
    if data.task != net.task:
        raise ValueError(f"{path} is a {net.task} network, {data.directory} a {data.task} dataset")
    chosen = []
    for sequence in data.iter_episode_sequences(epoch=0, seed=seed, lazy=True):
        chosen.append(sequence)
        if len(chosen) == episodes:
            break
    q_at: dict[float, list[float]] = {p: [] for p in positions}
    g_at: dict[float, list[float]] = {p: [] for p in positions}
    with torch.no_grad():
        for start in range(0, len(chosen), batch_episodes):
            group = chosen[start:start + batch_episodes]
            batch = make_sequence_batch(group)
            out = net.trunk.forward_sequence(batch.x, batch.steps, batch.encoded_rows, batch.encoded_index)
            q = net.q_values(out.decision, out.slots, batch.x.action_mask)
            taken = q.gather(1, batch.actions.reshape(-1)[:, None])[:, 0].view(len(group), batch.steps)
            for b, sequence in enumerate(group):
                steps = len(sequence.actions)
                g = return_to_go(sequence.rewards, scale)
                for p in positions:
                    t = min(steps - 1, int(round(p * (steps - 1))))
                    q_at[p].append(float(taken[b, t]))
                    g_at[p].append(float(g[t]))
    rows = []
    for p in positions:
        q, g = np.array(q_at[p]), np.array(g_at[p])
        correlation = (float(np.corrcoef(q, g)[0, 1]) if len(q) > 1 and q.std() > 0 and g.std() > 0
                       else math.nan)
        rows.append({"position": p, "decisions": len(q), "mean_q": float(q.mean()),
                     "mean_return_to_go": float(g.mean()), "mean_difference": float((q - g).mean()),
                     "correlation": correlation})
    return rows


def format_q_propagation(rows: list[dict[str, Any]]) -> str:
    """A markdown table of :func:`q_propagation`."""
    lines = ["| position in the episode | decisions | mean Q(s, a) | mean return-to-go | Q - G | correlation |",
             "|---|---|---|---|---|---|"]
    for row in rows:
        lines.append(f"| {100 * row['position']:.0f}% | {row['decisions']} | {row['mean_q']:.3f} "
                     f"| {row['mean_return_to_go']:.3f} | {row['mean_difference']:+.3f} | {row['correlation']:.2f} |")
    return "\n".join(lines)


def write_q_propagation_csv(rows: list[dict[str, Any]], path: str | Path) -> Path:
    """The rows as CSV, written atomically."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    return atomic_write_bytes(path, buffer.getvalue().encode())
