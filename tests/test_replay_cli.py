"""``offripp instance`` and ``offripp replay``: a greedy route replays to the env's own
numbers, and every bad input exits 2 with an ``offripp: error:`` line and no traceback."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from offripp.cli import main
from offripp.envs.light import Instance, LightIntensityEnv
from offripp.envs.light.graph import PRMGraph
from offripp.envs.light.replay import RouteError, load_route, replay_route
from offripp.planners.greedy import GreedyPlanner

BUDGET = 4.0


def cli(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_error(capsys, argv, *fragments):
    code, out, err = cli(capsys, *argv)
    assert code == 2, (out, err)
    assert err.startswith("offripp: error:"), err
    assert "Traceback" not in err and "Traceback" not in out
    for fragment in fragments:
        assert fragment in err, err
    return err


def write_json(path, data):
    path.write_text(json.dumps(data))
    return path


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """An instance written by the CLI, and a greedy route driven on it with the env's numbers."""
    folder = tmp_path_factory.mktemp("replay")
    inst_path = folder / "inst.json"
    assert main(["instance", "--out", str(inst_path), "--nodes", "40", "--budget", str(BUDGET)]) == 0
    instance = Instance.from_json(inst_path)
    env = LightIntensityEnv.from_instance(instance)
    obs, info = env.reset()
    planner = GreedyPlanner()
    planner.reset(obs, env)
    traces, budgets, rmses = [env.cov_trace], [env.remaining_budget], [env.rmse]
    while True:
        obs, _, terminated, truncated, info = env.step(planner.act(obs))
        traces.append(info["cov_trace"])
        budgets.append(info["remaining_budget"])
        rmses.append(info["rmse"])
        if terminated or truncated:
            break
    assert terminated and env.route[-1] == 0 and env.route[0] == 1
    route_path = write_json(folder / "route.json", [int(v) for v in env.route])
    data = json.loads(inst_path.read_text())
    graph = PRMGraph(instance.node_coords, 20)
    return {"folder": folder, "instance_path": inst_path, "instance": instance, "data": data,
            "route": list(env.route), "route_path": route_path, "traces": traces, "budgets": budgets,
            "rmses": rmses, "graph": graph}


def test_instance_command(case, capsys, tmp_path):
    instance = case["instance"]
    assert instance.num_nodes == 42 and instance.budget == BUDGET
    assert instance.node_coords[0].tolist() == [1.0, 1.0] and instance.node_coords[1].tolist() == [0.0, 0.0]
    # the file records the draw order of its field (the instances' version): the reference's by default
    assert set(case["data"]) == {"node_coords", "field_means", "field_sigmas", "budget", "field_order"}
    assert case["data"]["field_order"] == "interleaved"
    code, out, err = cli(capsys, "instance", "--out", tmp_path / "again.json", "--nodes", 40, "--budget", BUDGET)
    assert code == 0 and "42 nodes" in out and err == ""
    assert json.loads((tmp_path / "again.json").read_text()) == case["data"]  # seeded
    cli(capsys, "instance", "--out", tmp_path / "ep1.json", "--nodes", 40, "--episode", 1)
    assert json.loads((tmp_path / "ep1.json").read_text())["node_coords"] != case["data"]["node_coords"]
    # --field-order blocked: offripp's earlier instance, the same roadmap, another field
    cli(capsys, "instance", "--out", tmp_path / "old.json", "--nodes", 40, "--budget", BUDGET, "--field-order", "blocked")
    old = json.loads((tmp_path / "old.json").read_text())
    assert old["field_order"] == "blocked" and old["node_coords"] == case["data"]["node_coords"]
    assert old["field_means"] != case["data"]["field_means"]


