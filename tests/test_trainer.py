"""The shared offline fit loop (offripp.algos.trainer): a training killed with SIGKILL
mid-epoch and run again with the same command ends bit-identical to an uninterrupted one
(and while it runs, the same command started twice is refused);
every algorithm resumes exactly; the log is appended, not truncated; a checkpoint of another
dataset or config is refused; the in-progress copy stands in for a vanished run folder."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from offripp.algos import train_offline
from offripp.algos.bc import BCConfig
from offripp.algos.offripp import OffRIPPConfig
from offripp.algos.ppo import ppo_preset
from offripp.algos.trainer import FitOptions, ResumeError
from offripp.data.reader import OfflineDataset
from offripp.data.sequences import dataset_sequences as real_dataset_sequences
from offripp.data.sequences import dataset_sha256
from offripp.nets.checkpoint import load_checkpoint, save_checkpoint

CHILD = Path(__file__).with_name("_train_child.py")
# ~6 updates per epoch on the tiny dataset, both OffRIPP phases, target refreshes.
SMALL = {"offripp": OffRIPPConfig(batch_transitions=10, pretrain_steps=3, target_update_every=2, epochs=2.0),
         "bc": BCConfig(batch_transitions=10, epochs=2.0),
         # the model is the weight average, the trained weights are training state
         "bc-averaged": BCConfig(batch_transitions=10, epochs=2.0, weight_average=0.9),
         "ppo-offline": ppo_preset("quick").replace(batch_size=10, epochs=2)}


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return [{key: value for key, value in row.items() if key != "wall_s"} for row in csv.DictReader(handle)]


def _assert_same_weights(a: Path, b: Path) -> None:
    wa, wb = load_checkpoint(a)["model"], load_checkpoint(b)["model"]
    assert wa.keys() == wb.keys()
    for name in wa:
        assert torch.equal(wa[name], wb[name]), name


def _env() -> dict[str, str]:
    env = {key: value for key, value in os.environ.items()
           if key not in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")}
    env["OMP_NUM_THREADS"] = "1"
    return env


def test_sigkill_mid_epoch_then_the_same_command_gives_bit_identical_weights(tiny_greedy_dataset, tmp_path):
    config = tmp_path / "offripp.json"
    SMALL["offripp"].replace(threads=1).save(config)

    def command(run: Path, mode: str) -> list[str]:
        return [sys.executable, str(CHILD), mode, "train", "--algo", "offripp", "--dataset",
                str(tiny_greedy_dataset), "--config", str(config), "--out", str(run), "--quiet",
                "--checkpoint-every-steps", "2"]

    straight, killed = tmp_path / "straight", tmp_path / "killed"
    subprocess.run(command(straight, "run"), env=_env(), check=True, timeout=120, capture_output=True)
    child = subprocess.Popen(command(killed, "pause"), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 90
        while True:  # until the first mid-epoch checkpoint is on disk
            assert child.poll() is None, f"the training ended before it could be killed: {child.stderr.read()}"
            assert time.monotonic() < deadline, "no mid-epoch checkpoint appeared"
            if (killed / "model.pt").is_file():
                position = load_checkpoint(killed / "model.pt")
                if position["training"]["episodes_done"] > 0:
                    break
            time.sleep(0.05)
        # Frozen, the child still holds the run folder: the same command started again fails at
        # once, naming it, and leaves its checkpoint alone.
        child.send_signal(signal.SIGSTOP)
        held = (killed / "model.pt").read_bytes()
        second = subprocess.run(command(killed, "run"), env=_env(), timeout=120, capture_output=True, text=True)
        assert second.returncode != 0
        assert f"in use: another offripp process (pid {child.pid}) trains into it" in second.stderr, second.stderr
        assert (killed / "model.pt").read_bytes() == held
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == -signal.SIGKILL
    before = load_checkpoint(killed / "model.pt")
    assert before["complete"] is False and before["training"]["epoch"] == 0
    subprocess.run(command(killed, "run"), env=_env(), check=True, timeout=120, capture_output=True)

    _assert_same_weights(straight / "model.pt", killed / "model.pt")
    after = load_checkpoint(killed / "model.pt")
    assert after["complete"] is True and "training" not in after
    assert after["steps"] == load_checkpoint(straight / "model.pt")["steps"]
    # the log holds every update once, with the uninterrupted run's values
    assert _rows(killed / "log.csv") == _rows(straight / "log.csv")


class _Killed(Exception):
    pass


def _dies_after(dataset: OfflineDataset, episodes: int):
    """An episode source that raises after handing out ``episodes`` episodes in all."""
    handed = 0

    def source(epoch: int):
        nonlocal handed
        for episode in real_dataset_sequences(dataset, epoch, 0, lazy=True):
            if handed == episodes:
                raise _Killed
            handed += 1
            yield episode
    return source


@pytest.mark.parametrize("case", ["offripp", "bc", "bc-averaged", "ppo-offline"])
def test_every_algorithm_resumes_exactly_and_appends_its_log(case, tiny_greedy_dataset, tmp_path, monkeypatch):
    import offripp.algos as algos  # train_offline reads its episodes through this name

    data = OfflineDataset(tiny_greedy_dataset)
    algo, config = case.split("-averaged")[0], SMALL[case]
    options = FitOptions(checkpoint_every_steps=1, progress=False)
    straight = train_offline(algo, data, tmp_path / "straight", config, ppo_passes=2.0, options=options)

    # killed in epoch 1 (episode 11 of 16), three updates after its last checkpoint's batch
    source = _dies_after(data, 11)
    monkeypatch.setattr(algos, "dataset_sequences", lambda d, epoch, seed, lazy, actions="action", score_temperature=None: source(epoch))
    with pytest.raises(_Killed):
        train_offline(algo, data, tmp_path / "run", config, ppo_passes=2.0,
                      options=FitOptions(checkpoint_every_steps=3, progress=False))
    checkpoint = load_checkpoint(tmp_path / "run" / "model.pt")
    assert checkpoint["complete"] is False and checkpoint["training"]["epoch"] == 1
    assert checkpoint["training"]["episodes_done"] > 0
    logged = _rows(tmp_path / "run" / "log.csv")
    assert len(logged) >= checkpoint["steps"]  # updates after the checkpoint were logged before the kill
    monkeypatch.setattr(algos, "dataset_sequences", real_dataset_sequences)
    resumed = train_offline(algo, data, tmp_path / "run", config, ppo_passes=2.0, options=options)

    _assert_same_weights(straight, resumed)
    rows = _rows(tmp_path / "run" / "log.csv")
    assert rows == _rows(tmp_path / "straight" / "log.csv")
    assert rows[:checkpoint["steps"]] == logged[:checkpoint["steps"]]


def _unfinished(dataset_dir: Path, run: Path, options: FitOptions | None = None) -> None:
    """An OffRIPP training of SMALL["offripp"] killed in its second epoch."""
    import offripp.algos as algos  # train_offline reads its episodes through this name

    source = _dies_after(OfflineDataset(dataset_dir), 11)
    algos.dataset_sequences = lambda d, epoch, seed, lazy, actions="action", score_temperature=None: source(epoch)
    try:
        with pytest.raises(_Killed):
            train_offline("offripp", dataset_dir, run, SMALL["offripp"],
                          options=options or FitOptions(checkpoint_every_steps=1, progress=False))
    finally:
        algos.dataset_sequences = real_dataset_sequences


def test_a_checkpoint_of_another_dataset_is_refused(tiny_greedy_dataset, tmp_path):
    run = tmp_path / "run"
    _unfinished(tiny_greedy_dataset, run)
    payload = load_checkpoint(run / "model.pt")
    assert payload["dataset"]["sha256"] == dataset_sha256(OfflineDataset(tiny_greedy_dataset))
    payload["dataset"]["sha256"] = "0" * 64  # as if the dataset had been collected differently
    del payload["format"]
    save_checkpoint(payload, run / "model.pt")
    with pytest.raises(ResumeError, match="SHA-256"):
        train_offline("offripp", tiny_greedy_dataset, run, SMALL["offripp"], progress=False)


def test_the_in_progress_copy_resumes_a_vanished_run_and_is_removed_at_the_end(tiny_greedy_dataset, tmp_path):
    copy = tmp_path / "models" / "in-progress" / "tiny"
    options = FitOptions(checkpoint_every_steps=1, progress=False, in_progress_dir=copy)
    _unfinished(tiny_greedy_dataset, tmp_path / "run", options)
    assert sorted(p.name for p in copy.iterdir()) == ["config.json", "log.csv", "model.pt"]
    assert load_checkpoint(copy / "model.pt")["complete"] is False
    for path in (tmp_path / "run").iterdir():  # the machine and its ignored files are gone
        path.unlink()
    (tmp_path / "run").rmdir()
    resumed = train_offline("offripp", tiny_greedy_dataset, tmp_path / "run", SMALL["offripp"], options=options)
    assert not copy.exists()
    straight = train_offline("offripp", tiny_greedy_dataset, tmp_path / "straight", SMALL["offripp"], progress=False)
    _assert_same_weights(straight, resumed)


def test_cli_resume_takes_algorithm_config_and_dataset_from_the_checkpoint(tiny_greedy_dataset, tmp_path, capsys):
    from offripp.cli import main

    run = tmp_path / "run"
    _unfinished(tiny_greedy_dataset, run)
    assert main(["train", "--resume", str(run), "--quiet"]) == 0
    assert "model:" in capsys.readouterr().out
    straight = train_offline("offripp", tiny_greedy_dataset, tmp_path / "straight", SMALL["offripp"], progress=False)
    _assert_same_weights(straight, run / "model.pt")
    assert main(["train", "--algo", "bc", "--resume", str(run), "--quiet"]) == 2
    assert "is a offripp run" in capsys.readouterr().err


def test_sigterm_writes_a_checkpoint_at_the_next_update_and_the_run_resumes(tiny_greedy_dataset, tmp_path):
    handed = 0

    def terminated_midway(epoch: int):
        nonlocal handed
        for episode in real_dataset_sequences(OfflineDataset(tiny_greedy_dataset), epoch, 0, lazy=True):
            handed += 1
            if handed == 5:  # as a machine's scheduler stops a process
                os.kill(os.getpid(), signal.SIGTERM)
            yield episode

    from offripp.algos.offripp import train_offripp
    from offripp.algos.trainer import TrainingStopped

    data = OfflineDataset(tiny_greedy_dataset)
    options = FitOptions(progress=False)  # no periodic checkpoint would come before the end
    previous = signal.getsignal(signal.SIGTERM)
    with pytest.raises(TrainingStopped) as stopped:
        train_offripp(SMALL["offripp"], terminated_midway, tmp_path / "run", data.num_transitions, options=options)
    assert stopped.value.code == 128 + signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is previous
    checkpoint = load_checkpoint(tmp_path / "run" / "model.pt")
    assert checkpoint["complete"] is False and 0 < checkpoint["training"]["episodes_done"] < 8

    def source(epoch: int):
        return real_dataset_sequences(data, epoch, 0, lazy=True)

    resumed = train_offripp(SMALL["offripp"], source, tmp_path / "run", data.num_transitions, options=options)
    straight = train_offripp(SMALL["offripp"], source, tmp_path / "straight", data.num_transitions, options=options)
    _assert_same_weights(straight, resumed)


def test_snapshots_keep_the_weights_every_n_updates_also_across_a_resume(tiny_greedy_dataset, tmp_path, monkeypatch):
    import warnings

    import offripp.algos as algos  # train_offline reads its episodes through this name
    from offripp.planners import make_planner

    data = OfflineDataset(tiny_greedy_dataset)
    options = FitOptions(snapshot_every_steps=2, checkpoint_every_steps=3, progress=False)
    # a stale snapshot of an earlier training in the folder is not this training's
    (tmp_path / "straight" / "snapshots").mkdir(parents=True)
    save_checkpoint({"model": {}}, tmp_path / "straight" / "snapshots" / "step9999999.pt")
    straight = train_offline("offripp", data, tmp_path / "straight", SMALL["offripp"], options=options)
    steps = load_checkpoint(straight)["steps"]
    snapshots = sorted((tmp_path / "straight" / "snapshots").glob("*.pt"))
    assert [p.name for p in snapshots] == [f"step{k:07d}.pt" for k in range(2, steps + 1, 2)]
    first = load_checkpoint(snapshots[0])
    assert first["steps"] == 2 and first["snapshot"] is True and first["complete"] is False
    assert "training" not in first  # weights only, not a resumable checkpoint
    last = load_checkpoint(snapshots[-1])["steps"]
    assert last == steps - steps % 2
    if steps % 2:  # the final model is one update past the last snapshot
        assert not all(torch.equal(a, b) for a, b in zip(load_checkpoint(snapshots[-1])["model"].values(),
                                                          load_checkpoint(straight)["model"].values()))
    else:
        _assert_same_weights(snapshots[-1], straight)  # the last update's snapshot is the final model

    # killed in its second epoch and resumed: the same snapshots, weight for weight
    source = _dies_after(data, 11)
    monkeypatch.setattr(algos, "dataset_sequences", lambda d, epoch, seed, lazy, actions="action", score_temperature=None: source(epoch))
    with pytest.raises(_Killed):
        train_offline("offripp", data, tmp_path / "run", SMALL["offripp"], options=options)
    monkeypatch.setattr(algos, "dataset_sequences", real_dataset_sequences)
    train_offline("offripp", data, tmp_path / "run", SMALL["offripp"], options=options)
    resumed = sorted((tmp_path / "run" / "snapshots").glob("*.pt"))
    assert [p.name for p in resumed] == [p.name for p in snapshots]
    for a, b in zip(snapshots, resumed):
        _assert_same_weights(a, b)

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a snapshot is no unfinished training to warn about
        planner = make_planner(f"offripp:{snapshots[0]}")
    assert planner is not None
    with pytest.raises(ValueError, match="--snapshot-every-steps"):
        FitOptions(snapshot_every_steps=0)
