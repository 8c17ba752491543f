"""scripts/label_diagnostics.py: the per-decision target statistics against hand-computed
values, and the relabel / noise reports on a small labelled collection."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from _helpers import load_script

from offripp.collect import collect
from offripp.config import CollectConfig, LightConfig
from offripp.data.reader import OfflineDataset


@pytest.fixture(scope="module")
def diagnostics():
    return load_script("label_diagnostics")


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    out = tmp_path_factory.mktemp("labels") / "labelled"
    config = CollectConfig(behaviour="greedy", episodes=2, episodes_per_shard=2, workers=1, seed=3,
                           env=LightConfig(num_nodes=40, budget_range=(2.0, 3.0)),
                           labeller="raor:iterations=2,score_moves=true")
    collect(config, out, progress=False)
    return out


def test_step_stats_match_hand_computed_targets(diagnostics):
    nan = float("nan")
    scores = np.array([nan, 10.0, 10.5, 12.0, nan])
    # exp(-(q / 10 - 1) / 0.05): weights 1, e^-1, e^-4 on slots 1..3
    w = np.array([1.0, math.exp(-1.0), math.exp(-4.0)])
    p = w / w.sum()
    revisit = np.array([False, False, True, True, False])
    back = np.array([False, False, True, False, False])
    stats = diagnostics.step_stats(scores, 0.05, revisit, back, action=1, label=3)
    assert stats["scored"] == 3
    assert stats["entropy"] == pytest.approx(-(p * np.log(p)).sum(), rel=1e-6)
    assert stats["p_max"] == pytest.approx(p[0], rel=1e-6)
    assert stats["gap"] == pytest.approx(0.05)
    assert stats["best_revisits"] == 0.0  # the best slot (1) is a new node
    assert stats["back_mass"] == pytest.approx(p[1], rel=1e-6)
    assert stats["back_rank"] == pytest.approx(0.5)  # one of the two other scored slots is better
    assert stats["action_best"] == 1.0 and stats["label_best"] == 0.0
    assert diagnostics.entropy(np.array([0.5, 0.5, 0.0])) == pytest.approx(math.log(2))
    assert [diagnostics.bucket_of(f) for f in (1.0, 0.75, 0.3, 0.0)] == [0, 0, 2, 3]


def test_reports_on_a_labelled_collection(diagnostics, labelled):
    # A collection is deterministic: a fresh labeller of its seed gives the stored labels and scores.
    lines = diagnostics.relabel_report(labelled, 0, [0, 1])
    assert len(lines) == 2 and all("0 labels and 0 score rows differ" in line for line in lines)
    report = diagnostics.targets_report(labelled, 0.05)
    total = int(report[0].split(", ")[1].split()[0])
    assert total == sum(int(line.split()[1]) for line in report[2:-1])  # the buckets cover every decision
    noise = diagnostics.noise_report(labelled, 0, [0], labellers=3, every=2, temperature=0.05, seed=7)
    overall = noise[-1].split()
    agree, tv, one, average = (float(v) for v in overall[2:6])
    assert 0.0 <= agree <= 1.0 and 0.0 <= tv <= 1.0
    assert average >= one - 1e-9  # entropy is concave: the average target is at least as flat


def test_policy_report_obeys_gibbs_inequality(diagnostics, labelled):
    model = Path(__file__).resolve().parents[1] / "models" / "light" / "catnipp-expert.pt"
    lines = diagnostics.policy_report(labelled, [str(model)], episodes=2, temperature=0.05)
    ce, policy_entropy, p_max, _, saturated, _ = (float(v) for v in lines[2].split()[1:])
    target_entropy = float(diagnostics.targets_report(labelled, 0.05)[-1].split()[3])
    assert ce >= target_entropy - 1e-6  # cross-entropy is at least the targets' entropy
    assert 0.0 < p_max <= 1.0 and 0.0 <= saturated <= 1.0 and policy_entropy >= 0.0


def test_moves_report_of_greedy_planning(diagnostics):
    line = diagnostics.moves_report("greedy", 6.0, 1, 50)[0]
    shares = [int(part.split("%")[0].split()[-1]) for part in line.split(", ")[1:]]
    assert len(shares) == 4 and all(0 <= share <= 100 for share in shares)
    assert shares[2] <= shares[1]  # a move back to the previous node is a move to a visited node
    # the shares recounted from the route and the coordinates alone (not the neighbour table)
    route, info, env = diagnostics.play_route("greedy", 6.0, 0, 50)
    coords, moves = env.graph.coords, list(zip(route[:-1], route[1:]))
    assert route[0] == 1 and route[-1] == 0 and info["success"]  # start node 1, destination node 0
    assert all(b in env.graph.neighbors[a] for a, b in moves)

    def nearest(a):
        distances = np.linalg.norm(coords - coords[a], axis=1)
        distances[a] = np.inf
        return int(np.argmin(distances))

    expected = [round(100 * np.mean(values)) for values in (
        [b == nearest(a) for a, b in moves],
        [route[t] in route[:t] for t in range(1, len(route))],
        [t > 1 and route[t] == route[t - 2] for t in range(1, len(route))],
        [min(x, y, 1 - x, 1 - y) < 0.1 for x, y in coords[route[1:]]])]
    assert shares == expected
    assert f"final Tr(P) {info['cov_trace']:.2f}; {len(moves)} moves" in line


def test_routes_figure_draws_every_spec_on_every_instance(diagnostics, tmp_path):
    out = tmp_path / "routes.png"
    lines = diagnostics.routes_figure(["greedy", "random"], 3.0, [0, 1], 50, out)
    assert lines[-1] == f"wrote {out}" and out.stat().st_size > 0
    assert [line.split(":")[0] for line in lines[:-1]] == ["greedy instance 0", "random instance 0",
                                                           "greedy instance 1", "random instance 1"]
    _, info, _ = diagnostics.play_route("greedy", 3.0, 1, 50)
    assert f"Tr(P) {info['cov_trace']:.2f}" in lines[2]


def test_near_border_by_hand(diagnostics):
    points = np.array([[0.05, 0.5], [0.5, 0.5], [0.5, 0.95], [0.11, 0.89], [0.0, 0.0]])
    assert diagnostics.near_border(points).tolist() == [True, False, True, False, True]


def test_border_report_counts_the_stored_moves(diagnostics, labelled):
    model = Path(__file__).resolve().parents[1] / "models" / "light" / "catnipp-expert.pt"
    lines = diagnostics.border_report(labelled, [str(model)], episodes=2, temperature=0.05)
    decisions = int(lines[0].split(", ")[1].split()[0])
    data = [float(v) for v in re.findall(r"\d+\.\d+", lines[1])]  # scored slots, target mass, moves
    # the executed moves' share from the stored nodes and coordinates, without a replay
    dataset = OfflineDataset(labelled)
    arrays = dataset.load_shard(dataset.shards[0])
    near = []
    for j in range(len(arrays["episode_index"])):
        coords = arrays["node_coords"][arrays["node_offsets"][j]:arrays["node_offsets"][j + 1]]
        nodes = arrays["node"][arrays["step_offsets"][j]:arrays["step_offsets"][j + 1]]
        near += [min(x, y, 1 - x, 1 - y) < 0.1 for x, y in coords[nodes]]
    assert decisions == len(near)
    assert data[2] == pytest.approx(np.mean(near), abs=5e-4)
    assert all(0.0 <= share <= 1.0 for share in data)
    mass, argmax, move, best = (float(v) for v in lines[3].split()[1:])
    assert all(0.0 <= v <= 1.0 for v in (mass, argmax, move, best))
    assert round(argmax * decisions) == pytest.approx(argmax * decisions, abs=0.5)  # a count of decisions
