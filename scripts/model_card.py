"""Ship a finished offline training run as a model folder with its model card.

    python scripts/model_card.py --run runs/offripp/light-expert --eval runs/table1-paper/eval-expert \
        --method offripp:models/offripp/light-expert --compare expert=catnipp:models/light/catnipp-expert.pt \
        --paper 23.28 7.83 3.96 --qcheck runs/offripp/light-expert-qcheck.csv --notes notes.md \
        --out models/offripp/light-expert

Copies the run's ``model.pt`` (the finished model: weights, config, dataset metadata),
``config.json`` and ``log.csv`` to ``--out`` and writes ``--out/README.md``: what the model
is and how to use it, its evaluation (mean +- std per budget of ``--method`` and the
``--compare`` rows, read from the evaluation's ``results.csv``, beside the paper's numbers:
final Tr(P) on the light task; on fruit3d the detection rate in % of the fruit voxels and in
% of N, the paper's, as Table II's metrics in ``offripp.eval.reproduce.TABLE_METRICS``;
the task is the model's), the training dataset with its SHA-256 and the command that rebuilds
it, the config, the training's size and time, the Q-propagation check and how to retrain.
Refuses an unfinished run, except with ``--pick DIR``: a held-out pick among a run's snapshots
(``scripts/best_method.py --copy-to DIR``: ``DIR/model.pt`` and ``DIR/pick.json``). Then the
shipped weights are that snapshot (checked against the SHA-256 its ``pick.json`` records), the
log is the run's up to the snapshot's update, ``pick.json`` ships beside them and the card
says how the snapshot was chosen.

    python scripts/model_card.py --run runs/bc/light-raor-round1 --pick models/frontier/bc-round1 ... \
        --out models/bc/light-raor
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import statistics
from collections import defaultdict
from pathlib import Path


from offripp.algos import ALGORITHMS
from offripp.eval.reproduce import TABLE_METRICS
from offripp.eval.results import read_results_csv
from offripp.io import sha256_file
from offripp.nets.checkpoint import load_checkpoint, training_finished

PAPER_LABEL = "paper (OffRIPP paper, Table I)"


def _scores(eval_dir: Path, attribute: str = "cov_trace", factor: float = 1.0
            ) -> tuple[dict[str, dict[float, list[float]]], dict[str, dict[float, list[float]]]]:
    """{method: {budget: [the row's ``attribute`` x ``factor``]}} (default final Tr(P)) and
    the same for planning time per trajectory."""
    traces: dict[str, dict[float, list[float]]] = defaultdict(lambda: defaultdict(list))
    times: dict[str, dict[float, list[float]]] = defaultdict(lambda: defaultdict(list))
    for row in read_results_csv(eval_dir / "results.csv"):
        value = getattr(row, attribute)
        if value is None:
            raise SystemExit(f"{eval_dir}/results.csv has no {attribute} in its rows of {row.method!r}")
        traces[row.method][row.budget].append(factor * value)
        times[row.method][row.budget].append(row.planning_time_s)
    return traces, times


def _cell(values: list[float]) -> str:
    return f"{statistics.fmean(values):.2f} ± {statistics.pstdev(values):.2f}"


def evaluation_table(eval_dir: Path, method: str, compare: list[tuple[str, str]], paper: list[float] | None,
                     paper_label: str, attribute: str = "cov_trace", factor: float = 1.0) -> str:
    """The card's table of one metric (the row attribute ``attribute`` x ``factor``)."""
    traces, times = _scores(eval_dir, attribute, factor)
    if method not in traces:
        raise SystemExit(f"{eval_dir}/results.csv has no rows of {method!r} (it has {', '.join(sorted(traces))})")
    budgets = sorted(traces[method])
    header = "| method | " + " | ".join(f"B = {b:g}" for b in budgets) + " | planning time / traj. |"
    lines = [header, "|---" * (len(budgets) + 2) + "|"]
    rows = [("**this model**", method)] + [(label, spec) for label, spec in compare]
    for label, spec in rows:
        if spec not in traces:
            raise SystemExit(f"{eval_dir}/results.csv has no rows of {spec!r}")
        cells = [f"{_cell(traces[spec][b])} (n = {len(traces[spec][b])})" for b in budgets]
        timing = " / ".join(f"{statistics.fmean(times[spec][b]):.3f}" for b in budgets) + " s"
        name = label if spec == method else f"{label} (`{spec}`)"
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {timing} |")
    # A behaviour of several policies (the medium data's checkpoints) also gets the row of all
    # their episodes together: the dataset's behaviour as a whole.
    by_label: dict[str, list[str]] = defaultdict(list)
    for label, spec in compare:
        by_label[label].append(spec)
    for label, specs in by_label.items():
        if len(specs) > 1:
            cells = [f"{_cell([v for spec in specs for v in traces[spec][b]])} "
                     f"(n = {sum(len(traces[spec][b]) for spec in specs)})" for b in budgets]
            timing = " / ".join(f"{statistics.fmean([t for spec in specs for t in times[spec][b]]):.3f}"
                                for b in budgets) + " s"
            lines.append(f"| {label}, its {len(specs)} policies pooled | " + " | ".join(cells) + f" | {timing} |")
    if paper:
        lines.append(f"| {paper_label} | " + " | ".join(f"{value:.2f}" for value in paper) + " | |")
    return "\n".join(lines)


def qcheck_table(path: Path) -> str:
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    columns = list(rows[0])
    lines = ["| " + " | ".join(columns) + " |", "|---" * len(columns) + "|"]
    for row in rows:
        lines.append("| " + " | ".join(row[c] for c in columns) + " |")
    return "\n".join(lines)


def run_of_pick(source: Path) -> Path | None:
    """The training run a picked checkpoint belongs to: ``RUN/snapshots/stepN.pt`` or
    ``RUN/model.pt`` (a finished model) give RUN (as written there); any other path None."""
    if source.parent.name == "snapshots":
        return source.parent.parent
    return source.parent if source.name == "model.pt" else None


def read_pick(folder: Path, run: Path | None = None) -> dict:
    """``folder/pick.json``, checked: its model.pt is the file it records, a snapshot or the
    model of a training run (of ``run``, when given)."""
    record = json.loads((folder / "pick.json").read_text())
    if sha256_file(folder / "model.pt") != record["sha256"]:
        raise SystemExit(f"{folder}/model.pt is not the pick {folder}/pick.json records (SHA-256 differs)")
    source_run = run_of_pick(Path(record["source"]))
    if source_run is None or (run is not None and source_run.resolve() != run.resolve()):
        raise SystemExit(f"the pick in {folder} came from {record['source']}, not from the run {run}")
    return record


def pick_lines(pick: dict, payload: dict, run: Path) -> list[str]:
    """The card's paragraph on how a held-out pick was chosen."""
    budgets = " / ".join(f"{float(value):.2f}" for value in pick["held_out_cov_trace"].values())
    names = " / ".join(pick["held_out_cov_trace"])
    what = f"snapshot at update {payload['steps']:,}" if payload.get("snapshot") else "finished model"
    return [f"These weights are the {what} of the training in `{run}` "
            f"(`{pick['source']}`), picked among its {len(pick['ranking'])} snapshots and models on held-out "
            f"instances (`{pick['held_out_results']}`) by the {pick['rule']}: Tr(P) {budgets} at budgets {names} "
            "there. The ranking and the weights' SHA-256 are in `pick.json`; `log.csv` ends at that update.", ""]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, help="finished run folder (model.pt, config.json, log.csv); "
                                                  "with --pick, the run the pick came from (the default)")
    parser.add_argument("--eval", required=True, type=Path, help="offripp evaluate output folder (results.csv)")
    parser.add_argument("--eval-command", required=True, help="the evaluate command that wrote --eval")
    parser.add_argument("--method", required=True, help="this model's method label in results.csv")
    parser.add_argument("--compare", nargs="*", default=[], help="LABEL=METHOD rows of the same results.csv")
    parser.add_argument("--paper", nargs="*", type=float, help="the paper's numbers for this cell, per budget")
    parser.add_argument("--paper-label", default=PAPER_LABEL)
    parser.add_argument("--qcheck", type=Path, help="offripp q-check --out CSV of the finished run")
    parser.add_argument("--qcheck-command", help="the q-check command that wrote --qcheck")
    parser.add_argument("--rebuild", required=True, help="the command that rebuilds the training dataset")
    parser.add_argument("--retrain", required=True, help="the command that retrains this run")
    parser.add_argument("--hardware", required=True, help="where and how it trained (CPU, threads, what shared it)")
    parser.add_argument("--title", required=True)
    parser.add_argument("--notes", type=Path, help="Markdown appended under 'Notes'")
    parser.add_argument("--pick", type=Path, metavar="DIR",
                        help="ship this held-out pick among --run's snapshots (DIR/model.pt, DIR/pick.json) "
                             "instead of the run's finished model")
    parser.add_argument("--out", required=True, type=Path)
    args = parser.parse_args()

    if args.run is None and args.pick is None:
        parser.error("give --run, or --pick (whose pick.json names its run)")
    pick = read_pick(args.pick, args.run) if args.pick else None
    if pick and args.run is None:
        args.run = run_of_pick(Path(pick["source"]))
    payload = load_checkpoint(args.pick / "model.pt" if pick else args.run / "model.pt")
    if pick is None and not training_finished(payload):
        raise SystemExit(f"{args.run}/model.pt is an unfinished training; ship it when it has finished "
                         "(or a held-out pick among its snapshots with --pick)")
    with open(args.run / "log.csv", newline="") as handle:
        reader = csv.DictReader(handle)
        columns, log = reader.fieldnames or [], list(reader)
    if pick:  # the updates that made the picked weights
        log = [row for row in log if int(row["step"]) <= payload["steps"]]
    args.out.mkdir(parents=True, exist_ok=True)
    shutil.copy2(args.pick / "model.pt" if pick else args.run / "model.pt", args.out / "model.pt")
    shutil.copy2(args.run / "config.json", args.out / "config.json")
    if pick:
        shutil.copy2(args.pick / "pick.json", args.out / "pick.json")
        with open(args.out / "log.csv", "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=columns, lineterminator="\n")
            writer.writeheader()
            writer.writerows(log)
    else:
        shutil.copy2(args.run / "log.csv", args.out / "log.csv")
    dataset = payload["dataset"]
    config = json.loads((args.run / "config.json").read_text())
    compare = [tuple(item.split("=", 1)) for item in args.compare]
    spec = ALGORITHMS[payload["algo"]].planner(args.out.as_posix())
    task = dataset["task"]
    if task == "light":  # the light cards as they always were: one metric, Tr(P)
        use = [f"offripp evaluate --preset paper --methods {spec} --out runs/eval-{args.out.name}",
               f"offripp export {args.out.as_posix()} --out {args.out.name}.onnx   # the robot runtime (docs/deploy.md)"]
        if (args.out / "model.onnx").is_file() and spec.startswith("waypoint:"):  # the export ships beside it
            use.append(f"offripp evaluate --preset paper --methods {spec}/model.onnx "
                       f"--out runs/eval-{args.out.name}-onnx   # the same decisions on onnxruntime")
        evaluation = ["Final Tr(P) (lower is better), mean ± population std over the instances of each budget, "
                      "from one run of:", "", "```bash", args.eval_command, "```", "",
                      evaluation_table(args.eval, args.method, compare, args.paper, args.paper_label), ""]
    else:  # the metrics of the task's table (fruit3d: detection rate of the fruit voxels and of N)
        use = [f"offripp evaluate --task {task} --preset paper --methods {spec} --out runs/eval-{args.out.name}"]
        evaluation = ["Mean ± population std over the instances of each budget, from one run of:", "",
                      "```bash", args.eval_command, "```", ""]
        for attribute, factor, _column, title, beside_paper in TABLE_METRICS[task]:
            per_budget = _scores(args.eval, attribute, factor)[0].get(args.method, {})
            n = min((len(values) for values in per_budget.values()), default=0)
            evaluation += [f"{title.format(n=n)}:", "",
                           evaluation_table(args.eval, args.method, compare, args.paper if beside_paper else None,
                                            args.paper_label, attribute, factor), ""]
    # a pick is a snapshot of the training, seen so far of its data (a finished run: its passes)
    seen = (f"{payload['transitions'] / dataset['transitions']:.2g} of a pass" if pick else
            f"{payload['passes']:g} pass")
    counted = "transitions"
    waypoint_steps = (payload.get("config") or {}).get("waypoint_steps")
    if waypoint_steps:  # a waypoint training counts decisions, one per waypoint_steps states
        counted = f"decisions (one per {waypoint_steps} states)"
        if pick:
            seen = f"about {waypoint_steps * payload['transitions'] / dataset['transitions']:.2g} of a pass"
    # several datasets trained together (solver data and labelled rounds) are named each
    folders = " + ".join(f"`{path}`" for path in dataset.get("paths", [dataset["path"]]))
    parts = [
        f"# {args.title}", "",
        f"`{spec}`: {payload['algo']} trained offline on the {dataset['episodes']:,}-episode "
        f"`{dataset['behaviour']}` dataset of the {dataset['task']} task (docs/algorithms.md). The folder holds the "
        f"{'model' if pick else 'finished model'} (`model.pt`: weights, config and the dataset's identity), its "
        "`config.json` and the training log (`log.csv`: one row per update)"
        + (", and its ONNX export (`model.onnx`, written by `offripp export`)" if (args.out / "model.onnx").is_file()
           else "") + ".", "",
        *(pick_lines(pick, payload, args.run) if pick else []),
        "## Use", "", "```bash", *use, "```", "",
        "## Evaluation", "",
        *evaluation,
        "Planning times are means per trajectory (one process, one thread) on the machine of that run, "
        "under whatever else ran on it then (see Hardware): compare them within one card, not across cards.", "",
        "## Training", "",
        f"- Dataset: {folders}, {dataset['episodes']:,} episodes, {dataset['transitions']:,} transitions, "
        f"SHA-256 `{dataset['sha256']}`. Rebuild it byte for byte with `{args.rebuild}`.",
        f"- {payload['steps']:,} updates, {payload['transitions']:,} {counted} seen ({seen}), "
        f"{float(log[-1]['wall_s']) / 3600:.2f} h of training wall time as logged "
        "(it also counts time the process was paused, for instance stopped while tests ran beside it).",
        f"- Hardware: {args.hardware}.",
        "- Config (`config.json`):", "",
        "| field | value |", "|---|---|",
        *[f"| `{key}` | `{json.dumps(value)}` |" for key, value in config.items()], "",
    ]
    if args.qcheck:
        parts += ["## Q propagation", "",
                  "The network's Q(s, a) of the logged action against the data's return-to-go at relative positions "
                  "of the episode (docs/cli.md, `q-check`):", ""]
        if args.qcheck_command:
            parts += ["```bash", args.qcheck_command, "```", ""]
        parts += [qcheck_table(args.qcheck), ""]
    parts += ["## Retrain", "", "```bash", args.rebuild, args.retrain, "```", "",
              "The training resumes exactly after any interruption when the same command is run again "
              "(docs/algorithms.md).", ""]
    if args.notes:
        parts += ["## Notes", "", args.notes.read_text().strip(), ""]
    (args.out / "README.md").write_text("\n".join(parts))
    print(f"wrote {args.out}/README.md and copied model.pt, config.json, log.csv")


if __name__ == "__main__":
    main()
