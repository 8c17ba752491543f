"""Ship a finished paper-scale training of a table campaign as ``models/ALGO/TASK-NAME``.

    python scripts/ship_model.py bc expert                  # runs/bc/light-expert, expert data
    python scripts/ship_model.py offripp expert-refresh25 --data expert --config docs/offripp-refresh25.json
    python scripts/ship_model.py offripp greedy --task fruit3d   # runs/offripp/fruit3d-greedy (Table II)

The steps, each with the command the card records: copy the finished run to
``models/ALGO/TASK-NAME``; for OffRIPP, ``offripp q-check`` on 200 episodes of the training
data; ``offripp evaluate --task TASK --preset paper`` of the shipped folder and the dataset's
behaviour on the 50 protocol instances per budget (one worker: the campaign's runs have the
cores); then ``scripts/model_card.py`` writes the card with the paper's numbers for the cell
(``offripp.eval.anchors.paper_table_cell``: Table I on light, Table II on fruit3d). The run must
have finished. ``--eval-episodes``, ``--lattice-size`` and ``--qcheck-episodes`` shrink the
checks for a dry run of a campaign at a tiny scale (``scripts/table2_campaign.sh dry-run``).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import torch

from offripp.algos import ALGORITHMS
from offripp.bench.timing import cpu_flags, cpu_name
from offripp.collect import behaviour_specs
from offripp.config import collect_preset
from offripp.data.reader import OfflineDataset
from offripp.eval.anchors import paper_table_cell
from offripp.eval.reproduce import PAPER_TABLES, sampled_method_spec
from offripp.nets.checkpoint import load_checkpoint, training_finished

ROOT = Path(__file__).resolve().parent.parent
OFFRIPP = [sys.executable, "-m", "offripp.cli"]


def describe_hardware(threads: int) -> str:
    """Where the run trained, as this machine and this process see it (a campaign's lane
    trains and then ships under the same priority): the CPU, the torch threads the run's
    config asked for (0: torch's default, one per core), the priority, the torch version."""
    flags = cpu_flags()
    isa = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "no AVX2"
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    priority = f"nice {os.nice(0)}"
    if hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) == getattr(os, "SCHED_IDLE", None):
        priority += " at Linux's idle priority (SCHED_IDLE)"
    used = f"{threads} torch thread{'s' if threads != 1 else ''}" if threads else "torch's default threads"
    return f"{used} on a {cores}-core {cpu_name()} ({isa}), {priority}; torch {torch.__version__.split('+')[0]} CPU"


def run(command: list[str]) -> str:
    """Run an offripp command in the repository root; returns it as text for the card."""
    text = shlex.join(["offripp", *command[len(OFFRIPP):]] if command[:len(OFFRIPP)] == OFFRIPP else command)
    print(f"$ {text}", flush=True)
    subprocess.run(command, cwd=ROOT, check=True)
    return text


TASK_TITLES = {"light": "light task", "fruit3d": "3D fruit task"}
TABLE_NUMERALS = {"table1": "I", "table2": "II"}


def _collect_scale(dataset: str, task: str) -> str:
    """``--preset paper`` and the options by which the dataset (its manifest) differs from it:
    the rebuild command of the card is the one that made the data (a dry run's tiny data too)."""
    options = "--preset paper "
    if not (ROOT / dataset / "manifest.json").is_file():  # shipped by hand after the data went: the preset's
        return options
    data, preset = OfflineDataset(ROOT / dataset), collect_preset("paper", task)
    if data.num_episodes != preset.episodes:
        options += f"--episodes {data.num_episodes} "
    lattice = getattr(data.env_config, "lattice_size", None)
    if task != "light" and lattice != preset.fruit3d.lattice_size:
        options += f"--lattice-size {lattice} "
    return options


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("algo", choices=sorted(ALGORITHMS))
    parser.add_argument("name", help="run name: runs/ALGO/TASK-NAME becomes models/ALGO/TASK-NAME")
    parser.add_argument("--task", choices=sorted(PAPER_TABLES), default="light",
                        help="the task: light (Table I, default) or fruit3d (Table II)")
    parser.add_argument("--data", help="the dataset's behaviour: expert, medium or greedy (default: NAME)")
    parser.add_argument("--dataset", help="the training dataset's folder (default runs/data/DATA-paper on light, "
                                          "runs/data/fruit3d-DATA-paper on fruit3d)")
    parser.add_argument("--config", help="the config file the run was trained with (for the retrain command)")
    parser.add_argument("--epochs", help="the --epochs the run was trained with (offline PPO: 0.1)")
    parser.add_argument("--hardware", help="the card's hardware line (default: this machine, this process's "
                                           "priority, which a campaign's training shared)")
    parser.add_argument("--notes", type=Path, help="Markdown for the card's Notes")
    parser.add_argument("--out", type=Path, help="model folder (default models/ALGO/TASK-NAME)")
    parser.add_argument("--eval-episodes", type=int, help="instances per budget (default: the paper preset's 50)")
    parser.add_argument("--lattice-size", type=int, help="fruit3d: the evaluation's lattice (default: the preset's 50)")
    parser.add_argument("--qcheck-episodes", type=int, default=200, help="episodes of the q-check (default 200)")
    args = parser.parse_args()
    data = args.data or args.name
    run_dir = Path("runs") / args.algo / f"{args.task}-{args.name}"
    out = args.out or Path("models") / args.algo / f"{args.task}-{args.name}"
    if args.dataset is None:
        args.dataset = f"runs/data/{data}-paper" if args.task == "light" else f"runs/data/{args.task}-{data}-paper"
    if args.lattice_size is not None and args.task == "light":
        raise SystemExit("--lattice-size is a fruit3d option")
    model = ROOT / run_dir / "model.pt"
    if not (model.is_file() and training_finished(load_checkpoint(model))):
        raise SystemExit(f"{run_dir} has no finished training")
    if (ROOT / out).exists() and any((ROOT / out).iterdir()):
        raise SystemExit(f"{out} exists and is not empty: to ship into it again, remove it first "
                         f"(`git rm -r {out}`; `git checkout HEAD -- {out}` restores it)")
    (ROOT / out).mkdir(parents=True, exist_ok=True)
    shutil.copy2(model, ROOT / out / "model.pt")  # evaluated under the path users will load it from
    try:
        ship(args, data, run_dir, out)
    except BaseException:
        shutil.rmtree(ROOT / out)  # made by this call: no half-shipped folder stays behind
        raise
    print(f"shipped {out}; commit it, and run `python -m pytest tests/test_shipped.py`")


