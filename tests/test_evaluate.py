"""The evaluation runner: results.csv contract, summary, saved config, pictures, determinism
across executors and calls, and the ``offripp evaluate`` command."""

from __future__ import annotations

import dataclasses
import itertools

import pytest
from PIL import Image

from offripp.cli import main
from offripp.config import ConfigError, EvalConfig, LightConfig
from offripp.eval.results import RESULT_COLUMNS, EpisodeResult, read_results_csv
from offripp.eval.runner import evaluate, method_slug

TIMING_FIELDS = {"planning_time_s", "env_time_s"}
HEADER = "method,budget,episode,seed,cov_trace,rmse,success,planning_time_s,steps"
USER_SPEC = "offripp.planners.greedy:GreedyPlanner"  # a module:Class spec (dots and a colon)


def quality(row: EpisodeResult) -> dict:
    """Every field except the wall-clock timings."""
    return {k: v for k, v in dataclasses.asdict(row).items() if k not in TIMING_FIELDS}


def small_config(**changes) -> EvalConfig:
    base = EvalConfig(methods=["greedy", USER_SPEC], budgets=[3.5, 4.0], episodes=2, seed=0,
                      env=LightConfig(num_nodes=40), workers=1, pictures=True, gif=False)
    return base.replace(**changes)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One evaluation with pictures into a folder, shared by the tests below."""
    out = tmp_path_factory.mktemp("evaluate")
    config = small_config()
    rows = evaluate(config, out_dir=out, progress=False)
    return config, rows, out


def test_one_row_per_method_budget_episode(run):
    config, rows, _ = run
    keys = [(r.method, r.budget, r.episode) for r in rows]
    expected = list(itertools.product(config.methods, config.budgets, range(config.episodes)))
    assert keys == expected  # also the documented order: method order, budget, episode
    assert all(type(r.budget) is float for r in rows)


def test_rows_are_sane(run):
    _, rows, _ = run
    for row in rows:
        assert row.success is True  # greedy always reaches the destination at a feasible budget
        assert 0.0 <= row.cov_trace <= 900.0
        assert row.rmse >= 0.0
        assert row.remaining_budget >= 0.0
        assert row.path_length <= row.budget + 1e-9
        assert row.path_length + row.remaining_budget == pytest.approx(row.budget)
        assert row.steps >= 1
        assert row.planning_time_s >= 0.0 and row.env_time_s >= 0.0
    # Both specs are the same greedy planner: identical quality, timings aside.
    by_method = {m: [quality(r) | {"method": "", "picture": ""} for r in rows if r.method == m]
                 for m in ("greedy", USER_SPEC)}
    assert by_method["greedy"] == by_method[USER_SPEC]
    # Same instance seed for the same episode index at every budget and for every method.
    assert {(r.episode, r.seed) for r in rows} == {(0, rows[0].seed), (1, rows[1].seed)}


def test_results_csv(run):
    _, rows, out = run
    lines = (out / "results.csv").read_text().splitlines()
    assert lines[0].startswith(HEADER)
    assert lines[0].split(",")[:9] == RESULT_COLUMNS
    assert len(lines) == 1 + len(rows)
    assert read_results_csv(out / "results.csv") == rows


def test_summary_mentions_every_method_and_budget(run):
    config, _, out = run
    summary = (out / "summary.md").read_text()
    for method in config.methods:
        for budget in config.budgets:
            assert f"| {method} | {budget:g} |" in summary
    assert "final Tr(P)" in summary


def test_config_saved_next_to_results(run):
    config, _, out = run
    assert EvalConfig.load(out / "config.json") == config


def test_pictures_for_episode_zero(run):
    config, rows, out = run
    pictures = sorted(p.name for p in (out / "pictures").iterdir())
    expected = sorted(f"{method_slug(m)}_B{b:g}_ep0.png" for m in config.methods for b in config.budgets)
    assert pictures == expected  # one per method and budget; budgets 3.5 and 4 do not collide
    for row in rows:
        if row.episode == 0:
            assert row.picture and (out / "pictures" / row.picture.rsplit("/", 1)[-1]).exists()
            with Image.open(row.picture) as image:
                assert image.format == "PNG"
        else:
            assert row.picture == ""
    assert not list((out / "pictures").glob("*.gif"))


def test_gif(tmp_path):
    config = small_config(methods=["greedy"], budgets=[3.0], episodes=1, pictures=False, gif=True)
    evaluate(config, out_dir=tmp_path, progress=False)
    files = sorted(p.name for p in (tmp_path / "pictures").iterdir())
    assert files == ["greedy_B3_ep0.gif"]
    with Image.open(tmp_path / "pictures" / files[0]) as image:
        assert image.format == "GIF"
        assert getattr(image, "n_frames", 1) > 1


def test_workers_and_repeated_calls_agree(run):
    config, rows, _ = run
    in_process = evaluate(config.replace(pictures=False), out_dir=None, progress=False)
    again = evaluate(config.replace(pictures=False), out_dir=None, progress=False)
    two_workers = evaluate(config.replace(pictures=False, workers=2), out_dir=None, progress=False)
    assert [quality(r) for r in in_process] == [quality(r) for r in again]  # bit-identical
    assert [quality(r) for r in two_workers] == [quality(r) for r in in_process]
    # And the same as the run that wrote pictures, apart from the picture path.
    assert [quality(r) | {"picture": ""} for r in rows] == [quality(r) for r in in_process]


def test_seed_changes_the_instances():
    config = small_config(methods=["greedy"], budgets=[4.0], episodes=1, pictures=False)
    a = evaluate(config, progress=False)[0]
    b = evaluate(config.replace(seed=5), progress=False)[0]
    assert a.seed != b.seed and a.cov_trace != b.cov_trace


def test_evaluate_rejects_unknown_method_before_work(tmp_path):
    from offripp.planners import UnknownMethodError

    with pytest.raises(UnknownMethodError, match="unknown method 'nope'"):
        evaluate(small_config(methods=["greedy", "nope"]), out_dir=tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------- the command
def test_cli_evaluate(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["evaluate", "--methods", "greedy", "--budgets", "3.5", "--episodes", "2", "--nodes", "40",
                 "--workers", "1", "--seed", "3", "--no-pictures", "--quiet", "--out", str(out)])
    stdout, stderr = capsys.readouterr()
    assert code == 0, stderr
    assert "| greedy | 3.5 | 2 |" in stdout
    assert "results.csv" in stdout
    rows = read_results_csv(out / "results.csv")
    assert [(r.method, r.budget, r.episode) for r in rows] == [("greedy", 3.5, 0), ("greedy", 3.5, 1)]
    assert all(r.success for r in rows)
    config = EvalConfig.load(out / "config.json")
    assert config.methods == ["greedy"] and config.budgets == [3.5] and config.episodes == 2
    assert config.seed == 3 and config.env.num_nodes == 40 and config.pictures is False
    assert not list((out / "pictures").iterdir())


@pytest.mark.parametrize("methods", [["nope"], ["greedy", "nope"], ["greedy:depth=3"]])
def test_cli_unknown_method(tmp_path, capsys, methods):
    out = tmp_path / "run"
    code = main(["evaluate", "--methods", *methods, "--nodes", "40", "--episodes", "1", "--workers", "1",
                 "--quiet", "--out", str(out)])
    stdout, stderr = capsys.readouterr()
    assert code == 2
    assert stderr.startswith("offripp: error:")
    assert methods[-1] in stderr
    assert "Traceback" not in stderr
    assert stdout == ""
    assert not out.exists()  # nothing was run or written


def test_cli_unknown_method_lists_known(tmp_path, capsys):
    main(["evaluate", "--methods", "nope", "--quiet", "--out", str(tmp_path / "run")])
    stderr = capsys.readouterr().err
    assert "unknown method 'nope'" in stderr and "greedy" in stderr


def test_pool_seeds_hand_computed():
    """Seed 0: instances 1, 3 (mean 2); seed 1: instance 8. Pooled over the three
    instances: mean 4, population std sqrt(((1-4)^2 + (3-4)^2 + (8-4)^2) / 3) = sqrt(26/3)."""
    from offripp.eval.tables import pool_seeds

    cell = pool_seeds({1: [8.0], 0: [1.0, 3.0]})
    assert cell.mean == pytest.approx(4.0) and cell.std == pytest.approx((26 / 3) ** 0.5)
    assert cell.instances == 3 and list(cell.seed_means) == [0, 1]
    assert cell.seed_means == {0: pytest.approx(2.0), 1: pytest.approx(8.0)}
    assert cell.markdown() == "4.00 ± 2.94 [2.00-8.00]"
    assert pool_seeds({0: [2.0, 4.0]}).markdown() == "3.00 ± 1.00"  # one seed: no range
    with pytest.raises(ValueError):
        pool_seeds({0: []})


def test_an_interrupted_evaluation_resumes_with_the_missing_episodes_only(run, tmp_path, monkeypatch):
    """A kill leaves results.partial.jsonl (header, finished episodes, maybe a torn line); the
    same call runs only what is missing and gives the uninterrupted run's rows. Another
    config's partial file is not mixed in."""
    import json

    import offripp.eval.runner as runner

    config, rows, _ = run
    config = config.replace(pictures=False)
    out = tmp_path / "eval"
    out.mkdir()
    header = runner._partial_header(config)
    finished = [dataclasses.asdict(row) | {"picture": ""} for row in rows[:3]]
    (out / runner.PARTIAL_RESULTS).write_text("\n".join(json.dumps(item) for item in [header, *finished])
                                              + '\n{"method": "gre')  # the torn line of a kill
    played = []
    real = runner.run_episode
    monkeypatch.setattr(runner, "run_episode", lambda task: played.append(task) or real(task))
    resumed = evaluate(config, out_dir=out, progress=False)
    assert len(played) == len(rows) - 3
    assert {(t.method, t.budget, t.episode) for t in played}.isdisjoint(
        {(r.method, r.budget, r.episode) for r in rows[:3]})
    assert [quality(r) | {"picture": ""} for r in rows] == [quality(r) for r in resumed]
    assert [quality(r) for r in read_results_csv(out / "results.csv")] == [quality(r) for r in resumed]
    assert not (out / runner.PARTIAL_RESULTS).exists()

    # a partial file of other settings is refused, not discarded: its episodes stay
    other = tmp_path / "other"
    other.mkdir()
    text = "\n".join(json.dumps(item) for item in [runner._partial_header(config.replace(seed=5)), *finished]) + "\n"
    (other / runner.PARTIAL_RESULTS).write_text(text)
    played.clear()
    with pytest.raises(ConfigError, match=r"other settings \(differs in seed\)"):
        evaluate(config, out_dir=other, progress=False)
    assert not played and (other / runner.PARTIAL_RESULTS).read_text() == text


