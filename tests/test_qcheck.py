"""offripp q-check: Q of the logged actions against the return-to-go, along the episode."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from offripp.cli import main
from offripp.data.reader import OfflineDataset
from offripp.eval.qcheck import POSITIONS, q_propagation, return_to_go
from offripp.nets.checkpoint import save_checkpoint
from offripp.nets.offripp import OffRIPPNet


def test_return_to_go_by_hand():
    assert np.allclose(return_to_go([1.0, 2.0, -4.0]), [-1.0, -2.0, -4.0])
    assert np.allclose(return_to_go([0.1, 0.2, -135.0], scale=0.01), [-1.347, -1.348, -1.35])


def _constant_q_run(folder, value: float, reward_scale: float):
    """An OffRIPP checkpoint whose Q head ignores its input and says ``value`` for every slot."""
    torch.manual_seed(0)
    net = OffRIPPNet()
    last = net.q.mlp[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(value)
    folder.mkdir()
    save_checkpoint({"architecture": net.architecture, "model": net.state_dict(),
                     "config": {"gamma": 1.0, "reward_scale": reward_scale}}, folder / "model.pt")
    return folder


def test_constant_q_against_the_independently_computed_return_to_go(tiny_greedy_dataset, tmp_path):
    run = _constant_q_run(tmp_path / "run", value=0.75, reward_scale=0.5)
    rows = q_propagation(run, tiny_greedy_dataset, episodes=5, batch_episodes=2)
    assert [row["position"] for row in rows] == list(POSITIONS)
    # The same five episodes, their return-to-go summed here by hand at each position.
    episodes = []
    for sequence in OfflineDataset(tiny_greedy_dataset).iter_episode_sequences(epoch=0, seed=0):
        episodes.append([float(r) for r in sequence.rewards])
        if len(episodes) == 5:
            break
    for row in rows:
        expected = []
        for rewards in episodes:
            t = min(len(rewards) - 1, int(round(row["position"] * (len(rewards) - 1))))
            expected.append(0.5 * sum(rewards[t:]))
        assert row["decisions"] == 5
        assert row["mean_q"] == pytest.approx(0.75, abs=1e-6)
        assert row["mean_return_to_go"] == pytest.approx(np.mean(expected), rel=1e-9)
        assert row["mean_difference"] == pytest.approx(0.75 - np.mean(expected), abs=1e-6)
        assert math.isnan(row["correlation"])  # a constant Q correlates with nothing


def test_cli_prints_the_table_and_writes_the_csv(tiny_greedy_dataset, tmp_path, capsys):
    run = _constant_q_run(tmp_path / "run", value=0.0, reward_scale=1.0)
    assert main(["q-check", str(run), "--dataset", str(tiny_greedy_dataset), "--episodes", "3",
                 "--out", str(tmp_path / "q.csv")]) == 0
    out = capsys.readouterr().out
    assert "| 0% | 3 |" in out and "| 100% | 3 |" in out
    assert (tmp_path / "q.csv").read_text().startswith("position,decisions,mean_q")
    assert main(["q-check", str(run), "--dataset", str(tiny_greedy_dataset), "--episodes", "0"]) == 2
