"""Instance-by-instance comparison with the CAtNIPP reference's published per-instance results
(offripp.eval.paired): the stored files, which method pairs with which file, when the
instances are the reference's, the paired statistics, and their place in ``offripp evaluate``."""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from offripp.config import LightConfig, EvalConfig
from offripp.eval.anchors import PUBLISHED
from offripp.eval.paired import (COMPARISON, GENERALIZATION, PUBLISHED_DIR, load_published, paired_rows,
                                 pairing_problem, reference_variant, summarise_pairs)
from offripp.eval.results import EpisodeResult
from offripp.eval.runner import evaluate
from offripp.eval.tables import summary_markdown

EXPERT = str(Path(__file__).resolve().parents[1] / "models" / "light" / "catnipp-expert.pt")


def test_published_files_hold_the_published_means():
    """The stored files are the reference's: their means are the figures of
    docs/design/catnipp-reference.md (§9.1/9.2, computed from the repository's CSVs) and of
    offripp.eval.anchors, with 50 instances x 1 run (generalization) or 30 x 10 (comparison)."""
    expected = {(GENERALIZATION, "greedy_400_20"): (24.75, 8.47, 4.67, 3.10),
                (GENERALIZATION, "ts_15_4_400_20"): (20.90, 7.86, 4.05, 2.72),
                (GENERALIZATION, "greedy_800_20"): (26.16, 7.67, 4.47, 2.85),
                (COMPARISON, "RAOr"): (26.80, 11.17, 6.28, 4.71),
                (COMPARISON, "greedy_800_20"): (24.93, 7.99, 4.32, 2.89)}
    for (study, variant), means in expected.items():
        for budget, mean in zip((6.0, 8.0, 10.0, 12.0), means):
            published = load_published(study, budget, variant)
            assert published.values.mean() == pytest.approx(mean, abs=0.005), (variant, budget)
            runs = 10 if variant == "RAOr" else 1
            assert published.values.shape == ((runs, 30) if study == COMPARISON else (1, 50))
    assert load_published(COMPARISON, 12.0, "RIG_tree").runs == 8  # catnipp-reference §9.1: 8 runs at B = 12
    for budget in (6.0, 8.0, 10.0):
        mean, std = PUBLISHED["catnipp"][("catnipp-greedy-400", budget)]
        values = load_published(GENERALIZATION, budget, "greedy_400_20").values
        assert (values.mean(), values.std()) == pytest.approx((mean, std), abs=0.005)
    assert load_published(GENERALIZATION, 7.0, "greedy_400_20") is None
    assert (PUBLISHED_DIR / "README.md").is_file()  # names the source


@pytest.mark.parametrize("method, nodes, expected", [
    ("catnipp:models/light/catnipp-expert.pt", 400, (GENERALIZATION, "greedy_400_20")),
    ("catnipp:path=x.pt,mode=greedy", 800, (GENERALIZATION, "greedy_800_20")),
    ("catnipp:path=x.pt,mode=ts", 400, (GENERALIZATION, "ts_15_4_400_20")),
    ("catnipp:path=x.pt,mode=ts,num_samples=8", 400, (GENERALIZATION, "ts_15_8_400_20")),
    ("catnipp:path=x.pt,mode=ts,plan_steps=10", 400, None),
    ("catnipp:path=x.pt,mode=sample", 400, None),
    ("raor", 400, (COMPARISON, "RAOr")),
    ("raor:iterations=2", 400, (COMPARISON, "RAOr")),
    ("greedy", 400, None),
    ("offripp:runs/x", 400, None),
])
def test_reference_variant(method, nodes, expected):
    assert reference_variant(method, nodes) == expected


def test_pairing_needs_the_reference_instances():
    """Only interleaved fields, base seed 0 and the reference's env settings are its instances."""
    assert pairing_problem(EvalConfig()) is None
    assert "'blocked' order" in pairing_problem(EvalConfig(env=LightConfig(field_order="blocked")))
    assert "base seed 50" in pairing_problem(EvalConfig(seed=50))
    assert "env.threshold" in pairing_problem(EvalConfig(env=LightConfig(threshold=0.3)))
    assert "fruit3d" in pairing_problem(EvalConfig(task="fruit3d", methods=["greedy"]))


def _row(method, budget, episode, trace):
    return EpisodeResult(method=method, budget=budget, episode=episode, seed=1 + 100 * (episode + 1),
                         cov_trace=trace, rmse=0.1, success=True, planning_time_s=0.1, steps=10, env_time_s=0.1,
                         path_length=budget, remaining_budget=0.0, episode_return=0.0)


