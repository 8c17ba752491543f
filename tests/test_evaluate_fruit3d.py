"""Evaluation on the fruit3d task: protocol (same world per instance for every method and
budget), metrics against an independent recount, results.csv / summary / anchors, planner
support per task, old light files, and ``offripp evaluate --task fruit3d``.

Small and fast: lattice 8^3 x 4, two instances, budgets 2 and 3.
"""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest
from PIL import Image

from _helpers import shared_file  # tests/ is on sys.path under pytest
from offripp.cli import main
from offripp.config import ConfigError, EvalConfig, Fruit3DConfig, eval_preset
from offripp.eval.anchors import PUBLISHED_FRUIT3D, published
from offripp.eval.results import FRUIT3D_COLUMNS, RESULT_COLUMNS, EpisodeResult, read_results_csv, write_results_csv
from offripp.eval.runner import (
    evaluate,
    evaluation_fruit3d_env,
    method_slug,
)
from offripp.planners import GreedyPlanner, UnsupportedTaskError, validate_method

TIMING_FIELDS = {"planning_time_s", "env_time_s"}
SMALL = Fruit3DConfig(lattice_size=8)


def quality(row: EpisodeResult) -> dict:
    """Every field except the wall-clock timings and the picture path."""
    return {k: v for k, v in dataclasses.asdict(row).items() if k not in TIMING_FIELDS | {"picture"}}


