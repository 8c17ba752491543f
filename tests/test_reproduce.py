"""offripp reproduce table1 / planning-time / datasize and offripp sweep on a tiny scale:
every artifact is written, a rerun reuses them (resumable), and the table has the paper's rows."""

import csv
import time
import os
from pathlib import Path

import pytest
from PIL import Image

from offripp.cli import main
from offripp.config import LightConfig
from offripp.eval.reproduce import ReproduceConfig, reproduce_datasize, reproduce_table, sampled_method_spec

TINY = ReproduceConfig(behaviours=["greedy"], dataset_episodes=8, episodes_per_shard=4, env=LightConfig(num_nodes=30),
                       eval_episodes=2, budgets=[2.5, 3.0], raor="raor:iterations=1", workers=1)


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    out = tmp_path_factory.mktemp("table1")
    return out, reproduce_table(TINY, out, progress=False)


def test_table1_has_the_paper_layout(table):
    out, path = table
    text = path.read_text()
    for row in ("Greedy dataset", "Behavior Policy (Dataset)", "CAtNIPP (Offline Trained)", "| BC |", "| OffRIPP |",
                "Greedy Planning", "RAOr"):
        assert row in text
    with (out / "table1.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert {r["model"] for r in rows} >= {"OffRIPP", "BC", "CAtNIPP (Offline Trained)", "Greedy Planning"}
    assert all(int(r["instances"]) == 2 for r in rows)
    # the greedy dataset's behaviour is greedy planning itself: identical rows
    behaviour = [r["mean_cov_trace"] for r in rows if r["model"] == "Behavior Policy (Dataset)"]
    greedy = [r["mean_cov_trace"] for r in rows if r["model"] == "Greedy Planning"]
    assert behaviour == greedy
    with Image.open(out / "table1.png") as image:  # the cells beside the paper's, as a picture
        assert image.format == "PNG"
    paired = (out / "paired.md").read_text()  # the learned rows paired on the same instances
    assert "| greedy | OffRIPP | BC |" in paired and "| greedy | BC | Behavior Policy (Dataset) |" in paired
    for artifact in ("reproduce_config.json", "datasets/greedy/manifest.json", "runs/greedy/offripp/model.pt",
                     "runs/greedy/bc/config.json", "runs/greedy/ppo-offline/log.csv"):
        assert (out / artifact).exists(), artifact


def test_the_paired_table_by_hand(tmp_path):
    """paired.md: each learned row against its block's behaviour (a behaviour of two policies
    is their mean per instance), then OffRIPP against BC, from made-up rows on 2 instances."""
    import dataclasses

    from offripp.eval.paired import PairedMetric
    from offripp.eval.reproduce import write_paired_table
    from offripp.eval.results import EpisodeResult

    def row(method, episode, trace):
        return EpisodeResult(method=method, budget=3.0, episode=episode, seed=episode, cov_trace=trace, rmse=0.0,
                             success=True, planning_time_s=0.0, steps=1, env_time_s=0.0, path_length=0.0,
                             remaining_budget=0.0, episode_return=0.0)

    config = TINY.replace(behaviours=["medium"], algos=["offripp", "bc"], budgets=[3.0])
    rows = [("medium/behaviour/a", row("catnipp:a.pt", 0, 10.0)), ("medium/behaviour/a", row("catnipp:a.pt", 1, 6.0)),
            ("medium/behaviour/b", row("catnipp:b.pt", 0, 14.0)), ("medium/behaviour/b", row("catnipp:b.pt", 1, 2.0)),
            ("medium/offripp", row("offripp:o", 0, 9.0)), ("medium/offripp", row("offripp:o", 1, 5.0)),
            ("medium/bc", row("bc:b", 0, 13.0)), ("medium/bc", row("bc:b", 1, 3.0)),
            ("solver/greedy", row("greedy", 0, 50.0)), ("solver/greedy", row("greedy", 1, 40.0))]
    path = write_paired_table(rows, config, tmp_path / "paired.md", PairedMetric("cov_trace", "final Tr(P)"))
    lines = [line for line in path.read_text().splitlines() if line.startswith("| medium")]
    # behaviour per instance: (10 + 14) / 2 = 12, (6 + 2) / 2 = 4.
    # BC - behaviour: +1, -1: mean 0, SE = std(+1, -1; ddof 1) / sqrt(2) = sqrt(2) / sqrt(2) = 1, 1 won.
    # OffRIPP - behaviour: -3, +1: mean -1, SE = sqrt(8) / sqrt(2) = 2, 1 won.
    # OffRIPP - BC: -4, +2: mean -1, SE = sqrt(18) / sqrt(2) = 3, 1 won.
    assert lines == ["| medium | BC | Behavior Policy (Dataset) | +0.00 ± 1.00 (1/2) |",
                     "| medium | OffRIPP | Behavior Policy (Dataset) | -1.00 ± 2.00 (1/2) |",
                     "| medium | OffRIPP | BC | -1.00 ± 3.00 (1/2) |"]
    # nothing learned to pair: no file, and an earlier one is removed
    assert write_paired_table(rows[:4], config, path, PairedMetric("cov_trace", "final Tr(P)")) is None \
        and not path.exists()
    # a higher-is-better fraction (Table II's detection rate) shown times a scale (100 there;
    # 16 here, so that every value is exact): the same rows' values / 16; the differences are
    # the same, the counts turn round
    higher = PairedMetric("detection_rate_reference", "detection rate (% of N)", 16.0, lower_is_better=False)
    detection = [(key, dataclasses.replace(r, cov_trace=0.0, detection_rate_reference=r.cov_trace / 16))
                 for key, r in rows]
    text = write_paired_table(detection, config, tmp_path / "paired2.md", higher).read_text()
    assert "higher is better: positive = first higher" in text and "where the first is higher" in text
    # BC - behaviour +1, -1: 1 higher; OffRIPP - behaviour -3, +1: 1 higher; OffRIPP - BC -4, +2: 1 higher
    assert [line for line in text.splitlines() if line.startswith("| medium")] == [
        "| medium | BC | Behavior Policy (Dataset) | +0.00 ± 1.00 (1/2) |",
        "| medium | OffRIPP | Behavior Policy (Dataset) | -1.00 ± 2.00 (1/2) |",
        "| medium | OffRIPP | BC | -1.00 ± 3.00 (1/2) |"]
    # BC at 12 and 8 (sixteenths) against the behaviour's 12 and 4: +0 (not higher) and +4
    bc = [(key, r) for key, r in detection if key.startswith("medium/behaviour")] + [
        ("medium/bc", dataclasses.replace(r, detection_rate_reference=r.detection_rate_reference + 3 / 16))
        for key, r in detection if key == "medium/offripp"]
    path = write_paired_table(bc, config.replace(algos=["bc"]), tmp_path / "paired3.md", higher)
    # mean +2, SE = std(0, 4; ddof 1) / sqrt(2) = 2
    assert [line for line in path.read_text().splitlines() if line.startswith("| medium")] == [
        "| medium | BC | Behavior Policy (Dataset) | +2.00 ± 2.00 (1/2) |"]


def test_table1_rerun_reuses_every_artifact(table):
    out, path = table
    model = out / "runs" / "greedy" / "offripp" / "model.pt"
    before = model.stat().st_mtime_ns
    started = time.perf_counter()
    reproduce_table(TINY, out, progress=False)
    assert model.stat().st_mtime_ns == before
    assert time.perf_counter() - started < 30


def test_datasize_and_sweep_and_planning_time(table, tmp_path, capsys):
    out, _ = table
    dataset = out / "datasets" / "greedy"
    png = reproduce_datasize(dataset, [4, 8], tmp_path / "size", budget=3.0, episodes=2,
                             config=ReproduceConfig(raor="raor:iterations=1", workers=1), progress=False)
    assert png.is_file() and png.stat().st_size > 0
    with (tmp_path / "size" / "datasize.csv").open() as handle:
        rows = list(csv.reader(handle))
    assert [r[0] for r in rows[1:]] == ["4", "8", "raor"]
    # Two training seeds: the config's seed reuses the model above, seed 1 trains a second
    # one; the point is the mean of the two models' means.
    reproduce_datasize(dataset, [4], tmp_path / "size", budget=3.0, episodes=2, seeds=[0, 1],
                       config=ReproduceConfig(raor="raor:iterations=1", workers=1), progress=False)
    assert (tmp_path / "size" / "offripp_n4_seed1" / "model.pt").is_file()
    with (tmp_path / "size" / "datasize_runs.csv").open() as handle:
        runs = list(csv.DictReader(handle))
    assert [(r["episodes"], r["seed"]) for r in runs] == [("4", "0"), ("4", "1")]
    with (tmp_path / "size" / "datasize.csv").open() as handle:
        point = list(csv.DictReader(handle))[0]
    assert point["seeds"] == "2"
    means = [float(r["mean_cov_trace"]) for r in runs]
    assert float(point["mean_cov_trace"]) == pytest.approx(sum(means) / 2)
    assert float(point["std_cov_trace"]) == pytest.approx(abs(means[0] - means[1]) / 2)
    sweep = tmp_path / "sweep"
    assert main(["sweep", "--dataset", str(dataset), "--taus", "0.2", "0.8", "--rules", "relative", "--budgets", "3",
                 "--episodes", "2", "--workers", "1", "--out", str(sweep), "--quiet"]) == 0
    assert "| relative | 0.2 |" in (sweep / "sweep.md").read_text()
    # A second training seed: seed 0's model is reused, seed 1 trains its own, the cell pools
    # both models' instances (checked against their own evaluations).
    from offripp.eval.results import mean_std, read_results_csv

    model = sweep / "relative_tau0.2" / "model.pt"
    before = model.stat().st_mtime_ns
    assert main(["sweep", "--dataset", str(dataset), "--taus", "0.2", "--rules", "relative", "--budgets", "3",
                 "--episodes", "2", "--workers", "1", "--seeds", "0", "1", "--out", str(sweep), "--quiet"]) == 0
    assert model.stat().st_mtime_ns == before and (sweep / "relative_tau0.2_seed1" / "model.pt").is_file()
    per_seed = [[r.cov_trace for r in read_results_csv(sweep / "eval" / name / "results.csv")]
                for name in ("relative_tau0.2", "relative_tau0.2_seed1")]
    with (sweep / "sweep.csv").open() as handle:
        (record,) = list(csv.DictReader(handle))
    assert record["seeds"] == "2" and record["instances"] == "4"
    assert float(record["mean_cov_trace"]) == pytest.approx(mean_std(per_seed[0] + per_seed[1])[0])
    assert "2 training seeds pooled" in (sweep / "sweep.md").read_text()
    runs = out / "runs" / "greedy"
    assert main(["reproduce", "planning-time", "--offripp", str(runs / "offripp"), "--bc", str(runs / "bc"),
                 "--raor", "raor:iterations=1", "--nodes", "30", "--budget", "3", "--episodes", "2",
                 "--out", str(tmp_path / "pt"), "--quiet"]) == 0
    text = (tmp_path / "pt" / "planning_time.md").read_text()
    assert "| OffRIPP |" in text and "| BC |" in text and "| RAOr |" in text
    capsys.readouterr()


def test_reproduce_config_nests_the_training_configs(tmp_path):
    from offripp.algos.bc import BCConfig
    from offripp.algos.offripp import OffRIPPConfig
    from offripp.eval.reproduce import reproduce_preset

    quick = reproduce_preset("quick")
    assert isinstance(quick.offripp, OffRIPPConfig) and isinstance(quick.bc, BCConfig)
    # The quick preset trains on small datasets: more, smaller steps than the paper's.
    assert quick.offripp.batch_transitions < reproduce_preset("paper").offripp.batch_transitions
    path = tmp_path / "reproduce.json"
    quick.replace(seed=7, threads=1).save(path)
    loaded = ReproduceConfig.load(path)
    assert loaded == quick.replace(seed=7, threads=1)
    assert loaded.algo_config("offripp").seed == 7 and loaded.algo_config("bc").threads == 1
    assert loaded.algo_config("offripp", threshold=0.6).threshold == 0.6


def test_each_run_saves_the_training_config_it_used(table):
    from offripp.algos.offripp import OffRIPPConfig

    out, _ = table
    saved = OffRIPPConfig.load(out / "runs" / "greedy" / "offripp" / "config.json")
    assert saved == TINY.algo_config("offripp")


def test_a_rerun_with_another_training_config_is_refused(table):
    """Reusing a run trained with other settings would mix two setups in one table."""
    from offripp.config import ConfigError

    out, _ = table
    changed = TINY.replace(offripp=TINY.offripp.replace(lr=TINY.offripp.lr * 2))
    with pytest.raises(ConfigError, match="different config.*lr"):
        reproduce_table(changed, out, progress=False)
    # Threads and workers change speed, not results: the same artifacts are reused.
    model = out / "runs" / "greedy" / "offripp" / "model.pt"
    written = model.stat().st_mtime_ns
    reproduce_table(TINY.replace(threads=2, workers=1), out, progress=False)
    assert model.stat().st_mtime_ns == written


def test_algos_select_the_trained_rows(tmp_path):
    from offripp.config import ConfigError

    with pytest.raises(ConfigError, match="algos"):
        TINY.replace(algos=["offripp", "cql"]).validate()
    config = TINY.replace(algos=["bc"], budgets=[3.0], eval_episodes=1)
    text = reproduce_table(config, tmp_path, progress=False).read_text()
    assert "| BC |" in text and "| OffRIPP |" not in text and "Offline Trained" not in text
    assert not (tmp_path / "runs" / "greedy" / "offripp").exists()


def test_trainings_in_worker_processes_give_the_same_models(table, tmp_path):
    """Trainings run in worker processes give bit-identical models and the same table as in
    this process (each training is one whole job in one process, one thread).

    Guarantee checked: bit-identity across processes of this machine. Both sides run the same code
    with the same CPU kernels (the child inherits ATEN_CPU_CAPABILITY) and one thread each, so their
    float arithmetic is the same sequence of operations on any CPU; nothing recorded on another
    machine is compared.
    """
    import torch

    from offripp.nets.checkpoint import load_checkpoint

    out, _ = table
    parallel = tmp_path / "parallel"
    reproduce_table(TINY.replace(workers=2), parallel, progress=False)
    for algo in ("offripp", "bc", "ppo-offline"):
        here = load_checkpoint(out / "runs" / "greedy" / algo / "model.pt")["model"]
        there = load_checkpoint(parallel / "runs" / "greedy" / algo / "model.pt")["model"]
        assert here.keys() == there.keys()
        for key in here:
            assert torch.equal(here[key], there[key]), (algo, key)
    assert (parallel / "table1.md").read_text() == (out / "table1.md").read_text()


def test_several_training_seeds_pool_into_one_cell(tmp_path):
    """Seed 0 reuses the single-seed models; seed 1 trains its own; the cell pools both
    models' instances and reports each seed's mean (checked against the per-model results)."""
    from offripp.eval.results import mean_std, read_results_csv

    seeded = tmp_path / "seeded"
    single = TINY.replace(algos=["offripp"], budgets=[3.0])
    reproduce_table(single, seeded, progress=False)
    model = seeded / "runs" / "greedy" / "offripp" / "model.pt"
    before = model.stat().st_mtime_ns
    config = single.replace(training_seeds=[0, 1])
    text = reproduce_table(config, seeded, progress=False).read_text()
    assert model.stat().st_mtime_ns == before
    assert (seeded / "runs" / "greedy" / "offripp_seed1" / "model.pt").is_file()
    assert "2 training seeds (0, 1)" in text
    with (seeded / "table1.csv").open() as handle:
        rows = [r for r in csv.DictReader(handle) if r["model"] == "OffRIPP"]
    for row in rows:
        budget = float(row["budget"])
        per_seed = [[r.cov_trace for r in read_results_csv(seeded / "eval" / name / "results.csv")
                     if r.budget == budget] for name in ("greedy__offripp", "greedy__offripp_seed1")]
        assert int(row["instances"]) == 2 * single.eval_episodes and row["seeds"] == "2"
        assert float(row["mean_cov_trace"]) == pytest.approx(mean_std(per_seed[0] + per_seed[1])[0])
        means = dict(part.split(":") for part in row["seed_means"].split(";"))
        assert float(means["0"]) == pytest.approx(mean_std(per_seed[0])[0], abs=1e-4)
        assert float(means["1"]) == pytest.approx(mean_std(per_seed[1])[0], abs=1e-4)
    behaviour = [r for r in csv.DictReader((seeded / "table1.csv").open()) if r["model"] == "Greedy Planning"]
    assert all(r["seeds"] == "" for r in behaviour)
    with pytest.raises(Exception, match="duplicates"):
        TINY.replace(training_seeds=[1, 1]).validate()


def test_evaluations_follow_the_weights_not_the_paths(tmp_path):
    """A moved reproduction reuses its evaluations (same weights, new paths); a model whose
    weights changed under the same path is evaluated again, never served stale rows."""
    import shutil

    from offripp.eval.results import read_results_csv

    config = TINY.replace(algos=["offripp"], budgets=[3.0], training_seeds=[0, 1])
    first = tmp_path / "first"
    reproduce_table(config, first, progress=False)
    moved = tmp_path / "moved"
    shutil.move(first, moved)
    results = moved / "eval" / "greedy__offripp" / "results.csv"
    before = results.stat().st_mtime_ns
    seed1_rows = read_results_csv(moved / "eval" / "greedy__offripp_seed1" / "results.csv")
    reproduce_table(config, moved, progress=False)
    assert results.stat().st_mtime_ns == before  # reused after the move

    runs = moved / "runs" / "greedy"
    # A retraining under the same config that gave other weights: seed 1's weights, seed 0's record.
    from offripp.nets.checkpoint import load_checkpoint, save_checkpoint

    retrained = load_checkpoint(runs / "offripp_seed1" / "model.pt")
    retrained["config"] = load_checkpoint(runs / "offripp" / "model.pt")["config"]
    save_checkpoint(retrained, runs / "offripp" / "model.pt")
    with pytest.warns(UserWarning, match="changed since it was evaluated"):
        reproduce_table(config, moved, progress=False)
    again = read_results_csv(results)
    assert results.stat().st_mtime_ns != before
    # seed 0's row now plays seed 1's weights: the same results as seed 1's own evaluation
    assert [r.cov_trace for r in again] == [r.cov_trace for r in seed1_rows]

    # Another method in an evaluated folder is still refused, naming the field.
    from offripp.config import ConfigError

    raor = moved / "eval" / "solver__raor"
    shutil.copytree(moved / "eval" / "solver__greedy", raor, dirs_exist_ok=True)
    with pytest.raises(ConfigError, match="differs in: methods"):
        reproduce_table(config, moved, progress=False)


def test_an_unfinished_model_is_trained_again_not_reused(table, tmp_path):
    """The epoch checkpoint a killed OffRIPP training leaves (``complete`` False) must not
    stand in for the model: a rerun trains it again, to the same weights."""
    import shutil

    import torch

    from offripp.nets.checkpoint import load_checkpoint, save_checkpoint

    out = tmp_path / "copy"
    shutil.copytree(table[0], out)
    model = out / "runs" / "greedy" / "offripp" / "model.pt"
    finished = load_checkpoint(model)
    unfinished = {**finished, "complete": False,
                  "model": {name: torch.zeros_like(value) for name, value in finished["model"].items()}}
    save_checkpoint(unfinished, model)
    reproduce_table(TINY, out, progress=False)
    again = load_checkpoint(model)
    assert again["complete"] is True
    assert all(torch.equal(again["model"][name], finished["model"][name]) for name in finished["model"])


# ----------------------------------------------------------------------------- Table II (fruit3d)
def test_table2_on_fruit3d_has_the_papers_rows_and_detection_rates(tmp_path, capsys):
    """The fruit3d pipeline end to end on a tiny lattice: the paper's Table II rows (no solver
    rows), detection rates in % of the fruit voxels and of N, the greedy dataset's behaviour
    row equal to an independent evaluation of greedy planning, and the medium dataset
    collected by the shipped fruit3d snapshot."""
    import hashlib

    from offripp.algos.bc import bc_preset
    from offripp.algos.offripp import offripp_preset
    from offripp.config import EvalConfig, Fruit3DConfig
    from offripp.collect import FRUIT3D_MODELS_DIR
    from offripp.data.format import read_manifest
    from offripp.eval.runner import evaluate

    config = ReproduceConfig(task="fruit3d", behaviours=["greedy", "medium"], dataset_episodes=4, episodes_per_shard=2,
                             fruit3d=Fruit3DConfig(lattice_size=8, budget_range=(1.0, 3.0)), eval_episodes=2,
                             budgets=[1.5, 2.0], workers=1,
                             offripp=offripp_preset("quick").replace(batch_transitions=16, pretrain_steps=1),
                             bc=bc_preset("quick").replace(batch_transitions=16))
    out = tmp_path / "table2"
    path = reproduce_table(config, out, progress=False)
    assert path == out / "table2.md" and (out / "table2.png").is_file()
    text = path.read_text()
    for row in ("Greedy dataset", "Medium dataset", "Behavior Policy (Dataset)", "3D RL-based IPP (Offline Trained)",
                "| BC |", "| OffRIPP |", "% of the fruit voxels", "% of N"):
        assert row in text
    assert "RAOr" not in text and "Greedy Planning" not in text
    paired = (out / "paired.md").read_text()  # Table II's learned rows paired, detection rate in % of N
    assert "| greedy | OffRIPP | BC |" in paired and "| medium | BC | Behavior Policy (Dataset) |" in paired
    assert "detection rate (% of N) (higher is better" in paired and "`paired.md`" in text
    with (out / "table2.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    # datasets x rows x budgets, and in the medium block (its snapshots sample) BC and offline
    # PPO deployed sampling
    assert len(rows) == (2 * 4 + 2) * 2
    ppo_row = next(r["model"] for r in rows if r["model"].startswith("3D RL-based IPP (Offline Trained)"))
    for name, key in (("BC", "bc"), (ppo_row, "ppo-offline")):  # the PPO row with its share of a pass, if any
        assert {r["dataset"] for r in rows if r["model"] == f"{name}, deployed sampling (not in the paper)"} == {"medium"}
        assert (out / "eval" / f"medium__{key}-sampled").is_dir()
        assert f"| {name}, deployed sampling (not in the paper) |" in text
    assert "| medium | BC, deployed sampling (not in the paper) | OffRIPP |" in paired
    assert "| greedy | BC, deployed sampling" not in paired
    assert all(0 <= float(r["mean_detection_rate"]) <= 100 and 0 <= float(r["mean_detection_rate_of_n"]) <= 100
               for r in rows)
    greedy = evaluate(EvalConfig(methods=["greedy"], budgets=[1.5, 2.0], episodes=2, seed=0, task="fruit3d",
                                 fruit3d=config.fruit3d, workers=1, pictures=False), progress=False)
    for budget in (1.5, 2.0):
        row = next(r for r in rows if r["dataset"] == "greedy" and r["model"] == "Behavior Policy (Dataset)"
                   and float(r["budget"]) == budget)
        expected = [100 * r.detection_rate for r in greedy if r.budget == budget]
        assert float(row["mean_detection_rate"]) == pytest.approx(sum(expected) / len(expected))
    medium = ("ppo-ep000288.pt", "ppo-ep000384.pt", "ppo-ep000480.pt")
    assert read_manifest(out / "datasets" / "medium")["behaviour_weights"] == {
        name: hashlib.sha256((FRUIT3D_MODELS_DIR / name).read_bytes()).hexdigest() for name in medium}
    assert sorted(p.name for p in (out / "eval").iterdir() if p.name.startswith("medium__behaviour")) == [
        f"medium__behaviour__{Path(name).stem}" for name in medium]  # the medium row pools its checkpoints
    saved = out / "reproduce_config.json"
    assert main(["reproduce", "table1", "--config", str(saved), "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert "run it with 'offripp reproduce table2'" in capsys.readouterr().err


def test_evaluation_instances_have_their_own_version(table, tmp_path):
    """The datasets' field order (``env.field_order``) and the evaluation instances'
    (``eval_field_order``) are separate: data collected in the earlier order (blocked) can be
    evaluated on the reference's instances (interleaved, the default); a saved config from
    before the version evaluated on blocked ones, and an evaluation folder made on the other
    instances is refused, never mixed into the table."""
    from offripp.config import ConfigError
    from offripp.eval.reproduce import _reusable, reproduce_preset

    assert reproduce_preset("paper").eval_field_order == "interleaved"
    assert reproduce_preset("paper").eval_config(["greedy"]).env.field_order == "interleaved"
    old_data = TINY.replace(env=TINY.env.replace(field_order="blocked"))
    assert old_data.eval_config(["greedy"]).env.field_order == "interleaved"
    assert old_data.eval_config(["greedy"]).env.num_nodes == 30
    legacy = ReproduceConfig.from_dict({key: value for key, value in TINY.to_dict().items() if key != "eval_field_order"})
    assert legacy.eval_field_order == "blocked"
    out, path = table
    assert "Instances: the reference's own test instances" in path.read_text()
    results = out / "eval" / "solver__greedy" / "results.csv"
    assert _reusable(results, TINY.eval_config(["greedy"]))
    with pytest.raises(ConfigError, match="differs in: env"):
        _reusable(results, TINY.replace(eval_field_order="blocked").eval_config(["greedy"]))


def test_offline_ppo_gets_an_explicit_labelled_budget(tmp_path):
    from offripp.config import ConfigError
    from offripp.eval.reproduce import _row_label, _trained, reproduce_preset

    assert reproduce_preset("paper").ppo_offline_passes == 0.1
    assert reproduce_preset("quick").ppo_offline_passes == 1.0
    # Table II's paper scale labels the same share (scripts/table2_campaign.sh trains --epochs 0.1)
    assert reproduce_preset("paper", "fruit3d").ppo_offline_passes == 0.1
    assert _row_label("ppo-offline", TINY) == "CAtNIPP (Offline Trained)"
    assert _row_label("ppo-offline", TINY.replace(ppo_offline_passes=0.1)) == "CAtNIPP (Offline Trained), 10% of one pass"
    assert _row_label("bc", TINY.replace(ppo_offline_passes=0.1)) == "BC"
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ConfigError, match="ppo_offline_passes"):
            TINY.replace(ppo_offline_passes=bad)
    # A quarter pass is trained as such, recorded in the checkpoint, and labelled in the table.
    config = TINY.replace(algos=["ppo-offline"], ppo_offline_passes=0.25, budgets=[3.0], eval_episodes=1)
    text = reproduce_table(config, tmp_path, progress=False).read_text()
    assert "| CAtNIPP (Offline Trained), 25% of one pass |" in text
    model = tmp_path / "runs" / "greedy" / "ppo-offline" / "model.pt"

    assert _trained(model, config.algo_config("ppo-offline"), 0.25)
    with pytest.raises(ConfigError, match="passes"):
        _trained(model, config.algo_config("ppo-offline"), 1.0)


def test_every_training_gets_its_in_progress_copy_folder(tmp_path, monkeypatch):
    import offripp.eval.reproduce as reproduce

    seen = {}

    def fake_train(algo, dataset_dir, run_dir, config, ppo_passes=1.0, options=None):
        seen[(Path(run_dir).parent.name, Path(run_dir).name)] = options.in_progress_dir
        raise RuntimeError("stop after recording the options")

    monkeypatch.setattr(reproduce, "train_offline", fake_train)
    with pytest.raises(RuntimeError, match="stop"):
        reproduce_table(TINY.replace(algos=["bc"]), tmp_path / "out", progress=False,
                        in_progress=tmp_path / "keep")
    assert seen == {("greedy", "bc"): tmp_path / "keep" / "greedy-bc"}


def test_frontier_puts_every_method_against_raor_on_the_same_instances(tmp_path, capsys):
    from offripp.eval.reproduce import _interpolate_log_time

    out = tmp_path / "frontier"
    assert main(["reproduce", "frontier", "--methods", "Greedy=greedy", "--raor-iterations", "1", "2",
                 "--budgets", "2.5", "3", "--episodes", "2", "--nodes", "30", "--out", str(out), "--quiet"]) == 0
    text = (out / "frontier.md").read_text()
    assert "| Greedy |" in text and "| RAOr (1) |" in text and "| RAOr (2) |" in text
    rows = list(csv.DictReader((out / "frontier.csv").open()))
    assert {(r["method"], float(r["budget"])) for r in rows} == {
        (m, b) for m in ("Greedy", "RAOr (1)", "RAOr (2)") for b in (2.5, 3.0)}
    assert all(int(r["instances"]) == 2 for r in rows) and (out / "frontier.png").stat().st_size > 0
    # every method ran on the same instances: the evaluations' seeds agree
    seeds = {}
    for folder in (out / "eval").iterdir():
        seeds[folder.name] = sorted({(r["budget"], r["seed"]) for r in csv.DictReader((folder / "results.csv").open())})
    assert len(set(map(tuple, seeds.values()))) == 1
    # a second call reuses every evaluation
    before = {f: (f / "results.csv").stat().st_mtime_ns for f in (out / "eval").iterdir()}
    assert main(["reproduce", "frontier", "--methods", "Greedy=greedy", "--raor-iterations", "1", "2",
                 "--budgets", "2.5", "3", "--episodes", "2", "--nodes", "30", "--out", str(out), "--quiet"]) == 0
    assert before == {f: (f / "results.csv").stat().st_mtime_ns for f in (out / "eval").iterdir()}
    # the interpolation in log time, by hand: halfway between 0.1 s and 0.4 s in log time is 0.2 s
    curve = [{"planning_time_s": 0.1, "cov_trace": 30.0}, {"planning_time_s": 0.4, "cov_trace": 10.0}]
    assert _interpolate_log_time(curve, 0.2) == "20.00"
    assert _interpolate_log_time(curve, 0.05).startswith("faster than")
    assert _interpolate_log_time(curve, 1.0).startswith("slower than")
    assert main(["reproduce", "frontier", "--methods", "nolabel", "--out", str(out)]) == 2


def test_table_of_trained_models_comes_from_one_evaluation(table, tmp_path):
    """``models=DIR``: nothing is collected or trained; the finished models in
    DIR/<algo>/light-<dataset> are evaluated with the behaviours and solvers in one run, each
    spec once (greedy planning is both the greedy data's behaviour and a solver), and a
    missing model leaves its cells empty with a warning."""
    import shutil

    out, _ = table
    models = tmp_path / "models"
    shutil.copytree(out / "runs" / "greedy" / "offripp", models / "offripp" / "light-greedy")
    config = TINY.replace(raor_extra=["raor:iterations=2"])
    with pytest.warns(UserWarning, match="no finished model in .*bc/light-greedy"):
        path = reproduce_table(config, tmp_path / "table", progress=False, models=models)
    assert not (tmp_path / "table" / "datasets").exists() and not (tmp_path / "table" / "runs").exists()
    results = list(csv.DictReader((tmp_path / "table" / "eval" / "results.csv").open()))
    spec = f"offripp:{models / 'offripp' / 'light-greedy'}"
    assert {r["method"] for r in results} == {spec, "greedy", "raor:iterations=1", "raor:iterations=2"}
    assert len(results) == 4 * 2 * 2  # four specs, two budgets, two instances
    text = path.read_text()
    assert "| BC | - | - |" in text and "| RAOr (raor:iterations=2) |" in text
    assert "Not trained yet (empty cells)" in text and "bc/light-greedy" in text
    rows = {(r["model"], float(r["budget"])): r for r in csv.DictReader(path.with_suffix(".csv").open())}
    trained = {(r["model"], float(r["budget"])): r for r in csv.DictReader((out / "table1.csv").open())}
    for budget in TINY.budgets:
        # the same model on the same instances as in the training table: the same cell
        assert float(rows[("OffRIPP", budget)]["mean_cov_trace"]) == pytest.approx(
            float(trained[("OffRIPP", budget)]["mean_cov_trace"]))
        ours = [float(r["cov_trace"]) for r in results if r["method"] == spec and float(r["budget"]) == budget]
        assert float(rows[("OffRIPP", budget)]["mean_cov_trace"]) == pytest.approx(sum(ours) / len(ours))
    # the same models again: the evaluation is reused; one more model: all evaluated again
    stamp = (tmp_path / "table" / "eval" / "results.csv").stat().st_mtime_ns
    with pytest.warns(UserWarning, match="no finished model"):
        reproduce_table(config, tmp_path / "table", progress=False, models=models)
    assert (tmp_path / "table" / "eval" / "results.csv").stat().st_mtime_ns == stamp
    shutil.copytree(out / "runs" / "greedy" / "bc", models / "bc" / "light-greedy")
    with pytest.warns(UserWarning) as caught:  # ppo-offline is still missing, and the set changed
        text = reproduce_table(config, tmp_path / "table", progress=False, models=models).read_text()
    assert any("evaluating all 5 again in one run" in str(w.message) for w in caught)
    # a model in another dataset's folder is refused, not tabulated in the wrong row
    wrong = tmp_path / "wrong"
    shutil.copytree(out / "runs" / "greedy" / "offripp", wrong / "offripp" / "light-expert")
    from offripp.config import ConfigError

    with pytest.raises(ConfigError, match="trained on the light 'greedy' data, not offripp on the light 'expert'"):
        reproduce_table(config.replace(behaviours=["expert"], algos=["offripp"]), tmp_path / "wrong-table",
                        progress=False, models=wrong)
    assert "| BC | - |" not in text
    assert len(list(csv.DictReader((tmp_path / "table" / "eval" / "results.csv").open()))) == 5 * 2 * 2
    # a model of another scale (the paper's models under the quick preset) is refused too
    with pytest.raises(ConfigError, match=rf"trained on {TINY.dataset_episodes} episodes of data; this "
                                          rf"reproduction's datasets have {TINY.dataset_episodes + 1}"):
        reproduce_table(config.replace(dataset_episodes=TINY.dataset_episodes + 1), tmp_path / "other-scale",
                        progress=False, models=models)
    # the same models named by another path: the finished evaluation is reused, not redone
    stamp = (tmp_path / "table" / "eval" / "results.csv").stat().st_mtime_ns
    relative = Path(os.path.relpath(models))
    with pytest.warns(UserWarning, match="no finished model"):  # ppo-offline
        reproduce_table(config, tmp_path / "table", progress=False, models=relative)
    assert (tmp_path / "table" / "eval" / "results.csv").stat().st_mtime_ns == stamp


def test_the_papers_numbers_stand_beside_ours(tmp_path):
    """Every cell of the paper's Table I that the reproduction has is in the table and its CSV,
    at the paper's budgets; a budget or row the paper lacks gets "-"."""
    from offripp.eval.reproduce import write_table
    from offripp.eval.results import EpisodeResult

    def row(method, budget, trace):
        return EpisodeResult(method=method, budget=budget, episode=0, seed=1, cov_trace=trace, rmse=0.1,
                             success=True, planning_time_s=0.1, steps=10, env_time_s=0.1, path_length=budget,
                             remaining_budget=0.0, episode_return=0.0)

    config = ReproduceConfig(behaviours=["expert", "medium"], algos=["offripp", "bc"], budgets=[6.0, 8.0, 7.0],
                             eval_episodes=1, raor_extra=["raor:iterations=16"])
    keys = ["expert/offripp", "expert/bc", "expert/behaviour", "medium/bc", "solver/greedy", "solver/raor",
            "solver/raor1"]
    rows = [(key, row(key, budget, 10.0 + index)) for index, key in enumerate(keys) for budget in config.budgets]
    text = write_table(rows, config, tmp_path).read_text()
    assert "| Model | Budget 6 | Budget 8 | Budget 7 | Paper (budget 6 / 8 / 7) |" in text
    assert "| OffRIPP | 10.00 ± 0.00 | 10.00 ± 0.00 | 10.00 ± 0.00 | 23.28 ± 5.80 / 7.83 ± 2.87 / - |" in text
    assert "| 30.84 ± 14.02 / 9.93 ± 5.03 / - |" in text  # BC on the expert data
    assert "| 48.08 ± 33.02 / 23.59 ± 19.07 / - |" in text  # BC on the medium data
    assert "| 49.47 ± 20.29 / 19.87 ± 7.71 / - |" in text  # RAOr
    assert text.count("| 73.21 ± 99.80 / 65.00 ± 102.84 / - |") == 1  # greedy planning (the solver row)
    assert "| RAOr (raor:iterations=16) | 16.00 ± 0.00 | 16.00 ± 0.00 | 16.00 ± 0.00 | - / - / - |" in text
    csv_rows = {(r["dataset"], r["model"], float(r["budget"])): r
                for r in csv.DictReader(tmp_path.joinpath("table1.csv").open())}
    assert float(csv_rows[("medium", "BC", 8.0)]["paper_mean"]) == 23.59
    assert float(csv_rows[("medium", "BC", 8.0)]["paper_std"]) == 19.07
    assert csv_rows[("medium", "BC", 7.0)]["paper_mean"] == ""
    assert csv_rows[("expert", "Behavior Policy (Dataset)", 6.0)]["paper_mean"] == "18.48"


def test_a_sampled_row_exists_only_for_a_sampling_policy_on_a_sampling_behaviours_data():
    run = Path("runs/bc/fruit3d-medium")
    # BC and offline PPO have a policy to sample; fruit3d's snapshots sample, greedy planning does not
    assert sampled_method_spec("bc", "medium", "fruit3d", run) == f"bc:path={run},mode=sample"
    assert sampled_method_spec("ppo-offline", "expert", "fruit3d", run) == f"catnipp:path={run / 'model.pt'},mode=sample"
    assert sampled_method_spec("bc", "greedy", "fruit3d", run) is None
    assert sampled_method_spec("bc", "expert", "light", run) is None  # light's behaviours play arg-max
    assert sampled_method_spec("offripp", "medium", "fruit3d", run) is None  # OffRIPP deploys arg-max (Eq. 6)