def test_paired_statistics_by_hand():
    """Differences, their mean and standard error, wins and correlation on made-up rows."""
    theirs = load_published(GENERALIZATION, 8.0, "greedy_400_20").per_instance
    offsets = [-1.0, -2.0, 0.5, -0.5]
    rows = [_row("catnipp:x.pt", 8.0, i, theirs[i] + d) for i, d in enumerate(offsets)]
    rows.append(_row("greedy", 8.0, 0, 50.0))  # no published file: not paired
    rows.append(_row("catnipp:x.pt", 7.0, 0, 5.0))  # no published budget 7: not paired
    config = EvalConfig(methods=["catnipp:x.pt", "greedy"], budgets=[7.0, 8.0], episodes=4)
    pairs = paired_rows(rows, config)
    assert [p.episode for p in pairs] == [0, 1, 2, 3]
    assert [p.difference for p in pairs] == pytest.approx(offsets)
    assert [p.won for p in pairs] == [True, True, False, True]
    (summary,) = summarise_pairs(pairs)
    assert summary.n == 4 and summary.won == 3
    assert summary.mean_difference == pytest.approx(-0.75)
    assert summary.standard_error == pytest.approx(np.std(offsets, ddof=1) / 2)
    assert summary.theirs_mean == pytest.approx(theirs[:4].mean())
    assert summary.correlation == pytest.approx(np.corrcoef(theirs[:4] + offsets, theirs[:4])[0, 1])
    assert paired_rows(rows, config.replace(env=LightConfig(field_order="blocked"))) == []


def test_comparison_files_pair_the_mean_of_their_runs():
    values = load_published(COMPARISON, 6.0, "RAOr").values
    rows = [_row("raor", 6.0, i, 10.0) for i in range(40)]  # 40 episodes: the file has 30
    pairs = paired_rows(rows, EvalConfig(methods=["raor"], budgets=[6.0], episodes=40))
    assert len(pairs) == 30 and pairs[0].published_runs == 10
    assert [p.theirs for p in pairs] == pytest.approx(values.mean(axis=0))


def test_summary_has_the_paired_column_and_table():
    theirs = load_published(GENERALIZATION, 6.0, "greedy_400_20").per_instance
    rows = [_row("catnipp:x.pt", 6.0, i, theirs[i] - 1.0) for i in range(3)]
    config = EvalConfig(methods=["catnipp:x.pt"], budgets=[6.0], episodes=3)
    text = summary_markdown(rows, config)
    assert "interleaved order (the reference's own test instances)" in text
    assert "-1.00 ± 0.00 (3/3 won) vs CAtNIPP greedy variant, 400 nodes" in text
    assert "| catnipp:x.pt | 6 | CAtNIPP greedy variant, 400 nodes | 3 |" in text
    old = summary_markdown(rows, config.replace(env=LightConfig(field_order="blocked")))
    assert "blocked order (offripp's earlier instances, not the reference's)" in old
    assert "No instance-by-instance comparison with the published results" in old
    assert "(3/3 won)" not in old


@pytest.mark.skipif(not Path(EXPERT).is_file(), reason="the shipped expert is not in this checkout")
def test_evaluate_writes_paired_csv(tmp_path):
    """One real episode of the shipped expert on the reference's instance 1 at budget 6: the
    row pairs with the published greedy-variant value of that instance, in paired.csv too."""
    config = EvalConfig(methods=[f"catnipp:{EXPERT}", "greedy"], budgets=[6.0], episodes=1, workers=1,
                        pictures=False)
    rows = evaluate(config, out_dir=tmp_path, progress=False)
    with (tmp_path / "paired.csv").open() as handle:
        records = list(csv.DictReader(handle))
    assert len(records) == 1
    record = records[0]
    assert record["method"] == f"catnipp:{EXPERT}" and record["episode"] == "0" and record["seed"] == "101"
    assert float(record["ours"]) == rows[0].cov_trace
    assert float(record["theirs"]) == load_published(GENERALIZATION, 6.0, "greedy_400_20").per_instance[0]
    assert float(record["difference"]) == pytest.approx(float(record["ours"]) - float(record["theirs"]))
    assert record["won"] == str(float(record["ours"]) < float(record["theirs"]))
    assert "Paired with the reference's published per-instance results" in (tmp_path / "summary.md").read_text()
    # a rerun on other instances leaves no stale pairs behind
    evaluate(config.replace(env=LightConfig(field_order="blocked")), out_dir=tmp_path, progress=False)
    assert not (tmp_path / "paired.csv").exists()
    assert not math.isnan(rows[0].cov_trace)


