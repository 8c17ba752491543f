"""Shipped policies are found by name and by their documented models/ paths from any folder,
in the checkout and through OFFRIPP_MODELS_DIR (the wheel's own copy is exercised by
scripts/check_wheel.sh, which installs it outside the checkout)."""

from __future__ import annotations

import json
import re
import shutil

import pytest
import torch

from offripp.algos import ALGORITHMS
from offripp.envs.fruit3d import Fruit3DEnv
from offripp.envs.light import LightIntensityEnv
from offripp.io import sha256_file
from offripp.planners import make_planner, weights_digests
from offripp.shipped import (CHECKOUT_MODELS, DEPLOYABLE, MODELS_ENV_VAR, NAMED_POLICIES, ShippedModelError,
                             models_dir, resolve_model_path, shipped_model)


def test_every_named_policy_and_deployable_pattern_exists_in_the_checkout():
    assert models_dir() == CHECKOUT_MODELS
    for relative in NAMED_POLICIES.values():
        assert shipped_model(relative).is_file()
    # Each pattern for the light and fruit3d policies matches files (the offline-run folders
    # are matched once such runs are shipped).
    for pattern in DEPLOYABLE:
        if pattern.startswith(("light/", "fruit3d/")):
            assert list(CHECKOUT_MODELS.glob(pattern)), pattern


def test_names_and_models_paths_resolve_from_another_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no models/ here
    assert resolve_model_path("expert") == CHECKOUT_MODELS / "light" / "catnipp-expert.pt"
    assert resolve_model_path("models/light/medium/ep000256.pt") == CHECKOUT_MODELS / "light/medium/ep000256.pt"
    assert str(resolve_model_path("elsewhere/x.pt")) == "elsewhere/x.pt"  # left for the loader to report
    planner = make_planner("catnipp:expert")
    assert planner.name.endswith("models/light/catnipp-expert.pt")  # the file it plays
    assert weights_digests("catnipp:expert") == weights_digests(f"catnipp:{CHECKOUT_MODELS}/light/catnipp-expert.pt")


def test_a_models_folder_named_by_the_setting_is_used(tmp_path, monkeypatch):
    copy = tmp_path / "robot-models"
    (copy / "light").mkdir(parents=True)
    shutil.copy(CHECKOUT_MODELS / "light" / "catnipp-expert.pt", copy / "light" / "catnipp-expert.pt")
    monkeypatch.setenv(MODELS_ENV_VAR, str(copy))
    monkeypatch.chdir(tmp_path)
    assert models_dir() == copy
    assert resolve_model_path("expert") == copy / "light" / "catnipp-expert.pt"
    with pytest.raises(ShippedModelError, match=f"not found in {copy}.*{MODELS_ENV_VAR}"):
        resolve_model_path("medium")
    monkeypatch.setenv(MODELS_ENV_VAR, str(tmp_path / "missing"))
    with pytest.raises(ShippedModelError, match="is not a folder"):
        models_dir()


def _shipped_runs() -> list:
    return sorted(path for algo in ALGORITHMS for path in (CHECKOUT_MODELS / algo).glob("*/") if path.is_dir())


