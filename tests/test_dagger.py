"""Labelled collections (a solver labels the states another behaviour visits) and training on
several datasets at once: the pieces of offline expert iteration (DAgger rounds)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from offripp.algos import train_offline
from offripp.algos.bc import bc_preset
from offripp.collect import collect
from offripp.config import CollectConfig, ConfigError, LightConfig
from offripp.data.reader import OfflineDataset, validate_dataset
from offripp.data.sequences import dataset_sequences, dataset_sha256
from offripp.nets.checkpoint import load_checkpoint

ENV = LightConfig(num_nodes=40, budget_range=(2.0, 3.0))


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("dagger")
    base = CollectConfig(behaviour="greedy", episodes=3, episodes_per_shard=2, env=ENV, workers=1)
    collect(base, root / "greedy", progress=False)
    collect(base.replace(labeller="raor:iterations=2"), root / "labelled", progress=False)
    collect(base.replace(labeller="raor:iterations=2", labeller_drives=1.0), root / "solver-drives", progress=False)
    collect(base.replace(labeller="raor:iterations=2", labeller_drives=0.5, seed=1), root / "mixed", progress=False)
    return root


def test_a_labeller_that_never_drives_leaves_the_behaviours_episodes_unchanged(folders):
    plain = list(OfflineDataset(folders / "greedy").iter_episodes())
    labelled = list(OfflineDataset(folders / "labelled").iter_episodes())
    for a, b in zip(plain, labelled):
        assert np.array_equal(a.action, b.action) and np.array_equal(a.reward, b.reward)
        assert a.solver_action is None and b.solver_action is not None
        assert b.solver_action.shape == b.action.shape and b.solver_scores.shape == (len(b), 20)
        # The label is the labeller's best-scored first move.
        chosen = b.solver_scores[np.arange(len(b)), b.solver_action]
        assert np.array_equal(chosen, np.nanmin(b.solver_scores, axis=1))
    assert validate_dataset(folders / "labelled", replay=True) == []


def test_a_labeller_that_always_drives_executes_its_labels(folders):
    for episode in OfflineDataset(folders / "solver-drives").iter_episodes():
        assert np.array_equal(episode.action, episode.solver_action)
    mixed = list(OfflineDataset(folders / "mixed").iter_episodes())
    agree = np.concatenate([e.action == e.solver_action for e in mixed])
    assert 0 < agree.mean() < 1  # some moves the behaviour's, some the solver's
    assert validate_dataset(folders / "mixed", replay=True) == []


def test_labelled_identity_and_checks():
    plain = CollectConfig(behaviour="greedy", env=ENV)
    assert "labeller" not in plain.identity()  # unlabelled datasets keep their former identity
    assert plain.replace(labeller="raor").identity()["labeller"] == "raor"
    with pytest.raises(ConfigError, match="labeller_drives"):
        plain.replace(labeller_drives=0.5).validate()
    with pytest.raises(ConfigError, match="light"):
        CollectConfig(task="fruit3d", labeller="raor").validate()


def test_sequences_take_the_solver_labels_where_the_data_has_them(folders):
    labelled = OfflineDataset(folders / "labelled")
    plain = OfflineDataset(folders / "greedy")
    by_label = list(dataset_sequences(labelled, 0, shuffle=False, actions="solver"))
    episodes = list(labelled.iter_episodes())
    assert all(np.array_equal(s.actions, e.solver_action) for s, e in zip(by_label, episodes))
    unlabelled = list(dataset_sequences(plain, 0, shuffle=False, actions="solver"))
    assert all(np.array_equal(s.actions, e.action) for s, e in zip(unlabelled, plain.iter_episodes()))
    with pytest.raises(ValueError, match="actions"):
        next(dataset_sequences(plain, 0, actions="labels"))


def test_several_datasets_are_one_shuffled_dataset(folders):
    one = OfflineDataset(folders / "greedy")
    # A single dataset draws what it drew before lists existed; a list of one is the same.
    alone = [s.actions.tolist() for s in dataset_sequences(one, 3, seed=2)]
    listed = [s.actions.tolist() for s in dataset_sequences([one], 3, seed=2)]
    assert alone == listed and dataset_sha256([one]) == dataset_sha256(one)
    two = [one, OfflineDataset(folders / "mixed")]
    union = [tuple(s.actions.tolist()) for s in dataset_sequences(two, 0, seed=0)]
    expected = [tuple(e.action.tolist()) for d in two for e in d.iter_episodes()]
    assert sorted(union) == sorted(expected)
    assert dataset_sha256(two) != dataset_sha256(one)


def test_bc_trains_on_solver_labels_of_several_datasets(folders, tmp_path):
    datasets = [folders / "labelled", folders / "mixed"]
    config = bc_preset("quick").replace(epochs=1.0, actions="solver", batch_transitions=32)
    model = train_offline("bc", datasets, tmp_path / "run", config, progress=False)
    payload = load_checkpoint(model)
    recorded = payload["dataset"]
    assert recorded["paths"] == [str(p) for p in datasets]
    assert recorded["episodes"] == 6
    assert recorded["sha256"] == dataset_sha256([OfflineDataset(p) for p in datasets])
    assert payload["config"]["actions"] == "solver"


def test_rounds_at_other_budgets_train_together_other_envs_do_not(folders, tmp_path):
    """A round collected at a wider budget range is the same env (each episode keeps its own
    budget): it trains with the others. A round on other graphs (node count) is refused."""
    base = CollectConfig(behaviour="greedy", episodes=2, episodes_per_shard=2, workers=1, labeller="raor:iterations=2")
    collect(base.replace(env=ENV.replace(budget_range=(3.0, 4.0))), tmp_path / "wider", progress=False)
    collect(base.replace(env=ENV.replace(num_nodes=30)), tmp_path / "smaller", progress=False)
    budgets = [e.instance.budget for e in OfflineDataset(tmp_path / "wider").iter_episodes()]
    assert all(3.0 <= b <= 4.0 for b in budgets)  # not ENV's (2, 3)
    config = bc_preset("quick").replace(epochs=1.0, actions="solver", batch_transitions=32)
    model = train_offline("bc", [folders / "labelled", tmp_path / "wider"], tmp_path / "run", config, progress=False)
    assert load_checkpoint(model)["dataset"]["episodes"] == 5
    with pytest.raises(ConfigError, match="not of one task and env configuration"):
        train_offline("bc", [folders / "labelled", tmp_path / "smaller"], tmp_path / "refused", config, progress=False)


def test_bc_starts_from_a_given_checkpoint(folders, tmp_path):
    import torch

    first = train_offline("bc", folders / "labelled", tmp_path / "first",
                          bc_preset("quick").replace(epochs=0.01, batch_transitions=8), progress=False)
    start = load_checkpoint(first)["model"]
    # A run that starts from it with a zero learning rate keeps its weights exactly.
    config = bc_preset("quick").replace(epochs=0.01, batch_transitions=8, lr=1e-30, init_from=str(first))
    again = load_checkpoint(train_offline("bc", folders / "labelled", tmp_path / "again", config, progress=False))
    assert all(torch.allclose(start[k], again["model"][k], rtol=0, atol=1e-20) for k in start)


def test_score_targets_by_hand():
    from offripp.data.sequences import score_targets

    nan = np.nan
    scores = np.array([[10.0, 11.0, nan, 10.0], [nan, nan, nan, nan], [4.0, nan, 2.0, nan]])
    got = score_targets(scores, 0.1)
    # step 0: q / q_min - 1 = 0, 0.1, -, 0 -> weights 1, e^-1, 0, 1
    w = np.array([1.0, np.exp(-1.0), 0.0, 1.0])
    assert np.allclose(got[0], w / w.sum(), rtol=1e-6)
    assert np.all(got[1] == 0)  # nothing scored
    # step 2: q_min = 2: 4 / 2 - 1 = 1 -> e^-10 against 1
    assert np.allclose(got[2], [np.exp(-10) / (1 + np.exp(-10)), 0, 1 / (1 + np.exp(-10)), 0], rtol=1e-5)
    with pytest.raises(ValueError):
        score_targets(scores, 0.0)


def test_soft_targets_of_one_hot_equal_the_nll_and_bc_trains_on_scores(folders, tmp_path):
    import torch

    from offripp.algos.bc import bc_loss
    from offripp.nets import CatnippNet
    from offripp.nets.batch import make_sequence_batch

    labelled = OfflineDataset(folders / "labelled")
    episodes = list(dataset_sequences(labelled, 0, shuffle=False, actions="solver", score_temperature=0.05))
    assert all(e.target_probs is not None and np.allclose(e.target_probs.sum(axis=1), 1) for e in episodes)
    # The label is the solver's best-scored move, so it carries the largest target weight.
    assert all(np.array_equal(e.target_probs.argmax(axis=1), e.actions) for e in episodes)
    torch.manual_seed(0)
    net = CatnippNet()
    hard = make_sequence_batch(episodes)
    one_hot = [type(e)(e.observations, e.actions, e.rewards, e.terminated,
                       np.eye(20, dtype=np.float32)[e.actions]) for e in episodes]
    soft = make_sequence_batch(one_hot)
    hard.target_probs = None
    with torch.no_grad():
        assert torch.allclose(bc_loss(net, hard), bc_loss(net, soft), rtol=1e-6)
    config = bc_preset("quick").replace(epochs=1.0, batch_transitions=32, actions="solver", score_temperature=0.05)
    model = train_offline("bc", folders / "labelled", tmp_path / "soft", config, progress=False)
    assert load_checkpoint(model)["config"]["score_temperature"] == 0.05


def test_solver_targets_on_data_without_them_are_refused(folders, tmp_path):
    for config in (bc_preset("quick").replace(actions="solver"), bc_preset("quick").replace(score_temperature=0.1)):
        with pytest.raises(ConfigError, match="solver"):
            train_offline("bc", folders / "greedy", tmp_path / "run", config, progress=False)


def test_a_driving_labeller_marks_the_behaviours_probabilities_as_not_meaningful(tmp_path):
    from offripp.shipped import resolve_model_path

    expert = f"catnipp:{resolve_model_path('expert')}"
    config = CollectConfig(behaviour=expert, episodes=2, episodes_per_shard=2, env=ENV, workers=1,
                           labeller="raor:iterations=1", labeller_drives=0.5)
    collect(config, tmp_path / "mixed", progress=False)
    manifest = OfflineDataset(tmp_path / "mixed").manifest
    assert not any(e.has_probs for e in OfflineDataset(tmp_path / "mixed").iter_episodes())
    assert not any(name.startswith("labeller:") for name in manifest["behaviour_weights"])  # raor has no files
    # A labeller with weights files has them recorded (and checked on resume) like a behaviour's.
    labelled_by_net = config.replace(labeller=expert, labeller_drives=0.0, behaviour="greedy")
    collect(labelled_by_net, tmp_path / "net-labels", progress=False)
    weights = OfflineDataset(tmp_path / "net-labels").manifest["behaviour_weights"]
    name = Path(resolve_model_path("expert")).name
    assert set(weights) == {f"labeller:{name}"} and len(weights[f"labeller:{name}"]) == 64


def test_init_from_takes_a_run_folder_and_is_recorded(folders, tmp_path):
    from offripp.io import sha256_file

    first = train_offline("bc", folders / "labelled", tmp_path / "first",
                          bc_preset("quick").replace(epochs=0.01, batch_transitions=8), progress=False)
    config = bc_preset("quick").replace(epochs=0.01, batch_transitions=8, init_from=str(tmp_path / "first"))
    again = load_checkpoint(train_offline("bc", folders / "labelled", tmp_path / "again", config, progress=False))
    assert again["dataset"]["init_sha256"] == sha256_file(first)


def test_the_offset_penalty_is_a_bc_flag_and_keeps_the_pointer_out_of_the_clip(folders, tmp_path, capsys):
    import csv

    from offripp.algos.bc import BCConfig
    from offripp.cli import main

    run = tmp_path / "penalised"
    assert main(["train", "--algo", "bc", "--preset", "quick", "--dataset", str(folders / "labelled"), "--out", str(run),
                 "--epochs", "0.5", "--offset-penalty", "1.5", "--threads", "1", "--quiet"]) == 0
    assert BCConfig.load(run / "config.json").offset_penalty == 1.5
    with (run / "log.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert rows and all(0.0 <= float(r["saturated"]) <= 1.0 for r in rows)
    assert main(["train", "--algo", "offripp", "--dataset", str(folders / "labelled"), "--out", str(tmp_path / "x"),
                 "--offset-penalty", "1", "--quiet"]) == 2
    assert "--offset-penalty is an option of --algo bc" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="offset_penalty"):
        BCConfig(offset_penalty=-1.0).validate()