def test_pairing_two_methods_of_one_run_by_hand(tmp_path, capsys):
    """``offripp compare``: each instance of a method against the mean of two others on the same
    (budget, episode), with the statistics worked out by hand; a missing method or instance is
    an error, not a comparison over other instances."""
    from offripp.cli import main
    from offripp.eval.paired import pair_in_run
    from offripp.eval.results import write_results_csv

    rows = [_row("a", 8.0, 0, 10.0), _row("a", 8.0, 1, 4.0), _row("a", 8.0, 2, 6.0),
            _row("b1", 8.0, 0, 11.0), _row("b1", 8.0, 1, 5.0), _row("b1", 8.0, 2, 4.0),
            _row("b2", 8.0, 0, 13.0), _row("b2", 8.0, 1, 3.0), _row("b2", 8.0, 2, 6.0)]
    pairs = pair_in_run(rows, "a", ["b1", "b2"])
    # theirs = (11 + 13) / 2, (5 + 3) / 2, (4 + 6) / 2 = 12, 4, 5: differences -2, 0, +1
    assert [p.theirs for p in pairs] == [12.0, 4.0, 5.0]
    assert [p.difference for p in pairs] == [-2.0, 0.0, 1.0]
    (summary,) = summarise_pairs(pairs)
    assert summary.won == 1 and summary.n == 3
    assert summary.mean_difference == pytest.approx(-1 / 3)
    # std (ddof 1) of (-2, 0, 1): sqrt(((5/3)^2 + (1/3)^2 + (4/3)^2) / 2) = sqrt(7/3)
    assert summary.standard_error == pytest.approx(math.sqrt(7 / 3) / math.sqrt(3))
    with pytest.raises(ValueError, match="no rows of 'c'"):
        pair_in_run(rows, "a", ["c"])
    with pytest.raises(ValueError, match="no episode 2 at budget 8"):
        pair_in_run(rows[:-1], "a", ["b1", "b2"])
    with pytest.raises(ValueError, match="twice"):  # two runs' rows mixed
        pair_in_run(rows + [_row("a", 8.0, 0, 1.0)], "a", ["b1"])
    other_seeds = [r if r.method != "b1" else dataclasses.replace(r, seed=r.seed + 1) for r in rows]
    with pytest.raises(ValueError, match="other instances"):
        pair_in_run(other_seeds, "a", ["b1"])
    with pytest.raises(ValueError, match="once"):
        pair_in_run(rows, "a", ["b1", "a"])
    # a weights path written another way names the same method
    absolute = f"catnipp:{EXPERT}"
    moved = [dataclasses.replace(r, method=absolute) if r.method == "b1" else r for r in rows]
    assert pair_in_run(moved, "a", ["catnipp:models/light/catnipp-expert.pt"])[0].theirs == 11.0

    write_results_csv(rows, tmp_path / "results.csv")
    assert main(["compare", str(tmp_path), "a", "--against", "b1", "b2", "--csv", str(tmp_path / "pairs.csv")]) == 0
    out = capsys.readouterr().out
    assert "| a | 8 | 3 | 6.67 | 7.00 | -0.33 ± 0.88 | 1/3 |" in out
    with open(tmp_path / "pairs.csv") as f:
        assert [float(r["difference"]) for r in csv.DictReader(f)] == [-2.0, 0.0, 1.0]
    assert main(["compare", str(tmp_path), "a", "--against", "zz"]) != 0


def test_compare_on_a_fruit3d_run_pairs_detection_rates_higher_is_better(tmp_path, capsys):
    """``offripp compare`` on fruit3d rows: by default the detection rate in % of N (the
    paper's Table II), higher is better, so a win is an instance where the method is higher;
    ``--metric`` picks the % of the fruit voxels; a light run has no detection rate."""
    from offripp.cli import main
    from offripp.eval.results import write_results_csv

    def fruit(method, episode, of_voxels, of_n):
        return dataclasses.replace(_row(method, 8.0, episode, 1000.0), detection_rate=of_voxels,
                                   detection_rate_reference=of_n)

    rows = [fruit("a", 0, 0.50, 0.40), fruit("a", 1, 0.30, 0.20), fruit("a", 2, 0.40, 0.35),
            fruit("b", 0, 0.45, 0.30), fruit("b", 1, 0.35, 0.30), fruit("b", 2, 0.40, 0.30)]
    write_results_csv(rows, tmp_path / "results.csv")
    assert main(["compare", str(tmp_path), "a", "--against", "b"]) == 0
    out = capsys.readouterr().out
    # % of N: a 40 / 20 / 35, b 30 / 30 / 30: differences +10, -10, +5, mean +1.67, higher on 2 of 3;
    # SE = std(+10, -10, +5; ddof 1) / sqrt(3) = sqrt((8.33^2 + 11.67^2 + 3.33^2) / 2) / sqrt(3) = 6.01
    assert "detection rate (% of N) (higher is better" in out
    assert "| a | 8 | 3 | 31.67 | 30.00 | +1.67 ± 6.01 | 2/3 |" in out
    assert main(["compare", str(tmp_path), "a", "--against", "b", "--metric", "detection_rate"]) == 0
    # % of the voxels: a 50 / 30 / 40, b 45 / 35 / 40: differences +5, -5, 0, higher on 1 of 3
    assert "| a | 8 | 3 | 40.00 | 40.00 | +0.00 ± 2.89 | 1/3 |" in capsys.readouterr().out
    write_results_csv([_row("a", 8.0, 0, 5.0), _row("b", 8.0, 0, 6.0)], tmp_path / "light.csv")
    assert main(["compare", str(tmp_path / "light.csv"), "a", "--against", "b", "--metric", "detection_rate"]) != 0
