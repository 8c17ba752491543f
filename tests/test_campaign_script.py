"""scripts/table1_campaign.sh and scripts/table2_campaign.sh, the paper-scale Table I and II
campaigns (scripts/campaign_lib.sh): their step logic, run in bash with the trainings and
shippings stubbed (the real ones take hours): a failed step stops only itself, a shipped step
is skipped, and a dataset is rebuilt only while a step still needs it. The whole Table II
chain at a tiny scale is `bash scripts/table2_campaign.sh dry-run DIR` (minutes, not a test)."""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
SCRIPT = SCRIPTS / "table1_campaign.sh"
TABLE2 = SCRIPTS / "table2_campaign.sh"
pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


# a shipping stub that writes the model's card, as the real one does, so the queue moves on
SHIP_WITH_CARD = 'ship() { mkdir -p "models/$1/$TASK-$2"; touch "models/$1/$TASK-$2/README.md"; }\n'


def _run(tmp_path: Path, body: str, script: Path = SCRIPT) -> subprocess.CompletedProcess:
    """``body`` after the script's function and step definitions (the shared library's, then
    the script's up to its command dispatch: none of its side effects), in ``tmp_path``, under
    the script's own shell options, with this interpreter as its Python."""
    text = script.read_text()
    library = (SCRIPTS / "campaign_lib.sh").read_text()
    source = "source scripts/campaign_lib.sh\n"
    definitions = library + text[text.index(source) + len(source):text.index('campaign_main "$@"')]
    stubs = """
finished() { [ -f "$1/finished" ]; }
train() { echo "train $*"; [ "$3" != broken ]; }
ship() { echo "ship $*"; }
"""
    program = f"set -euo pipefail\nPYTHON={shlex.quote(sys.executable)}\n" + definitions + stubs + body
    env = {key: value for key, value in os.environ.items() if not key.startswith("TABLE2_")}
    return subprocess.run(["bash", "-c", program], cwd=tmp_path, capture_output=True, text=True, timeout=60, env=env)


def test_a_failed_step_stops_only_itself(tmp_path):
    # the stubbed ship() makes the card, as the real one does, so the queue moves on
    body = ('ready() { true; }\n'
            'ship() { echo "ship $*"; mkdir -p "models/$1/$TASK-$2"; touch "models/$1/$TASK-$2/README.md"; }\n'
            'run_queue 1 "offripp expert broken --config c.json" "ppo-offline greedy greedy --epochs 0.1"\n'
            'echo "lane goes on"\n')
    result = _run(tmp_path, body)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0] == "train offripp expert broken --config c.json"
    assert "offripp light-broken: the training stopped with an error" in lines[1]
    # the failed step is not taken again, the next one is trained and shipped once
    assert lines[2:] == ["train ppo-offline greedy greedy --epochs 0.1",
                         "ship ppo-offline greedy --data greedy --dataset runs/data/greedy-paper --epochs 0.1",
                         "lane goes on"]


def test_a_failed_shipping_is_not_retried_in_a_loop(tmp_path):
    body = ('ready() { true; }\nship() { echo "ship $*"; return 1; }\n'
            'run_queue 1 "bc greedy greedy"\necho "lane goes on"\n')
    lines = _run(tmp_path, body).stdout.splitlines()
    assert lines == ["train bc greedy greedy", "ship bc greedy --data greedy --dataset runs/data/greedy-paper",
                     "lane goes on"]


def test_a_step_the_other_lane_holds_is_left_to_it(tmp_path):
    # the other lane trains "bc expert" (it holds the step's lock): this lane takes the next step
    (tmp_path / "runs" / "campaign").mkdir(parents=True)
    body = ('ready() { true; }\n'
            'ship() { echo "ship $1 $2"; mkdir -p "models/$1/$TASK-$2"; touch "models/$1/$TASK-$2/README.md"; }\n'
            'exec 7>>"$(step_lock bc expert)"; flock -n 7\n'
            '( exec 7>&-; run_queue 2 "bc expert expert" "bc greedy greedy" )\n')
    lines = _run(tmp_path, body).stdout.splitlines()
    assert lines == ["train bc greedy greedy", "ship bc greedy"]


def test_a_dataset_is_wanted_until_every_step_on_it_is_shipped(tmp_path):
    check = "for d in expert medium greedy; do if wanted $d; then echo \"$d yes\"; else echo \"$d no\"; fi; done\n"
    assert _run(tmp_path, check).stdout.split("\n")[:3] == ["expert yes", "medium yes", "greedy yes"]
    # every step on the expert data shipped (a card in models/ALGO/light-NAME): not rebuilt
    for algo, name in (("offripp", "expert-refresh25"), ("ppo-offline", "expert"), ("bc", "expert")):
        (tmp_path / "models" / algo / f"light-{name}").mkdir(parents=True)
        (tmp_path / "models" / algo / f"light-{name}" / "README.md").write_text("card")
    # a finished but unshipped run still needs its data (OffRIPP's shipping reads them)
    (tmp_path / "runs" / "offripp" / "light-medium").mkdir(parents=True)
    (tmp_path / "runs" / "offripp" / "light-medium" / "finished").write_text("")
    assert _run(tmp_path, check).stdout.split("\n")[:3] == ["expert no", "medium yes", "greedy yes"]