@pytest.mark.parametrize("run", _shipped_runs(), ids=lambda path: f"{path.parent.name}/{path.name}")
def test_every_shipped_offline_run_is_finished_documented_and_plays(run, tmp_path, monkeypatch):
    """A shipped run folder holds a finished model, or a held-out pick among a training's
    snapshots (``pick.json`` records its SHA-256), without training state; its config and its
    card; a paper table's cell (``light-expert``, ``fruit3d-greedy``, ...) trained on the
    paper's 18,500 episodes; and its documented spec plays a whole episode from another folder."""
    payload = torch.load(run / "model.pt", map_location="cpu", weights_only=False)
    assert "training" not in payload
    if (run / "pick.json").exists():  # a snapshot, or a finished model that won the pick
        assert payload.get("snapshot") is True or payload["complete"] is True
        assert json.loads((run / "pick.json").read_text())["sha256"] == sha256_file(run / "model.pt")
    else:
        assert payload["complete"] is True
    episodes = payload["dataset"]["episodes"]
    if run.name.split("-")[1] in ("expert", "medium", "greedy"):
        assert episodes == 18500
    assert len(payload["dataset"]["sha256"]) == 64
    card = (run / "README.md").read_text()
    assert payload["dataset"]["sha256"] in card and "## Evaluation" in card and "## Retrain" in card
    assert f"{episodes:,}-episode" in card
    monkeypatch.chdir(tmp_path)
    # a Table II model (models/ALGO/fruit3d-NAME) plays the 3D fruit task, on a small lattice
    task = payload["dataset"]["task"]
    planner = make_planner(ALGORITHMS[run.parent.name].planner(f"models/{run.parent.name}/{run.name}"), task=task)
    env = (Fruit3DEnv(budget=2.0, lattice_size=10) if task == "fruit3d"
           else LightIntensityEnv(num_nodes=100, budget_range=(4.0, 4.0)))
    obs, _ = env.reset(seed=3)
    planner.reset(obs, env)
    done, steps = False, 0
    while not done:
        obs, _, terminated, truncated, _ = env.step(planner.act(obs))
        done, steps = terminated or truncated, steps + 1
    assert steps > 1


_README_BLOCKS = {"Expert dataset": "expert", "Medium dataset": "medium", "Greedy planning dataset": "greedy"}


def _readme_headline_rows(title: str) -> list[tuple[str, str, list[float]]]:
    """(dataset, row name, numbers) of each row of the README's headline table under ``title``."""
    readme = (CHECKOUT_MODELS.parent / "README.md").read_text()
    section = readme[readme.index(f"## {title}\n"):]
    section = section[:section.index("\n## ")]
    block, rows = None, []
    for line in section.splitlines():
        if not line.startswith("| ") or line.startswith("|---") or line.startswith("| Model |"):
            continue
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if cells[0].startswith("**"):
            block = _README_BLOCKS.get(cells[0].strip("*"))
            continue
        if block is not None:
            rows.append((block, cells[0], [float(c) for c in cells[1:7]]))
    return rows


def _card_means(card: str, table: int = 0) -> list[float]:
    """The means of a model card's ``| **this model** |`` row in its ``table``-th results table."""
    line = card.split("| **this model** |")[1 + table].splitlines()[0]
    return [float(m) for m in re.findall(r"([\d.]+) ± [\d.]+ \(n = 50\)", line)]


def test_the_readme_headline_table_is_the_model_cards_and_the_paper():
    """Every learned row of the README's Table I is the evaluation its model card records
    (``| **this model** | mean ± std ...``) and, beside it, the paper's cell
    (offripp.eval.anchors): the landing page cannot drift from the shipped models."""
    from offripp.eval.anchors import paper_table_cell

    rows = {"OffRIPP": "offripp", "BC": "bc", "CAtNIPP (Offline Trained), 10% of one pass": "ppo-offline"}
    checked = set()
    for block, name, numbers in _readme_headline_rows("Headline result: Table I at paper scale"):
        if name not in rows:
            continue
        algo = rows[name]
        card = (CHECKOUT_MODELS / algo / f"light-{block}" / "README.md").read_text()
        assert numbers[:3] == _card_means(card), (block, algo)
        assert numbers[3:] == [paper_table_cell("light", block, algo, b)[0] for b in (6, 8, 10)]
        checked.add((block, algo))
    assert {(b, a) for b in _README_BLOCKS.values() for a in ("offripp", "bc")} <= checked


# The one cell of Table II's evaluation run (AVX-512) that differs from its model card
# (evaluated on AVX2, where a few float32 results round otherwise and an episode went another
# way): docs/results.md, "Table II at paper scale"
TABLE2_CELLS_OFF_THEIR_CARD = {("greedy", "offripp", 2)}  # (dataset, algorithm, budget index)
# Table II's row names (the paper's) and the rows of anchors.paper_table_cell
_TABLE2_ROWS = {"Behavior Policy (Dataset)": "behaviour", "OffRIPP": "offripp", "BC": "bc",
                "3D RL-based IPP (Offline Trained), 10% of one pass": "ppo-offline"}


