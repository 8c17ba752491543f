"""BC with waypoint targets (BCConfig.waypoint_steps) and the waypoint planner: the kept
observations by hand, the loss against a step-by-step reference (the network run one kept
observation at a time, a log-softmax over the allowed nodes written out), training through
``train_offline`` on the tiny greedy dataset, and the planner's episodes (feasible, one
network decision per waypoint, the same route for the same weights)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from offripp.algos import ALGORITHMS, train_offline
from offripp.algos.bc import BCConfig, waypoint_losses
from offripp.config import ConfigError
from offripp.data.reader import OfflineDataset
from offripp.deploy.export import INPUT_NAMES, WaypointGraph, check_export, export_onnx
from offripp.deploy.onnx_runtime import OnnxPlanner
from offripp.data.sequences import EpisodeSequence, dataset_sequences, waypoint_indices, waypoint_sequence
from offripp.envs.light.env import LightIntensityEnv
from offripp.envs.light.instance import Instance
from offripp.nets import CatnippNet, observations_to_input
from offripp.nets.batch import make_sequence_batch
from offripp.nets.checkpoint import CheckpointError
from offripp.planners import UnsupportedTaskError, make_planner
from offripp.planners.catnipp import load_catnipp
from offripp.planners.waypoint import OnnxWaypointNetwork


@pytest.fixture(scope="module")
def episodes(tiny_greedy_dataset):
    return list(dataset_sequences(OfflineDataset(tiny_greedy_dataset), 0, shuffle=False))


def test_waypoint_indices_and_sequences_by_hand():
    assert waypoint_indices(10, 4).tolist() == [0, 4, 8, 10]
    assert waypoint_indices(8, 4).tolist() == [0, 4, 8]
    assert waypoint_indices(3, 8).tolist() == [0, 3]
    assert waypoint_indices(5, 1).tolist() == [0, 1, 2, 3, 4, 5]
    with pytest.raises(ValueError):
        waypoint_indices(5, 0)
    observations = [{"t": t} for t in range(11)]
    sequence = EpisodeSequence(observations, np.arange(10), np.arange(10, dtype=np.float32), True)
    kept = waypoint_sequence(sequence, 4)
    assert [o["t"] for o in kept.observations] == [0, 4, 8, 10]
    assert kept.actions.tolist() == [0, 0, 0] and kept.terminated
    # rewards summed between waypoints: 0+1+2+3, 4+...+7, 8+9
    assert kept.rewards.tolist() == [6.0, 22.0, 17.0]
    lazy = waypoint_sequence(EpisodeSequence(lambda: observations, np.arange(10), np.zeros(10), False), 4)
    assert not lazy.built and len(lazy.actions) == 3 and [o["t"] for o in lazy.observations] == [0, 4, 8, 10]


@torch.no_grad()
def test_waypoint_loss_matches_a_step_by_step_reference(episodes):
    every = 3
    chosen = [waypoint_sequence(episode, every) for episode in episodes[:3]]
    torch.manual_seed(2)
    net = CatnippNet()
    terms = waypoint_losses(net, make_sequence_batch(chosen))
    reference = []
    for sequence in chosen:
        hidden, cell = net.initial_state(1)
        observations = sequence.observations
        for obs, following in zip(observations[:-1], observations[1:]):
            x = observations_to_input([obs], hidden, cell)
            out = net.trunk(x)
            hidden, cell = out.hidden, out.cell
            current, target = int(obs["current_node"]), int(following["current_node"])
            if target == current:
                continue
            scores = net.pointer.scores(out.decision, net.trunk.node_embeddings(x))[0].tolist()
            logits = {j: 10.0 * math.tanh(s) for j, s in enumerate(scores) if j != current}
            top = max(logits.values())
            log_sum = top + math.log(sum(math.exp(v - top) for v in logits.values()))
            reference.append(-(logits[target] - log_sum))
    assert len(reference) >= 6
    # summed over the decisions with a target and divided by all of them (a skipped one adds 0)
    decisions = sum(len(sequence.actions) for sequence in chosen)
    assert terms["nll"].item() == pytest.approx(sum(reference) / decisions, rel=1e-5)
    assert terms["loss"].item() == terms["nll"].item()


def test_waypoint_steps_are_checked():
    with pytest.raises(ConfigError, match="waypoint_steps"):
        BCConfig(waypoint_steps=-1).validate()
    with pytest.raises(ConfigError, match="waypoint_steps"):
        BCConfig(waypoint_steps=2.5).validate()
    for clash in ({"actions": "solver"}, {"score_temperature": 0.05}, {"score_loss": "logit_mse"}, {"task": "fruit3d"}):
        with pytest.raises(ConfigError, match="waypoint_steps"):
            BCConfig(waypoint_steps=4, **clash).validate()


@pytest.fixture(scope="module")
def waypoint_run(tiny_greedy_dataset, tmp_path_factory):
    run = tmp_path_factory.mktemp("waypoint") / "run"
    config = BCConfig(epochs=2.0, batch_transitions=4, lr=1e-3, waypoint_steps=3)
    return run, train_offline("bc", tiny_greedy_dataset, run, config=config, progress=False)


def test_a_waypoint_training_counts_decisions_and_lowers_its_loss(waypoint_run, episodes):
    import csv

    from offripp.nets.checkpoint import load_checkpoint

    run, model = waypoint_run
    decisions = sum(len(waypoint_indices(len(e.actions), 3)) - 1 for e in episodes)
    payload = load_checkpoint(model)
    assert payload["config"]["waypoint_steps"] == 3 and payload["transitions"] == 2 * decisions
    with (run / "log.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert int(rows[-1]["transitions"]) == 2 * decisions
    assert all(math.isfinite(float(row["nll"])) for row in rows)


def test_the_waypoint_loss_falls_on_a_fixed_batch(episodes):
    batch = make_sequence_batch([waypoint_sequence(episode, 3) for episode in episodes[:4]])
    torch.manual_seed(0)
    net = CatnippNet()
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    initial = waypoint_losses(net, batch)["nll"].item()
    for _ in range(20):
        loss = waypoint_losses(net, batch)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert waypoint_losses(net, batch)["nll"].item() < 0.9 * initial  # a clear decrease, not noise


def _instance_env(seed: int, budget: float) -> LightIntensityEnv:
    instance = Instance.sample(seed, 30, budget=budget, start=(0, 0), destination=(1, 1))
    return LightIntensityEnv.from_instance(instance, invalid_action="raise", include_pos_encoding=True)


def _play(planner, env):
    obs, _ = env.reset()
    planner.reset(obs, env)
    nodes, done = [int(obs["current_node"])], False
    while not done:
        obs, _, terminated, truncated, _ = env.step(planner.act(obs))
        nodes.append(int(obs["current_node"]))
        done = terminated or truncated
    return nodes, terminated


def test_the_waypoint_planner_plays_feasible_episodes_with_few_decisions(waypoint_run, tiny_greedy_dataset):
    run, _ = waypoint_run
    for seed, budget in ((0, 2.2), (1, 3.0), (2, 4.0)):
        planner = make_planner(f"waypoint:{run}", task="light")
        routes = []
        decide = planner._decide

        def recording(obs, cur, decide=decide, routes=routes):
            routes.append(decide(obs, cur))
            return routes[-1]

        planner._decide = recording
        env = _instance_env(seed, budget)
        nodes, terminated = _play(planner, env)
        assert terminated and nodes[-1] == 0  # reached the destination within the budget
        assert env.remaining_budget >= 0.0
        # one network decision per waypoint: the robot drives each route to its end, and the
        # next route starts where the last one ended
        assert planner.decisions == len(routes) >= 1
        driven = [routes[0][0]] + [node for route in routes for node in route[1:]]
        assert driven == nodes
        again = make_planner(f"waypoint:{run}", task="light")
        assert _play(again, _instance_env(seed, budget))[0] == nodes  # deterministic
    plain = run.parent / "plain"
    train_offline("bc", tiny_greedy_dataset, plain, config=BCConfig(epochs=0.2, batch_transitions=8), progress=False)
    # BC's registered spec of a run follows its training targets
    assert (ALGORITHMS["bc"].planner(run), ALGORITHMS["bc"].planner(plain)) == (f"waypoint:{run}", f"bc:{plain}")
    with pytest.raises(CheckpointError, match="not trained with waypoint targets"):  # a next-move model
        make_planner(f"waypoint:{plain}", task="light")
    with pytest.raises(UnsupportedTaskError, match="fruit3d"):
        make_planner(f"waypoint:{run}", task="fruit3d")
    # its pointer scores nodes, not slots: no next-move planner (nor export or collection) loads it
    with pytest.raises(CheckpointError, match="play it as waypoint:"):
        make_planner(f"bc:{run}", task="light")
    with pytest.raises(CheckpointError, match="play it as waypoint:"):
        load_catnipp(run / "model.pt")


def test_rows_embeddings_are_node_embeddings_at_those_rows(episodes):
    """Any node rows (here the reachable-node candidates of the waypoint planner), with and
    without the row restriction, and forward_with_nodes against forward and node_embeddings."""
    torch.manual_seed(4)
    net = CatnippNet()
    obs = episodes[0].observations[2]
    x = observations_to_input([obs], *net.initial_state(1))
    everything = net.trunk.node_embeddings(x)
    n = everything.shape[1]
    rows = torch.tensor([[5, 0, 17, 3, 3, n - 1]])
    expected = everything[:, rows[0]]
    assert torch.allclose(net.trunk.rows_embeddings(x, rows), expected, rtol=1e-5, atol=1e-6)
    all_rows = torch.arange(n)[None, :]
    assert torch.allclose(net.trunk.rows_embeddings(x, all_rows), everything, rtol=1e-5, atol=1e-6)  # m >= n
    out, nodes = net.trunk.forward_with_nodes(x, rows)
    plain = net.trunk(x)
    assert torch.allclose(nodes, expected, rtol=1e-5, atol=1e-6)
    for name in ("decision", "hidden", "cell"):
        assert torch.allclose(getattr(out, name), getattr(plain, name), rtol=1e-5, atol=1e-6)


def test_micro_batches_give_the_waypoint_loss_of_the_whole_batch(episodes):
    """The fit loop's micro-batches (one episode each, summed and divided by the batch's
    decisions) add up to the whole batch's loss: the same denominator either way."""
    chosen = [waypoint_sequence(episode, 3) for episode in episodes[:4]]
    torch.manual_seed(5)
    net = CatnippNet()
    whole = waypoint_losses(net, make_sequence_batch(chosen))["nll"].item()
    decisions = sum(len(one.actions) for one in chosen)
    parts = sum(waypoint_losses(net, make_sequence_batch([one]), normalizer=decisions)["nll"].item() for one in chosen)
    assert parts == pytest.approx(whole, rel=1e-5)


