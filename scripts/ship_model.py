"""Ship a finished paper-scale training of the Table I campaign as ``models/ALGO/light-NAME``.

    python scripts/ship_model.py bc expert                  # runs/bc/light-expert, expert data
    python scripts/ship_model.py offripp expert-refresh25 --data expert --config docs/offripp-refresh25.json

The steps, each with the command the card records: copy the finished run to
``models/ALGO/light-NAME``; for OffRIPP, ``offripp q-check`` on 200 episodes of the training
data; ``offripp evaluate --preset paper`` of the shipped folder and the dataset's behaviour on
the 50 protocol instances per budget (one worker: the campaign's runs have the cores); then
``scripts/model_card.py`` writes the card with the paper's numbers for the cell
(``offripp.eval.anchors.paper_table_cell``). The run must have finished.
"""

from __future__ import annotations

import argparse
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from offripp.algos import ALGORITHMS
from offripp.collect import behaviour_specs
from offripp.eval.anchors import paper_table_cell
from offripp.nets.checkpoint import load_checkpoint, training_finished

ROOT = Path(__file__).resolve().parent.parent
OFFRIPP = [sys.executable, "-m", "offripp.cli"]
HARDWARE = ("one core of a 2-core AMD EPYC (AVX2), 1 torch thread, nice 19, side by side with another "
            "paper-scale run; torch 2.13.0 CPU")


def run(command: list[str]) -> str:
    """Run an offripp command in the repository root; returns it as text for the card."""
    text = shlex.join(["offripp", *command[len(OFFRIPP):]] if command[:len(OFFRIPP)] == OFFRIPP else command)
    print(f"$ {text}", flush=True)
    subprocess.run(command, cwd=ROOT, check=True)
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("algo", choices=sorted(ALGORITHMS))
    parser.add_argument("name", help="run name: runs/ALGO/light-NAME becomes models/ALGO/light-NAME")
    parser.add_argument("--data", help="the dataset's behaviour: expert, medium or greedy (default: NAME)")
    parser.add_argument("--config", help="the config file the run was trained with (for the retrain command)")
    parser.add_argument("--epochs", help="the --epochs the run was trained with (offline PPO: 0.1)")
    parser.add_argument("--hardware", default=HARDWARE)
    parser.add_argument("--notes", type=Path, help="Markdown for the card's Notes")
    parser.add_argument("--out", type=Path, help="model folder (default models/ALGO/light-NAME)")
    args = parser.parse_args()
    data = args.data or args.name
    run_dir = Path("runs") / args.algo / f"light-{args.name}"
    out = args.out or Path("models") / args.algo / f"light-{args.name}"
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


def ship(args: argparse.Namespace, data: str, run_dir: Path, out: Path) -> None:
    """Q-check, evaluation and card of the run copied to ``out``."""
    spec = ALGORITHMS[args.algo].planner(out.as_posix())  # e.g. offline PPO plays as catnipp:RUN/model.pt
    dataset = f"runs/data/{data}-paper"
    card = [sys.executable, str(ROOT / "scripts" / "model_card.py")]
    if ALGORITHMS[args.algo].learns_q:
        qcheck = run_dir.parent / f"light-{args.name}-qcheck.csv"
        card += ["--qcheck", str(qcheck), "--qcheck-command",
                 run([*OFFRIPP, "q-check", str(run_dir), "--dataset", dataset, "--episodes", "200",
                      "--out", str(qcheck)])]
    behaviours = [spec.replace(f"{ROOT}/", "") for spec in behaviour_specs(data, "light")]  # paths as in the repo
    eval_dir = f"runs/table1-paper/eval-{args.algo}-{args.name}"
    eval_command = run([*OFFRIPP, "evaluate", "--preset", "paper", "--methods", spec, *behaviours, "--workers", "1",
                        "--no-pictures", "--quiet", "--out", eval_dir])
    paper = [paper_table_cell("light", data, args.algo, budget) for budget in (6.0, 8.0, 10.0)]
    retrain = ["offripp", "train", "--algo", args.algo, "--dataset", dataset, "--out", str(run_dir), "--threads", "1"]
    retrain += ["--config", args.config] if args.config else []
    retrain += ["--epochs", args.epochs] if args.epochs else []
    card += ["--run", str(run_dir), "--eval", eval_dir, "--eval-command", eval_command, "--method", spec,
             "--compare", *(f"its behaviour ({data} data)={behaviour}" for behaviour in behaviours),
             "--rebuild", f"offripp collect --behaviour {data} --preset paper --workers 2 --out {dataset}",
             "--retrain", shlex.join(retrain), "--hardware", args.hardware,
             "--title", f"{ALGORITHMS[args.algo].row('light')}, light task, {data} dataset (paper scale)"
                        + (f", run {args.name}" if args.name != data else ""),
             "--out", str(out)]
    if all(paper):
        card += ["--paper", *(f"{cell[0]:g}" for cell in paper),
                 "--paper-label", f"paper: {ALGORITHMS[args.algo].row('light')} on its {data} data (Table I)"]
    if args.notes:
        card += ["--notes", str(args.notes)]
    run(card)


if __name__ == "__main__":
    main()
