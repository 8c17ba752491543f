"""scripts/table1_campaign.sh, the paper-scale Table I campaign: its step logic, run in bash
with the trainings and shippings stubbed (the real ones take hours): a failed step stops only
itself, a shipped step is skipped, and a dataset is rebuilt only while a step still needs it."""

from __future__ import annotations

import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "table1_campaign.sh"
pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def _run(tmp_path: Path, body: str) -> subprocess.CompletedProcess:
    """``body`` after the script's function and step definitions (the shared library's, then
    the script's up to its command dispatch: none of its side effects), in ``tmp_path``, under
    the script's own shell options, with this interpreter as its Python."""
    text = SCRIPT.read_text()
    library = (SCRIPT.parent / "campaign_lib.sh").read_text()
    source = "source scripts/campaign_lib.sh\n"
    definitions = library + text[text.index(source) + len(source):text.index('if [ "${1:-}" = status ]; then')]
    stubs = """
finished() { [ -f "$1/finished" ]; }
train() { echo "train $*"; [ "$3" != broken ]; }
ship() { echo "ship $*"; }
"""
    program = f"set -euo pipefail\nPYTHON={shlex.quote(sys.executable)}\n" + definitions + stubs + body
    return subprocess.run(["bash", "-c", program], cwd=tmp_path, capture_output=True, text=True, timeout=60)


def test_a_failed_step_stops_only_itself(tmp_path):
    result = _run(tmp_path, 'run_steps "offripp expert broken --config c.json" "ppo-offline greedy greedy --epochs 0.1"\n'
                            'echo "lane goes on"\n')
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0] == "train offripp expert broken --config c.json"
    assert "offripp light-broken: the training stopped with an error" in lines[1]
    assert lines[2:] == ["train ppo-offline greedy greedy --epochs 0.1",
                         "ship ppo-offline greedy --data greedy --epochs 0.1", "lane goes on"]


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

    result = _run(tmp_path, 'for s in "${LANE_1_STEPS[@]}" "${LANE_2_STEPS[@]}"; do echo "$s"; done\n')
    steps = [line.split() for line in result.stdout.splitlines()]
    assert len(steps) == 8
    for algo, data, _name, *_options in steps:
        assert algo in ALGORITHMS and data in ("expert", "medium", "greedy")


def test_status_names_each_dataset_step_and_lane(tmp_path):
    log = tmp_path / "models" / "in-progress" / "ppo-offline-light-medium" / "log.csv"
    log.parent.mkdir(parents=True)
    log.write_text("update,epoch,policy_loss,value_loss,entropy,transitions,wall_s\n1,0,0.1,0.2,2.7,1072,37.5\n")
    (tmp_path / "runs" / "campaign").mkdir(parents=True)
    lines = _run(tmp_path, "status\n").stdout.splitlines()
    assert lines[:3] == [f"data {d}: missing (lane 1 collects it)" for d in ("expert", "greedy", "medium")]
    assert "ppo-offline light-medium: unfinished, 1072 transitions at its last logged update " \
           "(models/in-progress/ppo-offline-light-medium/log.csv)" in lines
    assert "bc light-expert: not started" in lines
    assert lines[-2:] == ["lane 1: not running", "lane 2: not running"]