def small_config(**changes) -> EvalConfig:
    base = EvalConfig(task="fruit3d", fruit3d=SMALL, methods=["greedy", "random"], budgets=[2.0, 3.0],
                      episodes=2, seed=0, workers=1, pictures=True, gif=False)
    return base.replace(**changes)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One fruit3d evaluation with pictures into a folder, shared by the tests below."""
    out = tmp_path_factory.mktemp("evaluate-fruit3d")
    config = small_config()
    return config, evaluate(config, out_dir=out, progress=False), out


# ---------------------------------------------------------------- protocol
def test_one_row_per_method_budget_episode(run):
    config, rows, _ = run
    assert [(r.method, r.budget, r.episode) for r in rows] == [
        (m, b, e) for m in config.methods for b in config.budgets for e in range(config.episodes)]


def test_rows_identical_across_worker_counts(run):
    config, rows, _ = run
    expected = [quality(r) for r in rows]
    for workers in (0, 1, 2):
        again = evaluate(config.replace(workers=workers, pictures=False), progress=False)
        assert [quality(r) for r in again] == expected, f"workers={workers}"


def test_same_world_for_every_budget_and_method(run):
    _, rows, _ = run
    # In the rows: one seed and one world size per instance, whatever the method and budget.
    for episode in (0, 1):
        group = {(r.seed, r.fruit_voxels, r.fruits_sampled) for r in rows if r.episode == episode}
        assert len(group) == 1
    # In the env: the budget option does not touch the world draw (nor the first graph).
    worlds = {}
    for budget in (2.0, 3.0, 10.0):
        env, obs, info = evaluation_fruit3d_env(SMALL, budget, 0, base_seed=0)
        assert info["budget"] == budget
        worlds[budget] = (env.world.grid.copy(), obs["node_features"].copy())
    for grid, features in worlds.values():
        assert np.array_equal(grid, worlds[2.0][0]) and np.array_equal(features, worlds[2.0][1])
    # A reset without the option (budget drawn from the range after the world) agrees too.
    env, _, _ = evaluation_fruit3d_env(SMALL, 2.0, 0, base_seed=0)
    env.reset(seed=rows[0].seed)
    assert np.array_equal(env.world.grid, worlds[2.0][0])
    # Another instance is another world.
    other, _, _ = evaluation_fruit3d_env(SMALL, 2.0, 1, base_seed=0)
    assert not np.array_equal(other.world.grid, worlds[2.0][0])


def test_seed_changes_the_worlds():
    config = small_config(methods=["greedy"], budgets=[2.0], episodes=1, pictures=False)
    a = evaluate(config, progress=False)[0]
    b = evaluate(config.replace(seed=5), progress=False)[0]
    assert a.seed != b.seed and (a.fruit_voxels, a.fruits_sampled) != (b.fruit_voxels, b.fruits_sampled)


# ---------------------------------------------------------------- metrics
def test_row_invariants(run):
    _, rows, _ = run
    for row in rows:
        assert 0.0 <= row.detection_rate <= 1.0 and 0.0 <= row.detection_rate_reference <= 1.0
        assert row.detection_rate == row.fruits_detected / row.fruit_voxels
        assert row.detection_rate_reference == row.fruits_detected / row.fruits_sampled
        assert 0 <= row.fruits_detected <= row.fruit_voxels
        assert 200 <= row.fruits_sampled <= 249  # spec §1
        assert row.remaining_budget >= 0.0 and row.remaining_budget <= row.budget
        assert row.path_length <= row.budget + 1e-9  # yaw costs come on top of the distance
        assert row.success is True  # small budgets run out long before the 256-decision cap
        assert 1 <= row.steps < 256
        assert row.cov_trace >= 0.0 and row.rmse >= 0.0
        assert row.planning_time_s >= 0.0 and row.env_time_s > 0.0


def _recount_fruit_voxels(grid: np.ndarray, poses: np.ndarray) -> int:
    """Fruit voxels (value 2) inside at least one view, from the spec §3 closed form: the
    camera voxel floor(50 p); facing +axis, forward offsets f = 0..11, facing -axis, back
    offsets 1..12; a square of half-width min(11, (3f + 2) // 2) around the axis; indices
    0..49 visible (decision 3). Yaw 0 = +y, 1 = -y, 2 = -x, 3 = +x."""
    directions = {0: (1, 1), 1: (1, -1), 2: (0, -1), 3: (0, 1)}
    seen = set()
    for x, y, z, yaw in poses:
        camera = [min(int(np.floor(50 * c)), 49) for c in (x, y, z)]
        axis, sign = directions[int(yaw)]
        for f in range(12):
            along = f if sign > 0 else -(f + 1)
            w = min(11, (3 * f + 2) // 2)
            for s in range(-w, w + 1):
                for v in range(-w, w + 1):
                    voxel = list(camera)
                    voxel[axis] += along
                    voxel[1 - axis] += s
                    voxel[2] += v
                    if all(0 <= c < 50 for c in voxel):
                        seen.add(tuple(voxel))
    return sum(1 for voxel in seen if grid[voxel] == 2)


def test_detection_rate_matches_an_independent_recount(run):
    _, rows, _ = run
    for row in (r for r in rows if r.method == "greedy"):
        # Replay the same episode (greedy is deterministic, the env seeded as the runner does).
        env, obs, _ = evaluation_fruit3d_env(SMALL, row.budget, row.episode, base_seed=0)
        planner = GreedyPlanner()
        planner.reset(obs, env)
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(planner.act(obs))
            done = terminated or truncated
        assert info["fruits_detected"] == row.fruits_detected and info["steps"] == row.steps
        assert int(np.count_nonzero(env.world.grid == 2)) == row.fruit_voxels
        assert _recount_fruit_voxels(env.world.grid, env.measurement_poses) == row.fruits_detected


# ---------------------------------------------------------------- files
def test_results_csv_round_trip(run):
    _, rows, out = run
    header = (out / "results.csv").read_text().splitlines()[0].split(",")
    assert header[:9] == RESULT_COLUMNS
    assert header[-len(FRUIT3D_COLUMNS):] == FRUIT3D_COLUMNS
    assert read_results_csv(out / "results.csv") == rows


def test_light_results_csv_keeps_its_columns(tmp_path):
    """A light results.csv written before fruit3d existed still reads (fruit3d fields None),
    and one written now has exactly the old columns."""
    old_header = ("method,budget,episode,seed,cov_trace,rmse,success,planning_time_s,steps,env_time_s,"
                  "path_length,remaining_budget,episode_return,picture")
    old = tmp_path / "old.csv"
    old.write_text(old_header + "\ngreedy,6.0,0,101,21.75,0.0857,True,0.0005,57,0.0047,5.99,0.0062,2.388,p.png\n")
    (row,) = read_results_csv(old)
    assert row.cov_trace == 21.75 and row.steps == 57 and row.success is True and row.picture == "p.png"
    assert all(getattr(row, name) is None for name in FRUIT3D_COLUMNS)
    write_results_csv([row], tmp_path / "new.csv")
    assert (tmp_path / "new.csv").read_text().splitlines()[0] == old_header
    assert read_results_csv(tmp_path / "new.csv") == [row]


def test_summary_has_the_fruit3d_columns(run):
    config, rows, out = run
    summary = (out / "summary.md").read_text()
    for column in ("detection rate, % of fruit voxels", "detection rate, % of N", "success",
                   "planning time / traj. (s)", "GP/env update time (s)", "steps", "published, % of N (not ours)"):
        assert column in summary
    assert "final Tr(P)" not in summary
    for method in config.methods:
        for budget in config.budgets:
            assert f"| {method} | {budget:g} | {config.episodes} |" in summary
    greedy = [r for r in rows if r.method == "greedy" and r.budget == 2.0]
    mean = 100 * np.mean([r.detection_rate for r in greedy])
    std = 100 * np.std([r.detection_rate for r in greedy])
    assert f"| greedy | 2 | 2 | {mean:.2f} ± {std:.2f} |" in summary  # percent, population std
    # The published figures sit in their own table, with their denominator.
    assert "Published figures (not measured here)" in summary and "denominator N" in summary
    assert "64.66 ± 2.60" in summary and "61.48 ± 6.88" in summary
    assert "47.80" not in summary  # our own run of the reference's code is no published figure


def test_published_anchors():
    assert published("greedy", 10.0, task="fruit3d") == ["31.02 ± 13.82 (offripp-paper, 50 instances)"]
    assert published("random", 10, task="fruit3d") == []  # nothing published for random moves
    assert published("random", 8.0, task="fruit3d") == []
    assert published("greedy", 8.0) == ["65.00 ± 102.84 (offripp-paper)"]  # light unchanged
    reference = next(a for a in PUBLISHED_FRUIT3D if a.method == "reference-policy")
    runs = np.array([68.27, 62.25, 63.45])
    assert (reference.mean, reference.std) == (round(runs.mean(), 2), round(runs.std(), 2))


def test_paper_anchors_match_the_tex():
    """The fruit3d anchors equal the paper's Table II as printed in its source (the shared
    folder beside the checkout; a failure in CI if it is missing, a skip in a user's clone)."""
    tex = shared_file("seed/offripp-paper.tex").read_text()
    block = tex[tex.index(r"\label{tab:3D_results}"):]
    block = block[:block.index(r"\end{tabular}")].replace(r"\textbf{", "").replace("}", "")
    numbers = [(float(m), float(s)) for m, s in re.findall(r"(\d+\.\d+) ± (\d+\.\d+)", block)]
    assert numbers == [(a.mean, a.std) for a in PUBLISHED_FRUIT3D if a.source == "offripp-paper"]


def test_pictures_and_plot(run):
    config, rows, out = run
    pictures = sorted(p.name for p in (out / "pictures").iterdir())
    assert pictures == sorted(f"{method_slug(m)}_B{b:g}_ep0.png" for m in config.methods for b in config.budgets)
    for path in pictures:
        with Image.open(out / "pictures" / path) as image:
            assert image.format == "PNG" and image.size == (480, 480)  # the env's render() frame
    assert all(bool(r.picture) == (r.episode == 0) for r in rows)
    assert (out / "quality_vs_time.png").exists()
    assert EvalConfig.load(out / "config.json") == config


def test_gif(tmp_path):
    evaluate(small_config(methods=["greedy"], budgets=[2.0], episodes=1, pictures=False, gif=True),
             out_dir=tmp_path, progress=False)
    assert sorted(p.name for p in (tmp_path / "pictures").iterdir()) == ["greedy_B2_ep0.gif"]
    with Image.open(tmp_path / "pictures" / "greedy_B2_ep0.gif") as image:
        assert image.format == "GIF" and image.n_frames > 1


# ---------------------------------------------------------------- planners per task
# catnipp, offripp and bc are not here: they play runs of either task and check a run's task
# (tests/test_fruit3d_data.py).
@pytest.mark.parametrize("spec", ["raor", "raor:iterations=3"])
def test_light_only_planners_rejected_before_any_work(tmp_path, spec):
    with pytest.raises(UnsupportedTaskError, match=r"does not support task 'fruit3d'.*greedy, offripp, random"):
        evaluate(small_config(methods=["greedy", spec]), out_dir=tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
    validate_method("raor")  # light-only planners still work on light
    validate_method("greedy", task="fruit3d")


def test_cli_rejects_raor_on_fruit3d(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["evaluate", "--task", "fruit3d", "--methods", "greedy", "raor", "--quiet", "--out", str(out)])
    stdout, stderr = capsys.readouterr()
    assert code == 2 and "does not support task 'fruit3d'" in stderr and "greedy, offripp, random" in stderr
    assert "Traceback" not in stderr and stdout == "" and not out.exists()


@pytest.mark.parametrize("flags", [["--task", "fruit3d", "--nodes", "40"], ["--layout", "grid"],
                                   ["--lattice-size", "8"]])
def test_cli_refuses_the_other_tasks_flags(tmp_path, capsys, flags):
    code = main(["evaluate", *flags, "--quiet", "--out", str(tmp_path / "run")])
    assert code == 2 and "does not apply to --task" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_cli_refuses_a_task_that_contradicts_the_config_file(tmp_path, capsys):
    config = tmp_path / "light.json"
    EvalConfig(methods=["greedy"], episodes=1).save(config)
    code = main(["evaluate", "--config", str(config), "--task", "fruit3d", "--quiet", "--out", str(tmp_path / "run")])
    assert code == 2 and "is a light evaluation" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


# ---------------------------------------------------------------- configs
OLD_LIGHT_CONFIG = {  # an EvalConfig written before `task` and `fruit3d` existed (paper preset)
    "kind": "EvalConfig", "methods": ["greedy", "raor"], "budgets": [6.0, 8.0, 10.0], "episodes": 50, "seed": 0,
    "env": {"num_nodes": 400, "k": 20, "budget_range": [6.0, 8.0], "sample_length": 0.2, "max_steps": 256,
            "length_scale": 0.45, "alpha": 1e-10, "threshold": 0.4, "beta": 1.0, "measurement_noise_std": 0.0},
    "workers": 0, "pictures": True, "gif": False,
}


def test_old_light_config_loads(tmp_path):
    """An evaluation config from before ``task`` and the field order were recorded loads as
    the paper preset of the light task on the instances it was made with (blocked order)."""
    path = tmp_path / "config.json"
    path.write_text(json.dumps(OLD_LIGHT_CONFIG, indent=2))
    config = EvalConfig.load(path)
    assert config.task == "light" and config.fruit3d == Fruit3DConfig()
    paper = eval_preset("paper")
    assert config.env.field_order == "blocked" and paper.env.field_order == "interleaved"
    assert config == paper.replace(env=paper.env.replace(field_order="blocked"))


def test_config_task_validation(tmp_path):
    with pytest.raises(ConfigError, match=r"EvalConfig\.task must be one of light, fruit3d, got 'nope'"):
        EvalConfig(task="nope").validate()
    with pytest.raises(ConfigError, match=r"EvalConfig\.task: expected str"):
        EvalConfig.from_dict({"task": 3})
    with pytest.raises(ConfigError, match=r"Fruit3DConfig: unknown key"):
        EvalConfig.from_dict({"task": "fruit3d", "fruit3d": {"bogus": 1}})
    with pytest.raises(ConfigError, match=r"yaw_cost"):
        small_config(budgets=[0.01])
    config = small_config()
    assert EvalConfig.load(config.save(tmp_path / "c.json")) == config


def test_presets_for_both_tasks():
    for name, episodes in (("quick", 4), ("paper", 50)):
        light, fruit3d = eval_preset(name), eval_preset(name, "fruit3d")
        assert light.task == "light" and light.methods == ["greedy", "raor"]
        assert fruit3d.task == "fruit3d" and fruit3d.methods == ["greedy", "random"]
        assert light.episodes == fruit3d.episodes == episodes
        assert light.budgets == fruit3d.budgets == [6.0, 8.0, 10.0] and light.seed == fruit3d.seed
    with pytest.raises(ConfigError, match="unknown task"):
        eval_preset("quick", "nope")


# ---------------------------------------------------------------- the command
def test_cli_evaluate_fruit3d(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["evaluate", "--task", "fruit3d", "--lattice-size", "8", "--layout", "grid", "--budgets", "2",
                 "--episodes", "2", "--workers", "1", "--no-pictures", "--quiet", "--out", str(out)])
    stdout, stderr = capsys.readouterr()
    assert code == 0, stderr
    assert "| greedy | 2 | 2 |" in stdout and "| random | 2 | 2 |" in stdout and "% of N" in stdout
    assert {p.name for p in out.iterdir()} >= {"config.json", "results.csv", "summary.md"}
    config = EvalConfig.load(out / "config.json")
    assert config.task == "fruit3d" and config.methods == ["greedy", "random"]
    assert config.fruit3d.lattice_size == 8 and config.fruit3d.layout == "grid" and config.pictures is False
    rows = read_results_csv(out / "results.csv")
    assert [(r.method, r.budget, r.episode) for r in rows] == [("greedy", 2.0, 0), ("greedy", 2.0, 1),
                                                               ("random", 2.0, 0), ("random", 2.0, 1)]
    assert all(r.detection_rate is not None for r in rows)
    assert not list((out / "pictures").iterdir()) and not (out / "quality_vs_time.png").exists()
