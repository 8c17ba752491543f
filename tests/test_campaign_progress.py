"""scripts/campaign_progress.py, the progress lines of the campaigns' ``status``: shares and
paces against hand-computed values on made-up manifests, shard times and training logs."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from _helpers import load_script


@pytest.fixture(scope="module")
def progress():
    return load_script("campaign_progress")


def _dataset(folder: Path, shard_times: list[float], num_shards: int, transitions: int = 100,
             seconds: float = 0.0) -> Path:
    """A dataset folder whose shards were written at ``shard_times``, each collected in ``seconds``."""
    folder.mkdir(parents=True)
    shards = {}
    for index, written in enumerate(shard_times):
        name = f"shard-{index:05d}.npz"
        (folder / name).write_bytes(b"")
        os.utime(folder / name, (written, written))
        shards[str(index)] = {"shard": index, "file": name, "transitions": transitions, "seconds": seconds}
    (folder / "manifest.json").write_text(json.dumps({"format": "offripp-dataset-v1", "num_shards": num_shards,
                                                      "shards": shards, "complete": len(shards) == num_shards}))
    return folder


def _log(path: Path, rows: list[tuple[int, float]], written: float) -> Path:
    """A training log of (transitions, wall_s) rows, last written at ``written``."""
    lines = ["update,epoch,policy_loss,transitions,wall_s"]
    lines += [f"{step},0,0.1,{seen},{wall}" for step, (seen, wall) in enumerate(rows, start=1)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    os.utime(path, (written, written))
    return path


def test_collection_pace_leaves_out_a_stop(progress, tmp_path):
    # two workers: shards arrive in pairs every 120 s; one stop of an hour between shards 5 and 6
    times = [1000.0, 1001.0, 1120.0, 1121.0, 1240.0, 1241.0, 4841.0, 4842.0, 4961.0, 4962.0, 5081.0, 5082.0]
    folder = _dataset(tmp_path / "data", times, num_shards=40, seconds=240.0)
    line = progress.data_progress(folder, window=10, now=5100.0)
    # the last 10 gaps: 119, 1, 119, 1, 3600, 1, 119, 1, 119, 1; a worker takes 240 s a shard, so
    # the 3600 is a stop -> 9 gaps of 481 s in all, 53.4 s a shard: 67 shards an hour, 28 left = 25 min
    assert line == "12 of 40 shards (30%); 67 shards an hour recently, about 25 min more at that pace"


def test_collection_that_stopped_gets_no_pace(progress, tmp_path):
    times = [1000.0 + 60.0 * i for i in range(12)]
    folder = _dataset(tmp_path / "data", times, num_shards=40, seconds=60.0)
    assert progress.data_progress(folder, now=times[-1] + 31 * 60.0) == "12 of 40 shards (30%)"
    assert progress.data_progress(folder, now=times[-1] + 60.0).endswith(
        "60 shards an hour recently, about 28 min more at that pace")


def test_many_workers_finishing_together_keep_their_pace(progress):
    # four workers finish within a second of each other every 100 s (100 s a shard each): 25 s a
    # shard, not 0.3 s; the mean rule alone would take the 100 s gaps for stops
    times = [100.0 * (i // 4) + 0.3 * (i % 4) for i in range(12)]
    assert progress.seconds_per_step(times, longest_step=100.0) == pytest.approx((times[-1] - times[0]) / 11)
    assert progress.seconds_per_step(times) == pytest.approx(0.3)
    # one update at a time: a pause of 10 minutes among 4 s updates is left out
    assert progress.seconds_per_step([0.0, 4.0, 8.0, 608.0, 612.0, 616.0]) == pytest.approx(4.0)
    assert progress.seconds_per_step([5.0]) is None and progress.seconds_per_step([5.0, 5.0]) is None


def test_cache_progress_counts_the_cache_files(progress, tmp_path):
    folder = _dataset(tmp_path / "data", [1000.0] * 4, num_shards=4)
    (folder / "cache").mkdir()
    (folder / "cache" / "shard-00001.states.npz").write_bytes(b"")
    assert progress.cache_progress(folder) == "1 of 4 shards (25%)"


def test_training_share_and_time_left(progress, tmp_path):
    dataset = _dataset(tmp_path / "data", [1000.0] * 10, num_shards=10, transitions=3000)  # 30,000 transitions
    # 20 updates of 250 transitions, 4 s each, with a stop of 600 s (a pause) before update 15
    walls = [4.0 * step + (600.0 if step >= 15 else 0.0) for step in range(1, 21)]
    log = _log(tmp_path / "run" / "log.csv", [(250 * step, wall) for step, wall in enumerate(walls, 1)], 5000.0)
    # 0.5 passes (offline PPO's --epochs): a budget of 15,000; 10,000 left at 250 per 4 s: 160 s
    assert progress.training_progress(log.parent, dataset, 0.5, window=10, now=5060.0) == (
        "5,000 of 15,000 transitions (33%); the last 10 updates took 4.0 s each, about 3 min more at that pace")
    # not written for 31 minutes: no pace (a stopped lane, or a committed copy)
    assert progress.training_progress(log.parent, dataset, 0.5, window=10, now=5000.0 + 31 * 60) == \
        "5,000 of 15,000 transitions (33%)"
    assert progress.training_progress(log.parent, dataset, 0.5, window=50, now=5060.0) == \
        "5,000 of 15,000 transitions (33%)"
    # a row being written (cut short) is left out
    with log.open("a") as handle:
        handle.write("21,0,0.1")
    assert progress.training_progress(log.parent, dataset, 0.5, window=50, now=5060.0).startswith("5,000 of 15,000")


def test_training_without_its_complete_data(progress, tmp_path):
    log = _log(tmp_path / "run" / "log.csv", [(250, 4.0)], 5000.0)
    gone = tmp_path / "gone"
    assert progress.training_progress(log.parent, gone) == f"250 transitions (no complete dataset at {gone} to give the total)"
    partial = _dataset(tmp_path / "partial", [1000.0] * 3, num_shards=10)
    assert progress.training_progress(log.parent, partial).startswith("250 transitions (no complete dataset")


def test_a_corrupt_manifest_is_a_message_and_exit_1(progress, tmp_path, capsys):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "manifest.json").write_text("{not json")
    assert progress.main(["data", str(tmp_path / "data")]) == 1
    assert capsys.readouterr().out.startswith("progress unknown (")


def test_long_times_are_in_hours(progress):
    assert progress._duration(89 * 60.0) == "89 min"
    assert progress._duration(89.8 * 60.0) == "1.5 h"
    assert progress._duration(3 * 3600.0) == "3.0 h"
