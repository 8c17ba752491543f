"""scripts/campaign_progress.py, the progress lines of the campaigns' ``status``: shares and
paces against hand-computed values on a made-up manifest, shard times and training log."""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "campaign_progress.py"


@pytest.fixture(scope="module")
def progress():
    spec = importlib.util.spec_from_file_location("campaign_progress", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _dataset(folder: Path, shard_times: list[float], num_shards: int, transitions: int = 100) -> Path:
    folder.mkdir(parents=True)
    shards = {}
    for index, written in enumerate(shard_times):
        name = f"shard-{index:05d}.npz"
        (folder / name).write_bytes(b"")
        os.utime(folder / name, (written, written))
        shards[str(index)] = {"shard": index, "file": name, "transitions": transitions}
    (folder / "manifest.json").write_text(json.dumps({"num_shards": num_shards, "shards": shards,
                                                      "complete": len(shards) == num_shards}))
    return folder


def test_collection_pace_leaves_out_a_stop(progress, tmp_path):
    # two workers: shards arrive in pairs every 120 s; one stop of an hour between shards 5 and 6
    times = [1000.0, 1001.0, 1120.0, 1121.0, 1240.0, 1241.0, 4841.0, 4842.0, 4961.0, 4962.0, 5081.0, 5082.0]
    folder = _dataset(tmp_path / "data", times, num_shards=40)
    line = progress.data_progress(folder, window=10, now=5100.0)
    # the last 10 gaps: 119, 1, 119, 1, 3600 (the stop, > 4x the median positive gap of 119), 1, 119, 1, 119, 1
    # -> 9 gaps of 481 s in all, 53.4 s a shard: 67 shards an hour, 28 left x 53.4 s = 25 min
    assert line == "12 of 40 shards (30%); 67 shards an hour of late, about 25 min more at that pace"


def test_collection_that_stopped_gets_no_pace(progress, tmp_path):
    times = [1000.0 + 60.0 * i for i in range(12)]
    folder = _dataset(tmp_path / "data", times, num_shards=40)
    assert progress.data_progress(folder, now=times[-1] + 31 * 60.0) == "12 of 40 shards (30%)"
    assert progress.data_progress(folder, now=times[-1] + 60.0).endswith("60 shards an hour of late, about 28 min "
                                                                         "more at that pace")


def test_training_share_and_time_left(progress, tmp_path):
    dataset = _dataset(tmp_path / "data", [1000.0] * 10, num_shards=10, transitions=3000)  # 30,000 transitions
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"kind": "PPOConfig", "epochs": 0.5}))  # a budget of 15,000
    rows = ["update,epoch,policy_loss,transitions,wall_s"]
    rows += [f"{step},0,0.1,{250 * step},{4.0 * step + 7.0}" for step in range(1, 21)]  # 5,000 seen, 4 s an update
    (run / "log.csv").write_text("\n".join(rows) + "\n")
    # 10,000 left at 250 transitions per 4 s: 160 s
    assert progress.training_progress(run, dataset, window=10) == (
        "5,000 of 15,000 transitions (33%); the last 10 updates took 4.0 s each, about 3 min more at that pace")
    assert progress.training_progress(run, dataset, window=50) == "5,000 of 15,000 transitions (33%)"
    assert progress.training_progress(run, tmp_path / "gone") == (
        f"5,000 transitions (no dataset at {tmp_path / 'gone'} to give the total)")


def test_long_times_are_in_hours(progress):
    assert progress._duration(89 * 60.0) == "89 min"
    assert progress._duration(3 * 3600.0) == "3.0 h"
