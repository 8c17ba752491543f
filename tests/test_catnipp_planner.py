"""A trained CAtNIPP checkpoint as a planner and through the command line: full episodes in
greedy and sample mode, seeded sampling, ``offripp evaluate`` with a checkpoint, clear errors
for missing or corrupt checkpoints, and ``offripp train`` / ``--resume`` / ``plot``."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from offripp.algos.ppo import ppo_preset, train_ppo
from offripp.cli import main
from offripp.envs.light import LightIntensityEnv
from offripp.eval.results import read_results_csv
from offripp.nets import observations_to_input
from offripp.nets.checkpoint import CheckpointError
from offripp.planners import make_planner
from offripp.planners.catnipp import CatnippPlanner


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """One PPO round on tiny graphs: a real training checkpoint (optimizer and all)."""
    config = ppo_preset("quick").replace(total_episodes=16, episodes_per_round=8, nodes_range=(30, 40),
                                         batch_size=32, epochs=1, snapshot_every=8)
    return train_ppo(config, tmp_path_factory.mktemp("ppo") / "run", progress=False, max_rounds=1)


def play(planner, seed: int, num_nodes: int = 40, budget: float = 3.0) -> tuple[list[int], dict]:
    env = LightIntensityEnv(num_nodes=num_nodes, budget=budget, start=(0.0, 0.0), destination=(1.0, 1.0),
                            invalid_action="raise")
    obs, info = env.reset(seed=seed)
    planner.reset(obs, env)
    while True:
        obs, _, terminated, truncated, info = env.step(planner.act(obs))
        if terminated or truncated:
            return list(env.route), info


# ---------------------------------------------------------------- the planner
def test_greedy_plays_full_episodes(checkpoint):
    planner = make_planner(f"catnipp:{checkpoint}", seed=3)
    assert isinstance(planner, CatnippPlanner) and planner.mode == "greedy"
    assert planner.name == f"catnipp:{checkpoint}"
    for seed in (0, 1):
        route, info = play(planner, seed)
        assert info["success"] and route[0] == 1 and route[-1] == 0
        assert info["remaining_budget"] >= 0
        # Greedy ignores the seed and is repeatable.
        assert play(make_planner(f"catnipp:{checkpoint}", seed=99), seed)[0] == route


def test_greedy_takes_the_arg_max_and_carries_the_lstm_state(checkpoint):
    planner = CatnippPlanner(checkpoint)
    env = LightIntensityEnv(num_nodes=40, budget=3.0, start=(0.0, 0.0), destination=(1.0, 1.0),
                            invalid_action="raise")
    obs, _ = env.reset(seed=4)
    planner.reset(obs, env)
    assert torch.equal(planner.hidden, torch.zeros(1, 128))
    hidden, cell = planner.net.initial_state(1)
    for _ in range(3):
        with torch.no_grad():
            log_probs, _, out = planner.net(observations_to_input([obs], hidden, cell))
        action = planner.act(obs)
        assert action == int(torch.argmax(log_probs[0])) and obs["action_mask"][action]
        torch.testing.assert_close(planner.hidden, out.hidden)
        hidden, cell = out.hidden, out.cell
        obs, _, terminated, _, _ = env.step(action)
        if terminated:
            break
    assert not torch.equal(planner.hidden, torch.zeros(1, 128))


def test_sample_mode_plays_full_episodes_and_is_seeded(checkpoint):
    spec = f"catnipp:path={checkpoint},mode=sample"
    routes = {}
    for seed in range(4):
        planner = make_planner(spec, seed=seed)
        assert planner.mode == "sample" and planner.seed == seed
        route, info = play(planner, seed=0)
        assert info["success"] and route[-1] == 0
        routes[seed] = route
        assert play(planner, seed=0)[0] == route, "reset must restart the planner's generator"
        assert play(make_planner(spec, seed=seed), seed=0)[0] == route
    assert len({tuple(r) for r in routes.values()}) >= 2, "different seeds should sample different routes"


def test_snapshot_loads_and_bad_options(checkpoint):
    snapshot = checkpoint.parent / "snapshots" / "ep000008.pt"
    assert play(make_planner(f"catnipp:{snapshot}"), seed=0)[1]["success"]
    with pytest.raises(ValueError, match="mode"):
        make_planner(f"catnipp:path={checkpoint},mode=best")
    with pytest.raises(CheckpointError, match="nonexistent"):
        make_planner("catnipp:/nonexistent/model.pt")


# ---------------------------------------------------------------- offripp evaluate
def test_cli_evaluate_with_checkpoint(checkpoint, tmp_path, capsys):
    out = tmp_path / "eval"
    method = f"catnipp:{checkpoint}"
    code = main(["evaluate", "--methods", "greedy", method, "--nodes", "40", "--budgets", "3", "--episodes", "2",
                 "--workers", "1", "--quiet", "--out", str(out)])
    stdout, stderr = capsys.readouterr()
    assert code == 0, stderr
    assert method in stdout and "results.csv" in stdout
    rows = read_results_csv(out / "results.csv")
    assert [(r.method, r.episode) for r in rows] == [("greedy", 0), ("greedy", 1), (method, 0), (method, 1)]
    assert all(r.success and r.budget == 3.0 and r.steps >= 1 for r in rows)
    assert len(list((out / "pictures").glob("*.png"))) == 2


def _corrupt(tmp_path: Path) -> Path:
    path = tmp_path / "corrupt.pt"
    path.write_bytes(np.random.default_rng(1).bytes(2048))
    return path


@pytest.mark.parametrize("which", ["missing", "corrupt", "truncated"])
def test_cli_evaluate_bad_checkpoint_exits_2(checkpoint, tmp_path, capsys, which):
    if which == "missing":
        path = Path("/nonexistent.pt")
    elif which == "corrupt":
        path = _corrupt(tmp_path)
    else:
        path = tmp_path / "truncated.pt"
        data = checkpoint.read_bytes()
        path.write_bytes(data[: len(data) // 3])
    out = tmp_path / "eval"
    code = main(["evaluate", "--methods", "greedy", f"catnipp:{path}", "--nodes", "40", "--episodes", "1",
                 "--workers", "1", "--quiet", "--out", str(out)])
    stdout, stderr = capsys.readouterr()
    assert code == 2
    assert stderr.startswith("offripp: error:") and str(path) in stderr
    assert "Traceback" not in stderr and stdout == ""
    assert not out.exists(), "nothing may run before the methods are validated"


# ---------------------------------------------------------------- offripp train / plot
def test_cli_train_resume_and_plot(tmp_path, capsys):
    run = tmp_path / "run"
    # Two quick rounds of 16 episodes: stop after the first, then resume the second.
    assert main(["train", "--preset", "quick", "--episodes", "32", "--out", str(run), "--max-rounds", "1",
                 "--quiet"]) == 0
    with (run / "log.csv").open() as handle:
        assert [r["round"] for r in csv.DictReader(handle)] == ["1"]
    assert main(["train", "--resume", str(run), "--quiet"]) == 0
    with (run / "log.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert [(r["round"], r["episodes"]) for r in rows] == [("1", "16"), ("2", "32")]
    assert int(rows[-1]["updates"]) > int(rows[0]["updates"]) > 0, "the quick preset must actually train"
    assert sorted(p.name for p in (run / "snapshots").iterdir()) == ["ep000032.pt"]
    assert main(["plot", str(run)]) == 0
    stdout = capsys.readouterr().out
    assert f"checkpoint: {run / 'last.pt'}" in stdout and "learning_curve.png" in stdout
    with Image.open(run / "learning_curve.png") as image:
        assert image.format == "PNG" and image.size[0] > 100
    # Several runs: one comparison figure (here the run against a copy of itself).
    twin = tmp_path / "twin"
    twin.mkdir()
    (twin / "log.csv").write_text((run / "log.csv").read_text())
    assert main(["plot", str(run), str(twin), "--label", "a", "b", "--out", str(tmp_path / "cmp.png")]) == 0
    with Image.open(tmp_path / "cmp.png") as image:
        assert image.format == "PNG" and image.size[0] > image.size[1]
    assert main(["plot", str(run), str(twin), "--label", "only-one"]) == 2
    # A second new run into the same folder is refused (exit 2, names --resume).
    assert main(["train", "--preset", "quick", "--episodes", "32", "--out", str(run), "--quiet"]) == 2
    assert "--resume" in capsys.readouterr().err