def test_the_exported_waypoint_network_plays_the_same_episodes_on_onnxruntime(waypoint_run, tmp_path):
    """offripp export writes a waypoint graph (every node's score); waypoint:MODEL.onnx plays
    it on onnxruntime, node for node the PyTorch planner's episodes."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    run, _ = waypoint_run
    model = export_onnx(run, tmp_path / "waypoint.onnx")
    stats = check_export(run, model, episodes=2, budget=3.0, num_nodes=30)
    assert stats["decisions"] > 2 and stats["different_actions"] == 0
    assert stats["max_rel_score"] < 1e-4
    for seed, budget in ((0, 2.2), (1, 3.0), (2, 4.0)):
        in_torch = _play(make_planner(f"waypoint:{run}", task="light"), _instance_env(seed, budget))
        exported = make_planner(f"waypoint:{model}", task="light")
        assert exported.name == f"waypoint:{model}"
        assert _play(exported, _instance_env(seed, budget)) == in_torch
    # each runtime refuses the other kind of export
    with pytest.raises(ValueError, match="play it as waypoint:"):
        OnnxPlanner(model)
    plain_model = export_onnx("models/light/catnipp-expert.pt", tmp_path / "expert.onnx")
    with pytest.raises(ValueError, match="not a waypoint network"):
        OnnxWaypointNetwork(plain_model)


def test_legs_avoiding_the_destination_drop_exactly_its_incoming_edges():
    env = _instance_env(3, 3.0)
    env.reset()
    graph = env.graph
    full = graph.adjacency.toarray()
    avoiding = graph.adjacency_avoiding_destination.toarray()
    n, k = graph.num_nodes, graph.k
    # every node's k - 1 nearest other nodes, at their Euclidean distance, no self-loops
    assert graph.adjacency.nnz == n * (k - 1) and not np.diag(full).any()
    for i in (0, 1, n - 1):
        for j in np.flatnonzero(full[i]):
            assert math.isclose(full[i, j], float(np.linalg.norm(graph.coords[i] - graph.coords[j])), rel_tol=1e-12)
    assert not avoiding[:, 0].any() and full[:, 0].any()
    np.testing.assert_array_equal(avoiding[:, 1:], full[:, 1:])


def test_the_waypoint_graph_scores_every_node_as_the_pointer_does(waypoint_run, episodes):
    """The export's rewrite E_j . (W_k (q W_q)) / sqrt(D) against PointerHead.scores of the
    decision and every node's embedding, in PyTorch."""
    run, _ = waypoint_run
    net = load_catnipp(run / "model.pt", "light", waypoints=True)
    obs = episodes[0].observations[3]
    x = observations_to_input([obs], *net.initial_state(1))
    with torch.no_grad():
        scores, hidden, cell = WaypointGraph(net)(*[getattr(x, name) for name in INPUT_NAMES])
        out = net.trunk(x)
        expected = net.pointer.scores(out.decision, net.trunk.node_embeddings(x))
    assert scores.shape == (1, len(obs["node_features"]))
    assert torch.allclose(scores, expected, rtol=1e-5, atol=1e-6)
    assert torch.allclose(hidden, out.hidden, atol=1e-6) and torch.allclose(cell, out.cell, atol=1e-6)


def test_a_masked_next_move_falls_back_to_the_shortest_way_home(waypoint_run):
    """Where float rounding at the budget's end masks the route's next move, the planner
    takes the allowed move with the shortest way home and re-decides, instead of failing."""
    run, _ = waypoint_run
    planner = make_planner(f"waypoint:{run}", task="light")
    env = _instance_env(5, 3.0)
    obs, _ = env.reset()
    planner.reset(obs, env)
    first = planner.act(obs)
    route = list(planner.route)
    blocked = dict(obs, action_mask=np.array(obs["action_mask"]))
    blocked["action_mask"][first] = 0  # as if rounding masked it
    cur = int(obs["current_node"])
    planner.route = route
    slot = planner.act(blocked)
    row, allowed = obs["neighbors"][cur], blocked["action_mask"] > 0
    home = env.graph.edge_lengths[cur] + np.asarray(env.graph.to_destination)[row]
    assert slot != first and allowed[slot] and home[slot] == home[allowed].min()
    assert planner.route == []  # the next act decides afresh
    with pytest.raises(RuntimeError, match="no move is allowed"):
        planner.route = route
        planner.act(dict(obs, action_mask=np.zeros_like(obs["action_mask"])))
