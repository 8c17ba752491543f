"""Shipped policies are found by name and by their documented models/ paths from any folder,
in the checkout and through OFFRIPP_MODELS_DIR (the wheel's own copy is exercised by
scripts/check_wheel.sh, which installs it outside the checkout)."""

from __future__ import annotations

import json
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


def test_the_readme_headline_table_is_the_model_cards_and_the_paper():
    """Every learned row of the README's Table I is the evaluation its model card records
    (``| **this model** | mean ± std ...``) and, beside it, the paper's cell
    (offripp.eval.anchors): the landing page cannot drift from the shipped models."""
    import re

    from offripp.eval.anchors import paper_table_cell

    readme = (CHECKOUT_MODELS.parent / "README.md").read_text()
    section = readme[readme.index("## Headline result"):]
    section = section[:section.index("\n## ")]
    blocks = {"Expert dataset": "expert", "Medium dataset": "medium", "Greedy planning dataset": "greedy"}
    rows = {"OffRIPP": "offripp", "BC": "bc", "CAtNIPP (Offline Trained), 10% of one pass": "ppo-offline"}
    block, checked = None, set()
    for line in section.splitlines():
        if not line.startswith("| ") or line.startswith("|---"):
            continue
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if cells[0].startswith("**"):
            block = blocks.get(cells[0].strip("*"))
            continue
        if block is None or cells[0] not in rows:
            continue
        algo = rows[cells[0]]
        card = (CHECKOUT_MODELS / algo / f"light-{block}" / "README.md").read_text()
        means = [float(m) for m in re.findall(r"([\d.]+) ± [\d.]+ \(n = 50\)", card.split("| **this model** |")[1]
                                                                             .splitlines()[0])]
        assert [float(c) for c in cells[1:4]] == means, (block, algo)
        assert [float(c) for c in cells[4:7]] == [paper_table_cell("light", block, algo, b)[0] for b in (6, 8, 10)]
        checked.add((block, algo))
    assert {(b, a) for b in blocks.values() for a in ("offripp", "bc")} <= checked