def _run_config(run_dir: Path) -> dict:
    """The run's saved config (``config.json``), {} without one."""
    path = ROOT / run_dir / "config.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def ship(args: argparse.Namespace, data: str, run_dir: Path, out: Path) -> None:
    """Q-check, evaluation and card of the run copied to ``out``."""
    spec = ALGORITHMS[args.algo].planner(out.as_posix())  # e.g. offline PPO plays as catnipp:RUN/model.pt
    task, dataset = args.task, args.dataset
    table = PAPER_TABLES[task]
    card = [sys.executable, str(ROOT / "scripts" / "model_card.py")]
    if ALGORITHMS[args.algo].learns_q:
        qcheck = run_dir.parent / f"{task}-{args.name}-qcheck.csv"
        card += ["--qcheck", str(qcheck), "--qcheck-command",
                 run([*OFFRIPP, "q-check", str(run_dir), "--dataset", dataset, "--episodes", str(args.qcheck_episodes),
                      "--out", str(qcheck)])]
    behaviours = [spec.replace(f"{ROOT}/", "") for spec in behaviour_specs(data, task)]  # paths as in the repo
    eval_dir = f"runs/{table.name}-paper/eval-{args.algo}-{args.name}"
    # the light commands as they always were (the light task is evaluate's default)
    scale = ([] if task == "light" else ["--task", task]) + ["--preset", "paper"]
    scale += ["--episodes", str(args.eval_episodes)] if args.eval_episodes else []
    scale += ["--lattice-size", str(args.lattice_size)] if args.lattice_size else []
    # a policy learned from a behaviour that samples (fruit3d's snapshots) is also shown deployed sampling
    sampled_spec = sampled_method_spec(args.algo, data, task, out)
    sampled = [] if sampled_spec is None else [sampled_spec]
    eval_command = run([*OFFRIPP, "evaluate", *scale, "--methods", spec, *sampled, *behaviours, "--workers", "1",
                        "--no-pictures", "--quiet", "--out", eval_dir])
    budgets = table.presets["paper"].budgets
    paper = [paper_table_cell(task, data, args.algo, budget) for budget in budgets]
    retrain = ["offripp", "train", "--algo", args.algo, "--dataset", dataset, "--out", str(run_dir), "--threads", "1"]
    retrain += ["--config", args.config] if args.config else []
    retrain += ["--epochs", args.epochs] if args.epochs else []
    collect_scale = _collect_scale(dataset, task)
    rebuild = f"offripp collect {'' if task == 'light' else f'--task {task} '}--behaviour {data} " \
              f"{collect_scale}--workers 2 --out {dataset}"
    if task != "light":  # the fruit3d trainings read the states from the state cache (docs/fruit3d.md)
        rebuild += f" && offripp dataset cache {dataset} --workers 2"
    row = ALGORITHMS[args.algo].row(task)
    card += ["--run", str(run_dir), "--eval", eval_dir, "--eval-command", eval_command, "--method", spec,
             "--compare", *(f"this model, deployed sampling={one}" for one in sampled),
             *(f"its behaviour ({data} data)={behaviour}" for behaviour in behaviours),
             "--rebuild", rebuild, "--retrain", shlex.join(retrain),
             "--hardware", args.hardware or describe_hardware(int(_run_config(run_dir).get("threads", 0))),
             "--title", f"{row}, {TASK_TITLES[task]}, {data} dataset "
                        + ("(paper scale)" if collect_scale == "--preset paper " else "(a dry run's scale)")
                        + (f", run {args.name}" if args.name != data else ""),
             "--out", str(out)]
    if all(paper):
        card += ["--paper", *(f"{cell[0]:g}" for cell in paper),
                 "--paper-label", f"paper: {row} on its {data} data (Table {TABLE_NUMERALS[table.name]})"]
    if args.notes:
        card += ["--notes", str(args.notes)]
    run(card)


if __name__ == "__main__":
    main()