def test_every_step_names_a_known_algorithm_and_dataset(tmp_path):
    from offripp.algos import ALGORITHMS

    result = _run(tmp_path, 'for s in "${STEPS[@]}"; do echo "$s"; done\n')
    steps = [line.split() for line in result.stdout.splitlines()]
    assert len(steps) == 8
    for algo, data, _name, *_options in steps:
        assert algo in ALGORITHMS and data in ("expert", "medium", "greedy")


def test_status_names_each_dataset_step_and_lane(tmp_path):
    log = tmp_path / "models" / "in-progress" / "ppo-offline-light-medium" / "log.csv"
    log.parent.mkdir(parents=True)
    log.write_text("update,epoch,policy_loss,value_loss,entropy,transitions,wall_s\n1,0,0.1,0.2,2.7,1072,37.5\n")
    (tmp_path / "runs" / "campaign").mkdir(parents=True)
    (tmp_path / "scripts").symlink_to(SCRIPTS)  # status reads scripts/campaign_progress.py
    lines = _run(tmp_path, "status\n").stdout.splitlines()
    assert lines[:3] == [f"data {d}: missing (the first lane free collects it)" for d in ("expert", "greedy", "medium")]
    # on a fresh machine, the committed log before its data are rebuilt
    assert "ppo-offline light-medium: unfinished, 1,072 transitions (no complete dataset at runs/data/medium-paper " \
           "to give the total) (models/in-progress/ppo-offline-light-medium/log.csv)" in lines
    # with its 21,440 transitions: the step's --epochs 0.1 makes a budget of 2,144
    data = tmp_path / "runs" / "data" / "medium-paper"
    data.mkdir(parents=True)
    (data / "manifest.json").write_text('{"format": "offripp-dataset-v1", "num_shards": 1, "complete": true, '
                                        '"shards": {"0": {"file": "shard-00000.npz", "transitions": 21440}}}')
    lines = _run(tmp_path, "status\n").stdout.splitlines()
    assert "ppo-offline light-medium: unfinished, 1,072 of 2,144 transitions (50%) " \
           "(models/in-progress/ppo-offline-light-medium/log.csv)" in lines
    assert "bc light-expert: not started" in lines
    assert lines[-2:] == ["lane 1: not running", "lane 2: not running"]
    # the lane that holds a step's lock (and wrote its number into it) is named
    held = ('exec 7>>"$(step_lock ppo-offline medium)"; flock -n 7; echo 2 > "$(step_lock ppo-offline medium)"\n'
            '( exec 7>&-; status )\n')
    lines = _run(tmp_path, held).stdout.splitlines()
    assert "ppo-offline light-medium: unfinished, 1,072 of 2,144 transitions (50%) " \
           "(models/in-progress/ppo-offline-light-medium/log.csv), lane 2 at it" in lines


def test_table2_trains_nine_cells_offripp_first_on_each_dataset(tmp_path):
    from offripp.algos import ALGORITHMS

    result = _run(tmp_path, 'for s in "${STEPS[@]}"; do echo "$s"; done\n', TABLE2)
    steps = [line.split() for line in result.stdout.splitlines()]
    cells = {(algo, data) for algo, data, _name, *_ in steps}
    assert len(steps) == 9 and cells == {(a, d) for a in ALGORITHMS for d in ("expert", "medium", "greedy")}
    assert all(name == data for _algo, data, name, *_ in steps)  # shipped as models/ALGO/fruit3d-DATA
    assert all(options == ["--epochs", "0.1"] for algo, _, _, *options in steps if algo == "ppo-offline")
    # the queue: every OffRIPP cell, then every BC cell, then the offline-PPO baseline
    assert [algo for algo, *_ in steps] == ["offripp"] * 3 + ["bc"] * 3 + ["ppo-offline"] * 3