def _table2_run() -> list[dict[str, str]]:
    """The committed CSV of Table II's one evaluation run, one record per (dataset, row, budget)."""
    import csv

    return list(csv.DictReader((CHECKOUT_MODELS.parent / "docs/figures/table2-paper.csv").open()))


def _table2_cells(run: list[dict[str, str]], block: str, name: str) -> list[dict[str, str]]:
    """The run's records of one row of one dataset block, by budget."""
    return sorted((r for r in run if r["dataset"] == block and r["model"] == name), key=lambda r: float(r["budget"]))


def test_the_readme_table2_is_its_evaluation_run_the_cards_and_the_paper():
    """Every row of the README's Table II is the committed CSV of its one evaluation run
    (docs/figures/table2-paper.csv, % of N) beside the paper's cell; every learned cell of that
    run is its model card's own evaluation to the last digit, but the one documented cell
    evaluated on another CPU kind (within 0.1 points)."""
    from offripp.eval.anchors import paper_table_cell

    rows, run = _TABLE2_ROWS, _table2_run()

    def means(block: str, name: str, column: str) -> list[float]:
        return [round(float(r[column]), 2) for r in _table2_cells(run, block, name)]

    readme = _readme_headline_rows("Headline result: Table II at paper scale")
    assert {(b, rows[n]) for b, n, _ in readme} == {(b, a) for b in _README_BLOCKS.values() for a in rows.values()}
    for block, name, numbers in readme:
        algo = rows[name]
        assert numbers[:3] == means(block, name, "mean_detection_rate_of_n"), (block, algo)
        assert numbers[3:] == [paper_table_cell("fruit3d", block, algo, b)[0] for b in (6, 8, 10)], (block, algo)
        if algo == "behaviour":
            continue
        card = (CHECKOUT_MODELS / algo / f"fruit3d-{block}" / "README.md").read_text()
        for table, column in ((0, "mean_detection_rate"), (1, "mean_detection_rate_of_n")):
            for b, (ours, theirs) in enumerate(zip(means(block, name, column), _card_means(card, table), strict=True)):
                if (block, algo, b) in TABLE2_CELLS_OFF_THEIR_CARD:
                    assert ours == pytest.approx(theirs, abs=0.1) and ours != theirs, (block, algo, column, b)
                else:
                    assert ours == theirs, (block, algo, column, b)


def test_the_results_pages_table2_is_its_evaluation_run_and_the_paper():
    """docs/results.md's Table II at paper scale (mean ± std in % of N, the paper's cells
    beside) is the committed CSV of its one evaluation run, row by row, and the paper's
    numbers: the hand-kept page cannot drift from the run it quotes."""
    from offripp.eval.anchors import paper_table_cell

    page = (CHECKOUT_MODELS.parent / "docs/results.md").read_text()
    section = page[page.index("### Table II at paper scale\n"):]
    section = section[:section.index("\n### ")]
    table = section[section.index("| Model |"):]
    table = table[:table.index("\n\n")]
    run, algos = _table2_run(), _TABLE2_ROWS
    block, seen = None, []
    for line in table.splitlines()[2:]:
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if cells[0].startswith("**"):
            block = {"Expert": "expert", "Medium": "medium", "Greedy": "greedy"}[cells[0].strip("*").split()[0]]
            continue
        assert [f"{float(r['mean_detection_rate_of_n']):.2f} ± {float(r['std_detection_rate_of_n']):.2f}"
                for r in _table2_cells(run, block, cells[0])] == cells[1:4], (block, cells[0])
        paper = [paper_table_cell("fruit3d", block, algos[cells[0]], b) for b in (6, 8, 10)] if cells[0] in algos else []
        expected = " / ".join(f"{mean:.2f} ± {std:.2f}" for mean, std in paper) if paper else "-"
        assert cells[4] == expected, (block, cells[0])
        seen.append((block, cells[0]))
    assert sorted(seen) == sorted({(r["dataset"], r["model"]) for r in run})  # every row of the run, once