def test_a_resume_keeps_each_methods_episodes_when_methods_are_added_and_reads_an_older_header(run, tmp_path,
                                                                                             monkeypatch):
    """Episodes are seeded one by one, so an interrupted evaluation of one method resumed
    with one more method plays only the new method's episodes and the first method's
    missing ones; a header written by an older offripp (the whole config, digests as a list)
    is read the same way."""
    import json

    import offripp.eval.runner as runner

    config, rows, _ = run
    config = config.replace(pictures=False)
    greedy_only = config.replace(methods=["greedy"])
    greedy_rows = [dataclasses.asdict(row) | {"picture": ""} for row in rows if row.method == "greedy"]
    legacy = greedy_only.to_dict()
    legacy.pop("workers")
    headers = {"current": runner._partial_header(greedy_only),
               "older": {"config": legacy, "weights": [runner.weights_digests("greedy")]}}
    real = runner.run_episode
    for name, header in headers.items():
        out = tmp_path / name
        out.mkdir()
        (out / runner.PARTIAL_RESULTS).write_text(
            "\n".join(json.dumps(item) for item in [header, *greedy_rows[:3]]) + "\n")
        played = []
        monkeypatch.setattr(runner, "run_episode", lambda task: played.append(task) or real(task))
        resumed = evaluate(config, out_dir=out, progress=False)
        expected = {(r.method, r.budget, r.episode) for r in rows} - {
            (r["method"], r["budget"], r["episode"]) for r in greedy_rows[:3]}
        assert {(t.method, t.budget, t.episode) for t in played} == expected, name
        assert [quality(r) | {"picture": ""} for r in rows] == [quality(r) for r in resumed], name