def test_replay_matches_the_env(case, capsys):
    code, out, err = cli(capsys, "replay", "--instance", case["instance_path"], "--route", case["route_path"])
    assert code == 0, err
    records = json.loads(out)
    route = case["route"]
    assert len(records) == len(route)
    assert [r["node"] for r in records] == route
    assert [r["step"] for r in records] == list(range(len(route)))
    assert records[0]["cov_trace"] == 900.0
    assert records[0]["remaining_budget"] == BUDGET
    assert "reward" not in records[0] and all("reward" in r for r in records[1:])
    assert [r["cov_trace"] for r in records] == case["traces"]
    assert [r["remaining_budget"] for r in records] == case["budgets"]
    assert [r["rmse"] for r in records] == pytest.approx(case["rmses"], rel=1e-12, abs=1e-15)
    remaining = [r["remaining_budget"] for r in records]
    assert all(b < a for a, b in zip(remaining, remaining[1:]))
    assert remaining[-1] >= 0.0
    counts = [r["num_measurements"] for r in records]
    assert counts[0] == 0 and counts == sorted(counts) and counts[-1] > 0


def test_replay_leading_start_is_optional(case):
    with_start = replay_route(case["instance"], case["route"])
    without = replay_route(case["instance"], case["route"][1:])
    assert with_start == without
    assert len(replay_route(case["instance"], [])) == 1


def test_replay_smaller_k(case, capsys, tmp_path):
    k = 12
    graph = PRMGraph(case["instance"].node_coords, k)
    assert graph.shortest[1, 0] < BUDGET  # the destination stays reachable with fewer slots
    first = int(graph.neighbors[1, 1])
    route = write_json(tmp_path / "r.json", [1, first])
    code, out, err = cli(capsys, "replay", "--instance", case["instance_path"], "--route", route, "--k", k)
    assert code == 0, err
    assert [r["node"] for r in json.loads(out)] == [1, first]


# ---------------------------------------------------------------- bad routes
def test_route_with_a_non_edge(case, capsys, tmp_path):
    neighbours = set(case["graph"].neighbors[1, 1:].tolist())
    stranger = next(v for v in range(2, 42) if v not in neighbours)
    route = write_json(tmp_path / "r.json", [1, stranger])
    assert_error(capsys, ["replay", "--instance", case["instance_path"], "--route", route],
                 "move 1:", f"1 -> {stranger} is not an edge")
    with pytest.raises(RouteError, match="not an edge"):
        replay_route(case["instance"], [1, stranger])


def test_route_that_overspends(case, capsys, tmp_path):
    shortest = float(case["graph"].shortest[1, 0])
    data = dict(case["data"], budget=shortest + 0.05)  # feasible instance, the long route is not
    instance = write_json(tmp_path / "tight.json", data)
    assert_error(capsys, ["replay", "--instance", instance, "--route", case["route_path"]],
                 "of budget", "is left")


def test_route_past_the_destination(case, capsys, tmp_path):
    route = write_json(tmp_path / "r.json", case["route"] + [case["route"][-2]])
    assert_error(capsys, ["replay", "--instance", case["instance_path"], "--route", route],
                 f"move {len(case['route'])}:", "after reaching the destination")


@pytest.mark.parametrize("bad", [42, 1000, -1])
def test_node_out_of_range(case, capsys, tmp_path, bad):
    route = write_json(tmp_path / "r.json", [1, bad])
    assert_error(capsys, ["replay", "--instance", case["instance_path"], "--route", route],
                 f"node index {bad} is out of range", "42 nodes")


@pytest.mark.parametrize("content", ['{"route": [1, 2]}', '[1, "2"]', "[1, 2.5]", "[true, 2]", '"1,2"', "3",
                                     "null"])
def test_route_not_a_list_of_ints(case, capsys, tmp_path, content):
    route = tmp_path / "r.json"
    route.write_text(content)
    assert_error(capsys, ["replay", "--instance", case["instance_path"], "--route", route],
                 "a route must be a JSON list of integer node indices")
    with pytest.raises(RouteError):
        load_route(route)


def test_route_not_json_or_missing(case, capsys, tmp_path):
    route = tmp_path / "r.json"
    route.write_text("[1, 2")
    assert_error(capsys, ["replay", "--instance", case["instance_path"], "--route", route], "not valid JSON")
    assert_error(capsys, ["replay", "--instance", case["instance_path"], "--route", tmp_path / "none.json"],
                 "route file not found")