def test_table2_names_its_data_runs_models_and_files_apart_from_table1(tmp_path):
    show = 'echo "$(data_dir expert) $FILES $TASK"; status\n'
    lines = _run(tmp_path, show, TABLE2).stdout.splitlines()
    assert lines[0] == "runs/data/fruit3d-expert-paper table2- fruit3d"
    assert lines[1:4] == [f"data {d}: missing (the first lane free collects it)" for d in ("expert", "greedy", "medium")]
    assert "offripp fruit3d-expert: not started" in lines
    assert _run(tmp_path, 'echo "$(data_dir expert) [$FILES]"\n').stdout.strip() == "runs/data/expert-paper []"
    # a shipped model (its card) skips its step and, once all on a dataset are, the dataset
    for algo in ("offripp", "bc", "ppo-offline"):
        (tmp_path / "models" / algo / "fruit3d-greedy").mkdir(parents=True)
        (tmp_path / "models" / algo / "fruit3d-greedy" / "README.md").write_text("card")
    body = ("collect greedy; ready() { true; }\n"
            'ship() { echo "ship $*"; mkdir -p "models/$1/$TASK-$2"; touch "models/$1/$TASK-$2/README.md"; }\n'
            "run_queue 1 'bc greedy greedy' 'bc expert expert'\n")
    out = _run(tmp_path, body, TABLE2).stdout
    assert "collect greedy: not needed" in out and "train bc greedy greedy" not in out
    assert "train bc expert expert" in out
    assert "ship bc expert --data expert --dataset runs/data/fruit3d-expert-paper --task fruit3d" in out


def test_table2_tiny_scale_is_refused_outside_a_dry_run_copy(tmp_path):
    shutil.copytree(SCRIPTS, tmp_path / "scripts")
    env = {**os.environ, "TABLE2_EPISODES": "8", "PYTHON": sys.executable}
    result = subprocess.run(["bash", "scripts/table2_campaign.sh", "status"], cwd=tmp_path, capture_output=True,
                            text=True, timeout=60, env=env)
    assert result.returncode == 2 and "dry run" in result.stderr
    assert not (tmp_path / "runs" / "data").exists()


def test_a_lane_trains_a_step_whose_data_are_ready_before_one_that_waits(tmp_path):
    # only the greedy data complete: lane 2 trains on them first instead of idling until the
    # expert data are collected, then waits for them (the other lane collects them: it holds
    # their lock) and comes back to the expert steps once they are ready
    (tmp_path / "runs" / "campaign").mkdir(parents=True)
    body = ('ready() { [ "$1" = greedy ] || [ -f expert-ready ]; }\n'
            + SHIP_WITH_CARD +
            'sleep() { touch expert-ready; }\n'  # waiting: the data arrive meanwhile
            'exec 8>>"$(data_lock expert)"; flock -n 8\n'
            '( exec 8>&-; run_queue 2 "offripp expert expert" "bc greedy greedy" "offripp greedy greedy" '
            '"bc expert expert" )\n')
    lines = _run(tmp_path, body).stdout.splitlines()
    trained = [line for line in lines if line.startswith("train ")]
    assert trained == ["train bc greedy greedy", "train offripp greedy greedy",
                       "train offripp expert expert", "train bc expert expert"]
    assert any("offripp light-expert: waiting for runs/data/expert-paper (the other lane builds it)" in line
               for line in lines)
    # with every dataset ready, the queue's order
    body = ('ready() { true; }\n' + SHIP_WITH_CARD +
            'run_queue 1 "offripp expert expert" "bc greedy greedy" "bc expert expert"\n')
    (tmp_path / "again").mkdir()
    trained = [line for line in _run(tmp_path / "again", body).stdout.splitlines() if line.startswith("train ")]
    assert trained == ["train offripp expert expert", "train bc greedy greedy", "train bc expert expert"]


def test_a_free_lane_builds_the_data_the_first_waiting_step_needs_then_trains_on_them(tmp_path):
    # nothing ready: the lane collects the medium data (the first unshipped step's), not the
    # expert data the queue's later step needs, then trains the steps on them before going on
    (tmp_path / "runs" / "campaign").mkdir(parents=True)
    body = ('ready() { [ -f "$1-ready" ]; }\n'
            'collect() { echo "collect $1"; flock -n "$(data_lock "$1")" true || echo "holds its lock"; '
            'touch "$1-ready"; }\n'
            + SHIP_WITH_CARD +
            'run_queue 2 "offripp medium medium" "bc medium medium" "bc expert expert"\n')
    lines = _run(tmp_path, body).stdout.splitlines()
    actions = [line for line in lines if line.startswith(("collect", "train", "holds"))]
    assert actions == ["collect medium", "holds its lock", "train offripp medium medium", "train bc medium medium",
                       "collect expert", "holds its lock", "train bc expert expert"]


def test_a_failed_collection_stops_only_the_steps_on_its_data(tmp_path):
    (tmp_path / "runs" / "campaign").mkdir(parents=True)
    body = ('ready() { [ -f "$1-ready" ]; }\n'
            'collect() { echo "collect $1"; [ "$1" != medium ] && touch "$1-ready"; }\n'
            + SHIP_WITH_CARD +
            'run_queue 1 "offripp medium medium" "bc expert expert" "bc medium medium"\necho "lane ends"\n')
    lines = _run(tmp_path, body).stdout.splitlines()
    assert lines[0] == "collect medium"
    assert "collect medium failed" in lines[1]
    assert lines[2:] == ["collect expert", "train bc expert expert", "lane ends"]