# ---------------------------------------------------------------- bad instances
def _bad_instances(data):
    coords = data["node_coords"]
    return {
        "missing key": ({k: v for k, v in data.items() if k != "field_sigmas"}, "missing the key(s): field_sigmas"),
        "not an object": ([1, 2, 3], "must be a JSON object"),
        "wrong shape": (dict(data, node_coords=[c + [0.0] for c in coords]), "node_coords must be a list of [x, y]"),
        "ragged": (dict(data, node_coords=[coords[0], [0.5]] + coords[2:]), "node_coords"),
        "strings": (dict(data, field_means=[["a", "b"]]), "field_means"),
        "one node": (dict(data, node_coords=coords[:1]), "at least the destination and the start"),
        "negative sigma": (dict(data, field_sigmas=[[-0.1, 0.2]] + data["field_sigmas"][1:]),
                           "field_sigmas must all be positive"),
        "sigma count": (dict(data, field_sigmas=data["field_sigmas"][:-1]), "same length"),
        "budget string": (dict(data, budget="8"), "budget must be a number"),
    }


@pytest.mark.parametrize("name", ["missing key", "not an object", "wrong shape", "ragged", "strings", "one node",
                                  "negative sigma", "sigma count", "budget string"])
def test_malformed_instance(case, capsys, tmp_path, name):
    data, fragment = _bad_instances(case["data"])[name]
    instance = write_json(tmp_path / "bad.json", data)
    err = assert_error(capsys, ["replay", "--instance", instance, "--route", case["route_path"]], fragment)
    assert "bad.json" in err


def test_instance_not_json_or_missing(case, capsys, tmp_path):
    instance = tmp_path / "bad.json"
    instance.write_text("{\"node_coords\": [[0, 0]")
    assert_error(capsys, ["replay", "--instance", instance, "--route", case["route_path"]], "not valid JSON")
    assert_error(capsys, ["replay", "--instance", tmp_path / "none.json", "--route", case["route_path"]],
                 "instance file not found")


def test_k_larger_than_the_graph(case, capsys):
    assert_error(capsys, ["replay", "--instance", case["instance_path"], "--route", case["route_path"],
                          "--k", 100], "k = 100", "42")


def test_budget_too_small_to_reach_the_destination(case, capsys, tmp_path):
    shortest = float(case["graph"].shortest[1, 0])
    assert shortest >= np.sqrt(2.0) - 1e-12
    instance = write_json(tmp_path / "small.json", dict(case["data"], budget=1.0))
    assert_error(capsys, ["replay", "--instance", instance, "--route", case["route_path"]],
                 "budget 1.0000 is too small", "shortest path")


@pytest.mark.parametrize("budget", [0, -2.5])
def test_non_positive_budget(case, capsys, tmp_path, budget):
    instance = write_json(tmp_path / "zero.json", dict(case["data"], budget=budget))
    assert_error(capsys, ["replay", "--instance", instance, "--route", case["route_path"]],
                 "budget must be positive")
    assert_error(capsys, ["instance", "--out", tmp_path / "x.json", "--nodes", 40, "--budget", budget],
                 "budget must be positive")
    assert not (tmp_path / "x.json").exists()


def test_instance_command_bad_nodes(capsys, tmp_path):
    assert_error(capsys, ["instance", "--out", tmp_path / "x.json", "--nodes", 0], "num_nodes must be >= 1")


# ---------------------------------------------------------------- the installed entry point
def test_help_in_a_subprocess():
    result = subprocess.run([sys.executable, "-m", "offripp.cli", "--help"], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    for command in ("evaluate", "replay", "instance", "bench"):
        assert command in result.stdout
    assert result.stderr == ""


def test_every_subcommand_prints_its_help():
    # a help text with a bare '%' (argparse formats help strings) crashes --help; walk every
    # subcommand, nested ones too, and format its help
    import argparse

    from offripp.cli import build_parser

    def walk(parser: argparse.ArgumentParser, path: tuple[str, ...]):
        yield path, parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    yield from walk(sub, (*path, name))

    seen = 0
    for path, parser in walk(build_parser(), ()):
        text = parser.format_help()
        assert text.startswith("usage:"), path
        seen += 1
    assert seen > 20  # the commands and their verbs
